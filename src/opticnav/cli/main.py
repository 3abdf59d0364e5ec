"""opticnav: low-cost optical tracking for surgical navigation.

Each sub-command lives in its own module ``opticnav.cli.<name>`` with a module
docstring (its help), ``add_arguments(parser)`` and ``run(args) -> int``.
Bad input (``InputError``) prints one line naming the file and field and exits 2;
an ``InputWarning`` (input accepted after a correction) prints one line and goes on.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import importlib.util
import re
import sys
import warnings
from pathlib import Path

from opticnav.errors import InputError, InputWarning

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
    "batch": "batch",
    "stream": "stream",
    "pivot": "pivot",
    "overlay": "overlay",
    "demo": "demo",
}


def _load(name: str):
    return importlib.import_module(f"opticnav.cli.{COMMANDS[name]}")


# a module's leading string literal (after comments and blank lines)
_DOC_RE = re.compile(r"""\s*(?:#[^\n]*\s*)*[rRuU]?(\"\"\"|''')(?:\\.|(?!\1).)*\1""", re.S)


def command_doc(name: str) -> str:
    """A sub-command's help (its module docstring), read from the source without importing
    the module: ``opticnav --help`` must not pay for OpenCV, numba, scipy. Only the leading
    string literal is parsed (the whole module where none is found)."""
    spec = importlib.util.find_spec(f"opticnav.cli.{COMMANDS[name]}")
    source = Path(spec.origin).read_text(encoding="utf-8")
    m = _DOC_RE.match(source)
    return (ast.get_docstring(ast.parse(m.group(0) if m else source)) or name).strip()


def _command_in(argv: list[str]) -> str | None:
    """The sub-command named in argv (its first non-option word), if any."""
    for a in argv:
        if a.startswith("-"):
            continue
        return a if a in COMMANDS else None
    return None


def build_parser(command: str | None = None, *, docs: bool = True
                 ) -> argparse.ArgumentParser:
    """The parser; only ``command``'s module is imported (for its arguments and ``run``).
    ``docs=False``: the other commands' help is left out (nothing prints it)."""
    parser = argparse.ArgumentParser(
        prog="opticnav", description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    from opticnav import __version__

    parser.add_argument("--version", action="version", version=f"opticnav {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        # the other commands' help is only shown by ``opticnav --help`` (no command given)
        doc = command_doc(name) if name == command or (command is None and docs) else name
        p = sub.add_parser(name, help=doc.splitlines()[0].replace("%", "%%"), description=doc,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        if name == command:
            mod = _load(name)
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _command_in(argv)
    # with no command, the commands' help is printed only by -h/--help or an empty line
    # (``opticnav --version`` reads no docstring)
    parser = build_parser(command, docs=command is not None or not argv
                          or any(a in ("-h", "--help") for a in argv))
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    shown = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, InputWarning):
            print(f"opticnav {args.command}: warning: {message}", file=sys.stderr)
        else:
            shown(message, category, filename, lineno, file, line)

    try:
        with warnings.catch_warnings():
            warnings.showwarning = show
            return int(args._run(args) or 0)
    except InputError as e:
        print(f"opticnav {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The process's entry point (the ``opticnav`` script, ``python -m opticnav``): ``main()``,
    then the exit without Python's teardown of the interpreter's objects (``_exit_now``).
    ``main`` itself returns normally (tests and ``opticnav demo`` call it in-process)."""
    _exit_now(main())


def _exit_now(rc: int) -> None:
    """Exit with ``rc`` after the atexit handlers and flushing stdout and stderr, skipping
    the interpreter's teardown: after a run that loaded numba kernels, tearing down numba's
    and LLVM's objects took 0.3-1.3 s (measured) that no output needs (every output file is
    written and closed, atomically, before ``main`` returns). With a non-daemon thread still
    running, the usual exit (which waits for it)."""
    import atexit
    import os
    import threading

    if any(t is not threading.main_thread() and not t.daemon and t.is_alive()
           for t in threading.enumerate()):
        sys.exit(rc)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more to say
            pass
    os._exit(rc)


if __name__ == "__main__":
    entry()
