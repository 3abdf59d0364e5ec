"""The layering of docs/architecture.md, checked on every module's imports (top-level and inline).

Layers, lowest first; a module may import its own package and any package of a lower layer,
never a higher layer, and not sideways into another package of its own layer (layer 0 is one
foundation and imports freely within itself). No library module imports ``opticnav.cli``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "opticnav"

LAYERS: dict[str, int] = {
    # 0: the foundation
    "opticnav": 0, "_checks": 0, "_kernel_loading": 0, "errors": 0, "conventions": 0, "io": 0,
    "geometry": 0,
    # 1: data in: captures, image features, synthetic captures
    "capture": 1, "features": 1, "phantom": 1,
    # 2: the methods
    "calib": 2, "skin": 2, "markers": 2,
    # 3: what runs the methods over captures and studies, and the live service
    "evaluation": 3, "live": 3,
    # 4: the command line
    "cli": 4,  # with opticnav/__main__.py
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(SRC.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _package(module: str) -> str:
    parts = module.split(".")
    if len(parts) == 1:
        return "opticnav"
    return "cli" if parts[1] == "__main__" else parts[1]


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, imported module) for every import of an opticnav module in the file."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("opticnav")]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative imports are not used in opticnav
                out.append((node.lineno, f"<relative level {node.level}>"))
            elif node.module and node.module.startswith("opticnav"):
                if node.module == "opticnav":  # from opticnav import x: x may be a package
                    out += [(node.lineno, f"opticnav.{a.name}") for a in node.names]
                else:
                    out.append((node.lineno, node.module))
    return out


MODULES = sorted(p for p in SRC.rglob("*.py") if "__pycache__" not in p.parts)


def test_every_package_has_a_layer():
    packages = {_package(_module_name(p)) for p in MODULES}
    assert packages - set(LAYERS) == set(), "add new packages to LAYERS and architecture.md"


def violations(path: Path) -> list[str]:
    me = _module_name(path)
    mine = _package(me)
    found = []
    for line, target in _imports(path):
        if target.startswith("<relative"):
            found.append(f"{path.name}:{line} uses a relative import")
            continue
        theirs = _package(target)
        if theirs not in LAYERS:  # e.g. "from opticnav import __version__"
            theirs = "opticnav"
        lm, lt = LAYERS[mine], LAYERS[theirs]
        where = f"{me}:{line} imports {target}"
        if theirs == "cli" and mine != "cli":
            found.append(f"{where}: a library module imports the CLI")
        elif lt > lm:
            found.append(f"{where}: layer {lm} ({mine}) imports layer {lt} ({theirs})")
        elif lt == lm and theirs != mine and lm != 0:
            found.append(f"{where}: sideways import between packages of layer {lm}")
    return found


@pytest.mark.parametrize("path", MODULES, ids=lambda p: _module_name(p))
def test_module_imports_follow_the_layers(path):
    assert violations(path) == []


def test_the_check_finds_a_violation(tmp_path, monkeypatch):
    """The checker itself: a skin module importing evaluation or the CLI is reported."""
    fake = SRC / "skin" / "_fake_for_test.py"
    text = "from opticnav.evaluation.stats import describe\nimport opticnav.cli.main\n" \
           "from opticnav.markers import tracking\n"
    monkeypatch.setattr(Path, "read_text", lambda self, encoding=None: text)
    found = violations(fake)
    assert len(found) == 3
    assert "layer 2 (skin) imports layer 3 (evaluation)" in found[0]
    assert "imports the CLI" in found[1]
    assert "sideways" in found[2]


def test_tests_mirror_the_packages():
    """tests/<package>/test_<module>.py tests src/opticnav/<package>/<module>.py (or its
    sub-package <module>/); tests/<package>/test_acceptance.py the package end to end;
    tests/test_<module>.py a top-level module (and this file, the architecture)."""
    tests = Path(__file__).resolve().parent
    bad = []
    for p in sorted(tests.rglob("test_*.py")):
        rel = p.relative_to(tests)
        name = p.stem.removeprefix("test_")
        if len(rel.parts) == 1:
            ok = name == "architecture" or (SRC / f"{name}.py").is_file()
        else:
            pkg = SRC.joinpath(*rel.parts[:-1])
            ok = pkg.is_dir() and (name == "acceptance" or (pkg / f"{name}.py").is_file()
                                   or (pkg / name).is_dir())
        if not ok:
            bad.append(str(rel))
    assert bad == []
