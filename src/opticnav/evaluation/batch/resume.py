"""What makes a batch run resumable: a fingerprint of each capture's inputs and options, kept
in the capture's results (``OUT/<patient>/<capture>/batch.json``, written last).

The fingerprint is the SHA-256 of: opticnav's version, the options (JSON), the capture's and
gt folder's paths, and the relative path, size and modification time (ns) of every file
under the capture and the gt folder. A capture whose ``batch.json`` holds the same
fingerprint, and whose listed result files all exist, is up to date: a re-run skips it.
Any change of an option, a file or a path (or of opticnav's version) redoes it; a result
folder without ``batch.json`` (an interrupted run) is redone too.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from opticnav.io.atomic import write_json

__all__ = ["RECORD_FILE", "input_files", "fingerprint", "read_record", "write_record",
           "is_up_to_date"]

RECORD_FILE = "batch.json"


def input_files(folder: Path) -> list[list]:
    """[relative path, size, mtime_ns] of every file under ``folder`` (sorted)."""
    out = []
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            st = p.stat()
            out.append([p.relative_to(folder).as_posix(), st.st_size, st.st_mtime_ns])
    return out


def fingerprint(capture: Path, gt: Path | None, options: dict) -> str:
    """The fingerprint (module docstring) as a hex string."""
    from opticnav import __version__

    doc = {"opticnav": __version__, "options": options, "capture": str(capture),
           "capture_files": input_files(capture), "gt": None if gt is None else str(gt),
           "gt_files": [] if gt is None else input_files(gt)}
    text = json.dumps(doc, sort_keys=True, allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def read_record(folder: Path) -> dict | None:
    """The folder's batch.json, or None (absent or unreadable)."""
    try:
        rec = json.loads((folder / RECORD_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return rec if isinstance(rec, dict) else None


def write_record(folder: Path, record: dict) -> None:
    write_json(folder / RECORD_FILE, record)


def is_up_to_date(folder: Path, key: str) -> bool:
    """The folder holds results made with fingerprint ``key``, all of its files present."""
    rec = read_record(folder)
    if rec is None or rec.get("fingerprint") != key:
        return False
    files = rec.get("files")
    return isinstance(files, list) and bool(files) and all(
        isinstance(f, str) and (folder / f).is_file() for f in files)
