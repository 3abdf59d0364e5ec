"""opticnav: low-cost optical tracking for surgical navigation.

Each sub-command lives in its own module ``opticnav.cli.<name>`` with a module
docstring (its help), ``add_arguments(parser)`` and ``run(args) -> int``.
Bad input (``InputError``) prints one line naming the file and field and exits 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from opticnav.errors import InputError

# sub-command name -> module under opticnav.cli
COMMANDS = {
    "info": "info",
    "phantom": "phantom",
    "skin": "skin",
    "fiducials": "fiducials",
    "compare": "compare",
    "report": "report",
    "calibrate": "calibrate",
    "markers": "markers",
    "evaluate": "evaluate",
    "track-patient": "track_patient",
    "evaluate-motion": "evaluate_motion",
    "experiment": "experiment",
    "stream": "stream",
    "pivot": "pivot",
    "overlay": "overlay",
    "demo": "demo",
}


def _load(name: str):
    try:
        return importlib.import_module(f"opticnav.cli.{COMMANDS[name]}")
    except ModuleNotFoundError as e:
        if e.name == f"opticnav.cli.{COMMANDS[name]}":
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="opticnav", description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    from opticnav import __version__

    parser.add_argument("--version", action="version", version=f"opticnav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        mod = _load(name)
        if mod is None:
            continue
        doc = (mod.__doc__ or name).strip()
        p = sub.add_parser(name, help=doc.splitlines()[0].replace("%", "%%"), description=doc,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except InputError as e:
        print(f"opticnav {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
