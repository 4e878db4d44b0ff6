"""The documentation site: every public module in the API reference, every public name
with a docstring to render, the docstrings' Sphinx roles turned into links, and a README
that stays a front door."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "dbb_gym"
REFERENCE = ROOT / "docs" / "reference"


def public_modules() -> list[str]:
    """Every module of the package whose dotted name has no private part."""
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if not any(p.startswith("_") for p in parts):
            out.append(".".join(parts))
    return out


def undocumented(source: str) -> list[str]:
    """Public functions, classes and methods (``__call__`` too) of a module without a
    docstring, by name."""
    missing = []

    def visit(body: list[ast.stmt], prefix: str) -> None:
        for node in body:
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                continue
            if node.name.startswith("_") and node.name != "__call__":
                continue
            if any(isinstance(d, ast.Attribute) and d.attr in ("setter", "deleter")
                   for d in getattr(node, "decorator_list", [])):
                continue  # a property's setter shares the getter's docstring
            if not (ast.get_docstring(node) or "").strip():
                missing.append(prefix + node.name)
            if isinstance(node, ast.ClassDef):
                visit(node.body, prefix + node.name + ".")

    visit(ast.parse(source).body, "")
    return missing


def test_every_public_module_is_in_the_api_reference():
    directives = set()
    for page in REFERENCE.glob("*.md"):
        directives |= set(re.findall(r"^::: ([\w.]+)", page.read_text(), flags=re.M))
    assert set(public_modules()) - directives == set()
    assert directives - set(public_modules()) == set()  # no page names a module that went


def test_every_public_name_has_a_docstring_to_render():
    missing = []
    for module in public_modules():
        path = ROOT / Path(*module.split("."))
        path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
        missing += [f"{module}.{name}" for name in undocumented(path.read_text())]
    assert missing == []


def test_the_docstring_check_finds_a_planted_gap():
    source = '''
class Env:
    """Documented."""

    def step(self):
        return 0

    @property
    def size(self):
        """Documented."""

    @size.setter
    def size(self, value):
        pass

    def _private(self):
        pass

def helper():
    pass
'''
    assert undocumented(source) == ["Env.step", "helper"]


def test_the_readme_is_a_front_door():
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 250
    for link in re.findall(r"\]\((docs/[^)#]+)", readme):  # every page it sends readers to
        assert (ROOT / link).exists(), link


def test_sphinx_roles_become_links_to_rendered_objects_and_code_otherwise():
    griffe = pytest.importorskip("griffe")
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "sphinx_roles", ROOT / "docs" / "_griffe" / "sphinx_roles.py")
    roles = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(roles)
    package = griffe.load("dbb_gym", search_paths=[str(ROOT)],
                          extensions=griffe.load_extensions(roles.SphinxRoles))
    task = package["engine.task.TaskBatch"]
    text = task.members["observation"].docstring.value
    assert "[`ObservationLayout.flat`][dbb_gym.engine.layout.ObservationLayout.flat]" in text
    shield_doc = package["safety"].docstring.value
    assert "[`CBFSafetyFilter`][dbb_gym.envs.shields.CBFSafetyFilter]" in shield_doc
    assert ":class:" not in shield_doc and ":meth:" not in text
    probe = griffe.Docstring(":class:`~dbb_gym.nowhere.Thing` and :func:`_private`",
                             parent=task)
    task.docstring = probe
    extension = roles.SphinxRoles()
    extension.on_package(pkg=package)
    assert task.docstring.value == "`Thing` and `_private`"
