"""The studies behind the documentation's figures and tables (``dbb-gym`` subcommands)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def write_table_study(study: dict[str, Any], out: Path, stem: str, markdown: str
                      ) -> list[Path]:
    """Write a study's ``{stem}.json`` (its data) and ``{stem}.md`` (its table) into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{stem}.json", out / f"{stem}.md"]
    paths[0].write_text(json.dumps(study, indent=2))
    paths[1].write_text(markdown)
    return paths
