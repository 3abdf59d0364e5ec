"""Seeded mutations of a good capture, and the checks the fuzz tests run on them.

``make_base_capture`` writes a small, valid capture (4 cameras of 64x48 px on a 2x2
grid converging on a dotted plane at 650 mm, an ArUco marker in every image, 2
frames, rois.json). ``mutate`` applies 1-3 seeded mutations to a copy of it: lines
of rig.yaml dropped, duplicated, swapped or re-indented, numbers, sizes and dt
changed, bytes flipped, the file truncated, cameras or fields removed, rotations
perturbed or reflected; images truncated, bit-flipped, replaced or removed; frame
folders removed or renamed; rois.json corrupted. ``run_case`` runs the readers and
commands on the result and classifies what happened: ``ok``, ``input_error`` (an
``InputError`` or exit 2 whose message names a file of the capture), or a failure
(``crash``: another exception; ``bad_exit``; ``unnamed``: no file named;
``half_written``: output left by a command that failed).

Run many cases outside the test-suite, each worker in its own process so that a
hard crash (abort, segfault) is caught and counted too::

    .venv/bin/python tests/_fuzz.py --cases 5000 --seed 1 --commands info,skin,markers \\
        --cli-every 10
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import re
import select
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from opticnav.capture.reader import open_capture, validate
from opticnav.errors import InputError, InputWarning
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig, load_rig, save_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import ROTATION_TOL, matrix_from_quaternion, orthonormality_error

SIZE = (64, 48)  # (width, height) px
N_FRAMES = 2
CAMERAS = ("cam1", "cam2", "cam3", "cam4")
FAILURES = ("crash", "bad_exit", "unnamed", "half_written", "hard_crash", "hang",
            "harness_error")


# -- the good capture --------------------------------------------------------------

def base_rig(size=SIZE) -> Rig:
    """Four cameras at (+-150, +-115, 0) mm looking at (0, 0, 650) mm."""
    w, h = size
    f = 86.0  # 3450 px at full size, scaled to 64 px wide
    K = np.array([[f, 0, (w - 1) / 2], [0, f * 1.002, (h - 1) / 2], [0, 0, 1]])
    target = np.array([0.0, 0.0, 650.0])
    cams = []
    for i, (sx, sy) in enumerate([(-1, -1), (1, -1), (-1, 1), (1, 1)]):
        c = np.array([150.0 * sx, 115.0 * sy, 0.0])
        z = (target - c) / np.linalg.norm(target - c)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        dist = np.array([-0.05 + 0.01 * i, 0.01, 0.0005, -0.0003, 0.0])
        cams.append(Camera(CAMERAS[i], w, h, K, dist, Rigid3(R, -R @ c)))
    return Rig(tuple(cams))


def _render(cam: Camera, dots_world: np.ndarray, marker: np.ndarray,
            rng: np.random.Generator) -> np.ndarray:
    h, w = cam.height, cam.width
    img = np.clip(rng.normal(190, 6, (h, w)), 0, 255).astype(np.uint8)
    uv = cam.project(dots_world)
    for u, v in uv[np.all(np.isfinite(uv), axis=1)]:
        cv2.circle(img, (int(round(u)), int(round(v))), 1, 70, -1)
    s = marker.shape[0]
    y0, x0 = (h - s) // 2, (w - s) // 2
    img[y0:y0 + s, x0:x0 + s] = marker
    return img


def make_base_capture(root: Path, *, seed: int = 0) -> Path:
    """Write the good capture to ``root`` (created); return ``root``."""
    rng = np.random.default_rng(seed)
    rig = base_rig()
    (root / "frames").mkdir(parents=True)
    save_rig(rig, root / "rig.yaml")
    aruco = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    marker = np.full((28, 28), 255, np.uint8)
    marker[2:26, 2:26] = cv2.aruco.generateImageMarker(aruco, 0, 24)
    dots = np.column_stack([rng.uniform(-300, 300, (200, 2)), np.full(200, 650.0)])
    for k in range(N_FRAMES):
        d = root / "frames" / f"{k:06d}"
        d.mkdir()
        moved = dots + [2.0 * k, 0.0, 0.0]
        for cam in rig.cameras:
            cv2.imwrite(str(d / f"{cam.name}.png"), _render(cam, moved, marker, rng))
    (root / "rois.json").write_text(json.dumps({"cam1": [[2, 2, 60, 44]],
                                                "cam3": [[0, 0, 64, 48], [10, 5, 20, 20]]}))
    return root


# -- mutations -----------------------------------------------------------------------

_NUM_RE = re.compile(rb"-?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
_SIZE_RE = re.compile(rb"\b(rows|cols|width|height): *(\S+)")
_DT_RE = re.compile(rb"\bdt: *(\S+)")
_KEYS = (b"rows", b"cols", b"dt", b"data", b"K", b"dist", b"R", b"t", b"width", b"height",
         b"name", b"units", b"cameras")
_GARBAGE = (b"\t", b":", b"[", b"]", b"{", b"}", b"- ", b"\x00", b'"', b"'", b"&a ", b"*a",
            b"!!opencv-matrix", b"%", b"#", b"\n", b",", b"\xff\xfe", b"...", b"---\n",
            b" !!binary |", b"\r")
_NUMBERS = (b"0", b"-1", b"1", b"0.", b"-0.", b"1e308", b"1e400", b"-1e400", b".nan", b".inf",
            b"nan", b"abc", b"", b"99999999999999999999", b"1e-320", b"3", b"9", b"0x10",
            b"2.5", b"-650.", b"1,2", b"[1]", b"{a: 1}", b'"7"')
_JSON_BAD = ('[' * 5000, '{"cam1": [[' + '9' * 5000 + ', 0, 10, 10]]}',
             '{"cam1": [[' + '9' * 400 + ', 0, 10, 10]]}', '{"cam1": [[1e308, 0, 1e308, 10]]}',
             '{"cam1": [[NaN, 0, 10, 10]]}', '{"cam1": [[Infinity, 0, 10, 10]]}',
             '{"cam1": [[0, 0, -5, 10]]}', '{"cam9": [[0, 0, 5, 5]]}', '{"cam1": "all"}',
             '{"cam1": [[0, 0, 5]]}', '{"cam1": [["0", 0, 5, 5]]}', '[]', 'null', '"x"', '',
             '{"cam1": [[true, 0, 5, 5]]}', '{"cam1": [[100, 100, 5, 5]]}', '{"cam1": [[]]}',
             '{"cam1": [[0, 0, 1e-300, 1e-300]]}', '{"cam1": [[-1e308, -1e308, 1e308, 1e308]]}',
             '{"cam1": {"x": 1}}', '{"cam1": [[0, 0, 5, 5]], "cam1": 3}', '\ufeff{}',
             '{"cam1": [[0, 0, 5, 5]]', '{"' + 'c' * 100000 + '": []}')


def _lines(data: bytes) -> list[bytes]:
    return data.split(b"\n")


def _pick(rng, seq):
    return seq[int(rng.integers(len(seq)))]


def _replace_match(rng, data: bytes, regex, group: int, new: bytes) -> bytes:
    ms = list(regex.finditer(data))
    if not ms:
        return data
    m = _pick(rng, ms)
    return data[:m.start(group)] + new + data[m.end(group):]


def _flip_bytes(rng, data: bytes, n: int, head: int | None = None) -> bytes:
    if not data:
        return data
    b = bytearray(data)
    for _ in range(n):
        hi = len(b) if head is None or rng.random() < 0.5 else min(head, len(b))
        i = int(rng.integers(hi))
        b[i] ^= 1 << int(rng.integers(8))
    return bytes(b)


def _rig_text_mutation(rng, data: bytes) -> tuple[bytes, str]:
    lines = _lines(data)
    kind = _pick(rng, ("drop", "duplicate", "swap", "indent", "number", "size", "dt", "flip",
                       "truncate", "garbage", "remove_key", "remove_camera", "rename",
                       "rotation_noise", "reflect", "empty"))
    i = int(rng.integers(len(lines)))
    if kind == "drop":
        k = int(rng.integers(1, 4))
        return b"\n".join(lines[:i] + lines[i + k:]), f"rig: drop lines {i}..{i + k - 1}"
    if kind == "duplicate":
        return b"\n".join(lines[:i + 1] + lines[i:]), f"rig: duplicate line {i}"
    if kind == "swap":
        j = int(rng.integers(len(lines)))
        lines[i], lines[j] = lines[j], lines[i]
        return b"\n".join(lines), f"rig: swap lines {i}, {j}"
    if kind == "indent":
        d = int(rng.integers(-3, 4))
        lines[i] = (b" " * d + lines[i]) if d > 0 else lines[i][-d:]
        return b"\n".join(lines), f"rig: re-indent line {i} by {d}"
    if kind == "number":
        new = _pick(rng, _NUMBERS)
        return _replace_match(rng, data, _NUM_RE, 0, new), f"rig: a number -> {new!r}"
    if kind == "size":
        new = str(_pick(rng, (-1, 0, 1, 2, 3, 4, 5, 6, 9, 10, 48, 64, 10**10, 2**31))).encode()
        return _replace_match(rng, data, _SIZE_RE, 2, new), f"rig: a size -> {new!r}"
    if kind == "dt":
        new = _pick(rng, (b"f", b"i", b"u", b"3d", b"x", b"dd", b'""', b"h", b"c", b"1d",
                          b"[d]", b"U", b"b"))
        return _replace_match(rng, data, _DT_RE, 1, new), f"rig: dt -> {new!r}"
    if kind == "flip":
        n = int(rng.integers(1, 9))
        return _flip_bytes(rng, data, n), f"rig: flip {n} bits"
    if kind == "truncate":
        k = int(rng.integers(len(data) + 1))
        return data[:k], f"rig: truncate to {k} bytes"
    if kind == "garbage":
        g = _pick(rng, _GARBAGE)
        k = int(rng.integers(len(data) + 1))
        return data[:k] + g + data[k:], f"rig: insert {g!r} at {k}"
    if kind == "remove_key":
        key = _pick(rng, _KEYS)
        idx = [j for j, ln in enumerate(lines) if ln.strip().startswith(key + b":")]
        if not idx:
            return data, "rig: (no key to remove)"
        j = _pick(rng, idx)
        ind = len(lines[j]) - len(lines[j].lstrip())
        end = j + 1  # the key's block: the following lines indented deeper
        while end < len(lines) and (len(lines[end]) - len(lines[end].lstrip()) > ind
                                    or not lines[end].strip()) and lines[end].strip() != b"-":
            end += 1
        return b"\n".join(lines[:j] + lines[end:]), f"rig: remove key {key.decode()} at {j}"
    if kind == "remove_camera":
        starts = [j for j, ln in enumerate(lines) if ln.strip() == b"-"]
        if not starts:
            return data, "rig: (no camera to remove)"
        k = int(rng.integers(len(starts)))
        end = starts[k + 1] if k + 1 < len(starts) else len(lines)
        return b"\n".join(lines[:starts[k]] + lines[end:]), f"rig: remove camera {k}"
    if kind == "rename":
        new = _pick(rng, (b"cam9", b"cam1", b"bad.name", b"", b"cam 1", b'"cam2\\n"', b"[x]"))
        return (_replace_match(rng, data, re.compile(rb"name: *(\S+)"), 1, new),
                f"rig: a camera name -> {new!r}")
    if kind in ("rotation_noise", "reflect"):
        return _rotation_mutation(rng, data, kind)
    return b"", "rig: empty file"


_R_BLOCK = re.compile(rb"(R: !!opencv-matrix\s+rows: 3\s+cols: 3\s+dt: d\s+data: \[)([^\]]*)\]")


def _rotation_mutation(rng, data: bytes, kind: str) -> tuple[bytes, str]:
    ms = list(_R_BLOCK.finditer(data))
    if not ms:
        return data, f"rig: (no R to {kind})"
    m = _pick(rng, ms)
    try:
        R = np.array([float(v) for v in m.group(2).replace(b"\n", b" ").split(b",")])
        R = R.reshape(3, 3)
    except ValueError:
        return data, f"rig: (R already broken, no {kind})"
    if kind == "reflect":
        R[int(rng.integers(3))] *= -1
        what = "a row of R negated"
    else:
        scale = 10.0 ** rng.uniform(-8, -2)
        R = R + rng.normal(0, scale, (3, 3))
        what = f"R + noise {scale:.1e}"
    text = ", ".join(repr(float(v)) for v in R.ravel()).encode()
    return data[:m.start(2)] + text + data[m.end(2):], f"rig: {what}"


def _png_variants(rng, size) -> dict[str, bytes]:
    w, h = size
    grey = np.full((h, w), 128, np.uint8)
    out = {
        "empty": b"",
        "text": b"not an image\n",
        "16-bit": cv2.imencode(".png", np.full((h, w), 1000, np.uint16))[1].tobytes(),
        "colour": cv2.imencode(".png", np.full((h, w, 3), 90, np.uint8))[1].tobytes(),
        "bgra": cv2.imencode(".png", np.full((h, w, 4), 90, np.uint8))[1].tobytes(),
        "other size": cv2.imencode(".png", np.full((h + 1, w - 3), 90, np.uint8))[1].tobytes(),
        "jpeg": cv2.imencode(".jpg", grey)[1].tobytes(),
        "1x1": cv2.imencode(".png", np.zeros((1, 1), np.uint8))[1].tobytes(),
    }
    return out


def _images(root: Path) -> list[Path]:
    return sorted((root / "frames").glob("*/*.png")) if (root / "frames").is_dir() else []


def _capture_mutation(rng, root: Path) -> str:
    kind = _pick(rng, ("png_truncate", "png_flip", "png_flip", "png_replace", "png_remove",
                       "frame_remove", "frame_rename", "stray", "rois", "rois", "rois_flip",
                       "no_rig"))
    images = _images(root)
    if kind.startswith("png_") and not images:
        return "(no image left)"
    if kind == "png_truncate":
        p = _pick(rng, images)
        data = p.read_bytes()
        k = int(rng.integers(len(data)))
        p.write_bytes(data[:k])
        return f"{p.parent.name}/{p.name}: truncate to {k} of {len(data)} bytes"
    if kind == "png_flip":
        p = _pick(rng, images)
        n = int(rng.integers(1, 9))
        p.write_bytes(_flip_bytes(rng, p.read_bytes(), n, head=40))
        return f"{p.parent.name}/{p.name}: flip {n} bits"
    if kind == "png_replace":
        p = _pick(rng, images)
        variants = _png_variants(rng, SIZE)
        name = _pick(rng, sorted(variants))
        p.write_bytes(variants[name])
        return f"{p.parent.name}/{p.name}: replaced by {name}"
    if kind == "png_remove":
        p = _pick(rng, images)
        p.unlink()
        return f"{p.parent.name}/{p.name}: removed"
    frames = (sorted(p for p in (root / "frames").iterdir() if p.is_dir())
              if (root / "frames").is_dir() else [])
    if kind == "frame_remove":
        if rng.random() < 0.2:
            shutil.rmtree(root / "frames", ignore_errors=True)
            return "frames/ removed"
        if not frames:
            return "(no frame left)"
        f = _pick(rng, frames)
        shutil.rmtree(f)
        return f"frame {f.name} removed"
    if kind == "frame_rename":
        if not frames:
            return "(no frame left)"
        f = _pick(rng, frames)
        new = _pick(rng, ("0", "1", "frame0", "000000 ", "-1", "000002", "0000001"))
        target = f.parent / new
        if target.exists():
            return f"(frame {new} exists)"
        f.rename(target)
        return f"frame {f.name} renamed {new!r}"
    if kind == "stray":
        where = _pick(rng, frames) if frames and rng.random() < 0.7 else root / "frames"
        if not where.is_dir():
            return "(no frames/)"
        name = _pick(rng, ("notes.txt", "cam1.jpg", "cam5.png", ".DS_Store", "cam 1.png",
                           "sub"))
        if name == "sub":
            (where / name).mkdir(exist_ok=True)
        else:
            (where / name).write_bytes(b"x")
        return f"stray {name} in {where.name}"
    if kind == "rois":
        (root / "rois.json").write_text(_pick(rng, _JSON_BAD), encoding="utf-8")
        return "rois.json replaced"
    if kind == "rois_flip":
        p = root / "rois.json"
        if p.exists():
            n = int(rng.integers(1, 5))
            p.write_bytes(_flip_bytes(rng, p.read_bytes(), n))
            return f"rois.json: flip {n} bits"
        return "(no rois.json)"
    (root / "rig.yaml").unlink(missing_ok=True)
    return "rig.yaml removed"


def _odd_rig(rng, path: Path) -> str:
    """Rewrite a loadable rig with valid but extreme numbers (the readers accept them)."""
    try:
        rig = load_rig(path)
    except InputError:
        return "(rig not loadable, no odd numbers)"
    cams = list(rig.cameras)
    i, j = int(rng.integers(len(cams))), int(rng.integers(len(cams)))
    c = cams[i]
    K, dist, pose = c.K.copy(), c.dist.copy(), c.cam_from_world
    kind = _pick(rng, ("focal", "centre", "dist", "same_pose", "t_scale", "rotation",
                       "all_same"))
    if kind == "focal":
        K[0, 0] *= 10.0 ** rng.uniform(-6, 6)
        K[1, 1] = K[0, 0] * rng.uniform(0.5, 2)
    elif kind == "centre":
        K[0, 2], K[1, 2] = rng.choice([-1e6, 0.0, 1e6], 2)
    elif kind == "dist":
        dist[int(rng.integers(5))] = _pick(rng, (-1e6, -50.0, -1.0, 1.0, 50.0, 1e6))
    elif kind == "same_pose":
        pose = cams[j].cam_from_world
    elif kind == "t_scale":
        pose = Rigid3(pose.R, pose.t * 10.0 ** _pick(rng, (-9, -3, 3, 9)))
    elif kind == "rotation":
        q = rng.normal(size=4)
        pose = Rigid3(matrix_from_quaternion(q), pose.t)
    else:
        cams = [Camera(x.name, x.width, x.height, c.K, c.dist, c.cam_from_world) for x in cams]
    if kind != "all_same":
        cams[i] = Camera(c.name, c.width, c.height, K, dist, pose)
    save_rig(Rig(tuple(cams)), path)
    return f"rig: odd numbers ({kind}, camera {i})"


def mutate(root: Path, rng: np.random.Generator, *, rig_only: bool = False) -> list[str]:
    """Apply 1-3 seeded mutations to the capture at ``root``; describe them."""
    done = []
    if rng.random() < 0.25:  # alone: so that the commands get to run on it
        return [_odd_rig(rng, root / "rig.yaml")]
    for _ in range(int(rng.integers(1, 3 if rig_only else 4))):
        rig_path = root / "rig.yaml"
        if rig_only or (rng.random() < 0.5 and rig_path.exists()):
            if not rig_path.exists():
                break
            data, what = _rig_text_mutation(rng, rig_path.read_bytes())
            rig_path.write_bytes(data)
        else:
            what = _capture_mutation(rng, root)
        done.append(what)
    return done


# -- checks ----------------------------------------------------------------------------

@dataclass
class Result:
    case: int
    mutations: list[str]
    outcomes: dict[str, str] = field(default_factory=dict)  # check -> ok/input_error/...
    details: dict[str, str] = field(default_factory=dict)   # check -> message / traceback

    @property
    def failed(self) -> list[str]:
        return [c for c, o in self.outcomes.items() if o in FAILURES]


def _names_file(message: str, root: Path) -> bool:
    return str(root) in message


def _check_rig(root: Path) -> tuple[str, str]:
    path = root / "rig.yaml"
    if not path.exists():
        return "ok", "no rig.yaml"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            rig = load_rig(path)
        except InputError as e:
            return ("input_error" if _names_file(str(e), root) else "unnamed"), str(e)
    for w in caught:
        if issubclass(w.category, InputWarning) and str(path) not in str(w.message):
            return "unnamed", f"warning without the file: {w.message}"
    for cam in rig.cameras:  # a loaded rotation is a rotation, whatever the file held
        R = cam.cam_from_world.R
        if orthonormality_error(R) > ROTATION_TOL or np.linalg.det(R) < 0:
            return "crash", f"{cam.name}: loaded R is not a rotation"
    projected = any(issubclass(w.category, InputWarning) for w in caught)
    return "ok", f"{len(rig)} cameras" + (", R projected" if projected else "")


def _check_library(root: Path) -> tuple[str, str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        outcome = _read_capture(root)
    for w in caught:
        if issubclass(w.category, InputWarning) and str(root) not in str(w.message):
            return "unnamed", f"warning without the file: {w.message}"
    return outcome


def _read_capture(root: Path) -> tuple[str, str]:
    try:
        cap = open_capture(root)
        problems = validate(cap)
        for p in problems:
            if not _names_file(p, root):
                return "unnamed", f"validate: {p}"
        for _ in cap.frames():
            pass
    except InputError as e:
        return ("input_error" if _names_file(str(e), root) else "unnamed"), str(e)
    return ("input_error", problems[0]) if problems else ("ok", f"{len(cap)} frames")


def _run_cli(argv: list[str]) -> tuple[int, str]:
    from opticnav.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), \
            warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        rc = main(argv)
    return rc, err.getvalue()


def _check_cli(command: str, root: Path, out: Path, detector: str = "mser") -> tuple[str, str]:
    argv = {"info": ["info", str(root)],
            "skin": ["skin", str(root), "--out", str(out), "--quiet", "--detector", detector,
                     "--surface", "plane"],
            "markers": ["markers", str(root), "--out", str(out), "--no-progress"]}[command]
    rc, err = _run_cli(argv)
    if "Traceback" in err:
        return "crash", err
    if rc == 0:
        return "ok", ""
    if rc != 2:
        return "bad_exit", f"exit {rc}: {err}"
    if not _names_file(err, root):
        return "unnamed", err
    if command != "info" and out.exists() and any(out.iterdir()):
        return "half_written", f"{sorted(p.name for p in out.iterdir())} after: {err}"
    return "input_error", err.strip().splitlines()[-1]


def run_case(base: Path, work: Path, seed: int, case: int, *,
             commands=("rig", "library", "info"), rig_only: bool = False) -> Result:
    """Copy ``base`` to ``work``, mutate it (seeded by ``(seed, case)``), run the checks."""
    rng = np.random.default_rng([seed, case])
    root = work / f"case{case}" / "capture"
    shutil.copytree(base, root)
    try:
        res = Result(case, mutate(root, rng, rig_only=rig_only))
    except Exception:  # noqa: BLE001 - a bug of this harness, reported as a failure
        res = Result(case, ["(mutation failed)"], {"mutate": "harness_error"},
                     {"mutate": traceback.format_exc()})
        shutil.rmtree(work / f"case{case}", ignore_errors=True)
        return res
    for check in commands:
        try:
            if check == "rig":
                o, d = _check_rig(root)
            elif check == "library":
                o, d = _check_library(root)
            else:
                o, d = _check_cli(check, root, work / f"case{case}" / f"out_{check}",
                                  detector=("mser", "surf", "both")[case % 3])
        except Exception:  # noqa: BLE001 - any other exception is what the fuzz looks for
            o, d = "crash", traceback.format_exc()
        res.outcomes[check] = o
        res.details[check] = d
    shutil.rmtree(work / f"case{case}", ignore_errors=True)
    return res


# -- many cases, outside the test-suite ----------------------------------------------------

def _worker(args) -> None:
    """Read case numbers on stdin, write one JSON result per line."""
    work = Path(args.work)
    commands_all = tuple(args.commands.split(","))
    for line in sys.stdin:
        case = int(line)
        cmds = commands_all if case % args.cli_every == 0 else tuple(
            c for c in commands_all if c in ("rig", "library", "info"))
        r = run_case(Path(args.base), work, args.seed, case, commands=cmds)
        print(json.dumps({"case": r.case, "mutations": r.mutations, "outcomes": r.outcomes,
                          "details": {k: v[-2000:] for k, v in r.details.items()}}), flush=True)


def _driver(args) -> int:
    tmp = Path(tempfile.mkdtemp(prefix="opticnav-fuzz-"))
    base = make_base_capture(tmp / "base")
    work = tmp / "work"
    work.mkdir()
    cmd = [sys.executable, __file__, "--worker", "--base", str(base), "--work", str(work),
           "--seed", str(args.seed), "--commands", args.commands,
           "--cli-every", str(args.cli_every)]
    counts: Counter = Counter()
    failures = []
    t0 = time.perf_counter()
    proc = None
    for case in range(args.cases):
        if proc is None:
            proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    text=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
        proc.stdin.write(f"{case}\n")
        proc.stdin.flush()
        ready, _, _ = select.select([proc.stdout], [], [], args.timeout)
        line = proc.stdout.readline() if ready else None
        if not line:  # the worker died (a hard crash) or hangs on this case
            kind = "hard_crash" if ready else "hang"
            if not ready:
                proc.kill()
            rc = proc.wait()
            failures.append({"case": case, "outcomes": {"process": kind},
                             "details": {"process": f"worker exited {rc}"}})
            counts[f"process:{kind}"] += 1
            proc = None
            continue
        r = json.loads(line)
        for check, o in r["outcomes"].items():
            counts[f"{check}:{o}"] += 1
        if any(o in FAILURES for o in r["outcomes"].values()):
            failures.append(r)
        if args.progress and (case + 1) % args.progress == 0:
            print(f"{case + 1} cases, {len(failures)} failing, "
                  f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    if proc is not None:
        proc.stdin.close()
        proc.wait()
    wall = time.perf_counter() - t0
    print(f"{args.cases} cases (seed {args.seed}) in {wall:.0f} s; failing cases: {len(failures)}")
    for key in sorted(counts):
        print(f"  {key:28s} {counts[key]}")
    classes: dict[str, list[int]] = {}
    for f in failures:
        for check, o in f["outcomes"].items():
            if o in FAILURES:
                last = f["details"][check].strip().splitlines()[-1:] or [""]
                key = f"{check}: {o}: {re.sub(r'/tmp/[^ :]*', 'PATH', last[0])[:160]}"
                classes.setdefault(key, []).append(f["case"])
    for key, cases in sorted(classes.items(), key=lambda kv: -len(kv[1])):
        print(f"  {len(cases):5d} x {key}   (cases {cases[:5]})")
    if args.show:
        for f in failures[:args.show]:
            print(json.dumps(f)[:4000])
    shutil.rmtree(tmp, ignore_errors=True)
    return 1 if failures else 0


def _main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--commands", default="rig,library,info,skin,markers")
    ap.add_argument("--cli-every", type=int, default=10,
                    help="run skin and markers on every N-th case (the others: readers, info)")
    ap.add_argument("--progress", type=int, default=500)
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per case")
    ap.add_argument("--show", type=int, default=0, help="print the first N failures in full")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--base", help=argparse.SUPPRESS)
    ap.add_argument("--work", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(args)
        return 0
    return _driver(args)


if __name__ == "__main__":
    sys.exit(_main())
