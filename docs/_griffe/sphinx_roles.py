"""A griffe extension for the API reference: the docstrings' Sphinx roles as links.

The package's docstrings cross-reference with Sphinx roles (``:class:`~dbb_gym.x.Y```,
``:meth:`flat```). mkdocstrings reads Markdown, so this rewrites each role, once the whole
package is loaded, into an autorefs link to the object it names (resolved from the
docstring's own scope, as Sphinx does) when that object is rendered in the reference, and
into inline code otherwise (a private name, another package's object).
"""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|data|attr|exc|obj|const):`(~?)([^`]+)`")


def _public(path: str) -> bool:
    return not any(part.startswith("_") and not part.startswith("__")
                   for part in path.split("."))


class SphinxRoles(griffe.Extension):
    """Rewrite ``:role:`target``` in every docstring of the package (module docstring)."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        self._root = pkg
        self._rewrite(pkg)

    def _rewrite(self, obj: griffe.Object | griffe.Alias) -> None:
        if obj.is_alias:
            return
        if obj.docstring is not None:
            obj.docstring.value = ROLE.sub(lambda m: self._link(obj, m), obj.docstring.value)
        for member in obj.members.values():
            self._rewrite(member)

    def _find(self, path: str) -> griffe.Object | None:
        if path != self._root.path and not path.startswith(self._root.path + "."):
            return None
        target: Any = self._root
        for part in path.split(".")[1:]:
            try:
                target = target.members[part]
            except KeyError:
                return None
        try:
            return target.final_target if target.is_alias else target
        except (griffe.AliasResolutionError, griffe.CyclicAliasError):
            return None

    def _resolve(self, scope: griffe.Object, target: str) -> griffe.Object | None:
        head, _, rest = target.partition(".")
        found = self._find(target)
        while found is None and scope is not None:
            if head in scope.members:
                member = scope.members[head]
                try:
                    base = member.final_target.path if member.is_alias else member.path
                except (griffe.AliasResolutionError, griffe.CyclicAliasError):
                    return None
                return self._find(f"{base}.{rest}" if rest else base)
            scope = scope.parent  # type: ignore[assignment]
        return found

    def _link(self, scope: griffe.Object, match: re.Match[str]) -> str:
        short, target = match.group(1) == "~", match.group(2).strip()
        shown = target.rsplit(".", 1)[-1] if short else target
        found = self._resolve(scope, target)
        if found is None or not _public(found.path) or not found.docstring:
            return f"`{shown}`"
        return f"[`{shown}`][{found.path}]"
