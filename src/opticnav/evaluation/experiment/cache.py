"""done.json: what a finished task of the sweep was made with, so a re-run can reuse it."""

from __future__ import annotations

import json
from pathlib import Path


def done_file(d: Path) -> Path:
    return d / "done.json"


def read_done(d: Path) -> dict | None:
    p = done_file(d)
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None

