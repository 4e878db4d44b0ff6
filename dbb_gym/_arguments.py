"""Argument types and help formatting of the command lines (``dbb-gym`` and ``agents/*.py``).

Each type raises :class:`argparse.ArgumentTypeError`, which argparse turns into a one-line
usage error (exit status 2) naming the option, before any work starts: a typo in a path
or a count costs a second, not the run.
"""

from __future__ import annotations

import argparse
import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

ArgumentType = Callable[[str], Any]


def plain_text(text: str) -> str:
    """``text`` without reST markup: ````x```` and ``:role:`~a.b.c``` read as plain words."""
    def role(match: re.Match[str]) -> str:
        target = match.group(1)
        return target[1:].rsplit(".", 1)[-1] if target.startswith("~") else target

    text = re.sub(r":[a-z]+:`([^`]+)`", role, text)
    return re.sub(r"``([^`]+)``", r"\1", text)


def description(doc: str, width: int = 88) -> str:
    """A docstring as a command's description: markup removed, prose paragraphs re-wrapped.

    Blocks with indented or aligned lines (example commands, tables) are kept as written.
    """
    import textwrap

    blocks: list[str] = []
    for block in re.split(r"\n\s*\n", plain_text(doc).strip("\n")):
        lines = block.splitlines()
        if any(line.startswith((" ", "\t")) or "  " in line.strip() for line in lines):
            blocks.append(block)
        else:
            blocks.append(textwrap.fill(" ".join(line.strip() for line in lines), width))
    return "\n\n".join(blocks)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The description as written (example commands one per line), each option's default.

    The default is shown once, and not at all for a required option, a flag, a default of
    ``None``, ``""`` or ``[]`` (nothing given), or when the help text already names it.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (action.required or default in (None, "", [], argparse.SUPPRESS)
                or "default" in text or action.option_strings == []
                or isinstance(action, argparse._HelpAction | argparse._VersionAction
                              | argparse._StoreTrueAction)):
            return text
        return f"{text} (default: %(default)s)"


def int_at_least(low: int) -> ArgumentType:
    """An integer >= ``low``."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value
    parse.__name__ = f"integer >= {low}"
    return parse


def float_in(low: float, high: float) -> ArgumentType:
    """A number in ``[low, high]``."""
    def parse(text: str) -> float:
        value = _number(text)
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be in [{low:g}, {high:g}], got {text}")
        return value
    parse.__name__ = f"number in [{low:g}, {high:g}]"
    return parse


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _number(text)
    if not value > 0.0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    value = _number(text)
    if not value >= 0.0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def available_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def job_count(text: str) -> int:
    """``--jobs``: processes at once, >= 1; 0 means one per available core."""
    count = int_at_least(0)(text)
    return count if count else available_cores()


#: The help of every ``--jobs`` option that takes :func:`job_count`.
JOBS_HELP = "processes at once (0: one per available core)"


def existing_file(text: str) -> str:
    """A file that exists (checked now, before any episode); ``""``: none given."""
    if text == "":
        return text
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder, expected a file")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return text


def existing_dir(text: str) -> str:
    """A folder that exists; ``""``: none given."""
    if text == "":
        return text
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a file, expected a folder")
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"no such folder: {text}")
    return text


def model_file(text: str) -> str:
    """A saved model: an SB3 ``.zip`` or a BenchMARL ``actor.pt2`` that exists.

    SB3's ``load`` appends ``.zip`` to a name without it, so ``runs/x/model`` is taken when
    ``runs/x/model.zip`` exists; a name that already ends in ``.zip`` is taken as given.
    """
    path = Path(text)
    if path.is_file():
        return text
    if path.suffix != ".zip" and path.with_name(path.name + ".zip").is_file():
        return text
    raise argparse.ArgumentTypeError(
        f"no such model file: {text}" + ("" if path.suffix in (".zip", ".pt2") else
                                         " (nor " + path.name + ".zip)"))


def _writable(path: Path, folder: bool = False) -> None:
    """Raise ArgumentTypeError unless ``path`` can be written.

    Checked now, before any long work, by creating its folder and a probe file in it.
    """
    where = path if folder else path.parent
    try:
        where.mkdir(parents=True, exist_ok=True)
        if not folder and path.exists():
            with path.open("a"):
                pass
        with tempfile.TemporaryFile(dir=where):
            pass
    except OSError as err:
        raise argparse.ArgumentTypeError(f"cannot write {path}: {err.strerror}") from None


def output_file(text: str) -> str:
    """A file that can be written (its folder is made now)."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder, expected a file name")
    _writable(path)
    return text


def output_dir(text: str) -> str:
    """A folder that can be written (made now)."""
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a file, expected a folder")
    _writable(path, folder=True)
    return text


def optional_output_dir(text: str) -> str:
    """:func:`output_dir`, or ``""`` (none given: the script's default place)."""
    return text if text == "" else output_dir(text)


def scenario_name(text: str) -> str:
    """A preset name, ``"random"`` or a ``.json`` / ``.yaml`` scenario file that exists."""
    from dbb_gym.engine.task import SCENARIO_NAMES

    if text in SCENARIO_NAMES or (text.endswith((".json", ".yaml", ".yml"))
                                  and Path(text).is_file()):
        return text
    raise argparse.ArgumentTypeError(f"expected one of {list(SCENARIO_NAMES)} or a .json / "
                                     f".yaml scenario file, got {text!r}")
