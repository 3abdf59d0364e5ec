"""TRE of a tracked patient motion (opticnav.evaluation.motion), on synthetic ground truth
with analytic answers: a breathing plane, the skin and the body truths."""

from __future__ import annotations

import json

import numpy as np
import pytest

from opticnav.cli.main import main
from opticnav.errors import InputError
from opticnav.evaluation.motion import evaluate_motion_files
from opticnav.geometry.rigid import Rigid3
from opticnav.io.atomic import write_csv
from opticnav.skin.motion_io import MotionRow, write_motion

NORMAL = np.array([0.0, 0.0, -1.0])  # the skin's normal, towards the cameras (at z = 0)
BREATH = [0.0, 0.5, 1.0, 0.5]


def _body(k: int) -> Rigid3:
    return Rigid3.from_rodrigues([0.0, 0.01 * k, 0.005 * k], [2.0 * k, -1.0 * k, 0.5 * k])


def _skin(k: int) -> Rigid3:
    """The skin's motion: breathing towards the cameras, then the body's."""
    return _body(k) @ Rigid3(np.eye(3), BREATH[k] * NORMAL)


def _gt(tmp_path, rng):
    gt = tmp_path / "gt"
    pts = np.column_stack([rng.uniform(-80, 80, 50), rng.uniform(-100, 100, 50),
                           np.full(50, 650.0)])
    rows, feats, surfs = [], [], []
    for k in range(4):
        b = _body(k)
        rows.append((k, *b.t, *b.rvec, BREATH[k], 0.0))
        for i, p in enumerate(_skin(k).apply(pts)):
            feats.append((k, i, *p, 1.0))
        n = b.R @ NORMAL
        surfs.append({"frame": k, "type": "plane",
                      "point_mm": _skin(k).apply(np.array([[0, 0, 650.0]]))[0].tolist(),
                      "normal": n.tolist()})
    write_csv(gt / "patient_motion.csv", ("frame", "x_mm", "y_mm", "z_mm", "rx", "ry", "rz",
                                          "breathing_mm", "hidden_fraction"), rows)
    write_csv(gt / "skin_features.csv", ("frame", "id", "x_mm", "y_mm", "z_mm",
                                         "diameter_mm"), feats)
    (gt / "surface.json").write_text(json.dumps({"frames": surfs}))
    return gt, pts


def _est(tmp_path, poses, name="est"):
    out = tmp_path / name
    write_motion(out / "patient_motion.csv",
                 [MotionRow(k, "OK" if p is not None else "LOST", p, 100, 0.05)
                  for k, p in enumerate(poses)])
    return out / "patient_motion.csv"


def test_exact_skin_motion_has_zero_skin_tre_and_the_breathing_as_body_tre(tmp_path):
    gt, _ = _gt(tmp_path, np.random.default_rng(0))
    est = _est(tmp_path, [Rigid3()] + [_skin(k) for k in (1, 2, 3)])
    r = evaluate_motion_files(est, gt / "patient_motion.csv")
    assert r["reference_frame"] == 0 and r["n_frames"] == 3 and r["tracked_share"] == 1.0
    skin, body = r["truths"]["skin"], r["truths"]["body"]
    for d in ("0", "40", "60", "80"):
        assert skin["tre_mm"][d]["max"] < 1e-9
        # against the body truth: the breathing offset, everywhere the same
        assert body["tre_mm"][d]["max"] == pytest.approx(1.0, abs=1e-9)
        assert body["tre_mm"][d]["rms"] == pytest.approx(np.sqrt(np.mean(np.square(
            BREATH[1:]))), abs=1e-9)
    assert skin["rotation_error_deg"]["max"] < 1e-7
    assert r["nonrigid_mm"]["max"] < 1e-9  # a breathing plane moves rigidly


def test_tre_grows_with_depth_as_the_rotation_error_says(tmp_path):
    """An estimate rotated by 0.02 deg about the skin's centre: TRE = angle x distance to
    the centre, so it grows with depth; an estimate shifted by 0.05 mm: 0.05 everywhere."""
    gt, pts = _gt(tmp_path, np.random.default_rng(1))
    c = np.array([0.0, 0.0, 650.0])
    a = np.radians(0.02)
    rot = Rigid3.from_rodrigues([a, 0, 0], c - Rigid3.from_rodrigues([a, 0, 0], [0, 0, 0])
                                .apply(c[None])[0])
    est = _est(tmp_path, [Rigid3()] + [_skin(k) @ rot for k in (1, 2, 3)], "rot")
    r = evaluate_motion_files(est, gt / "patient_motion.csv")
    tre = r["truths"]["skin"]["tre_mm"]
    for d in (0.0, 40.0, 80.0):
        p = pts + d * np.array([0, 0, 1.0])  # beneath = away from the cameras
        expect = a * np.linalg.norm((p - c)[:, 1:], axis=1)  # distance to the x axis
        assert tre[f"{d:g}"]["max"] == pytest.approx(expect.max(), rel=1e-3)
    assert r["truths"]["skin"]["rotation_error_deg"]["max"] == pytest.approx(0.02, rel=1e-6)
    shift = Rigid3(np.eye(3), [0.03, 0.0, 0.04])
    est = _est(tmp_path, [Rigid3()] + [shift @ _skin(k) for k in (1, 2, 3)], "shift")
    r = evaluate_motion_files(est, gt / "patient_motion.csv")
    for s in r["truths"]["skin"]["tre_mm"].values():
        assert s["min"] == pytest.approx(0.05) and s["max"] == pytest.approx(0.05)


def test_lost_frames_and_the_cli(tmp_path, capsys):
    gt, _ = _gt(tmp_path, np.random.default_rng(2))
    est = _est(tmp_path, [Rigid3(), _skin(1), None, _skin(3)])
    r = evaluate_motion_files(est, gt / "patient_motion.csv")
    assert r["lost_frames"] == [2] and r["tracked_share"] == pytest.approx(2 / 3)
    assert main(["evaluate-motion", str(est), str(gt / "patient_motion.csv"), "--out",
                 str(tmp_path / "ev")]) == 0
    out = capsys.readouterr().out
    assert "2/3 frames tracked" in out and "TRE against the skin truth" in out
    assert json.loads((tmp_path / "ev" / "motion_evaluation.json").read_text())["n_ok"] == 2


def test_no_reference_row(tmp_path, capsys):
    gt, _ = _gt(tmp_path, np.random.default_rng(3))
    est = _est(tmp_path, [_skin(k) for k in (1, 2, 3, 3)])
    with pytest.raises(InputError, match="reference"):
        evaluate_motion_files(est, gt / "patient_motion.csv")
    # given, frame 0 is then a tracked frame like any other (a grid from elsewhere)
    r = evaluate_motion_files(est, gt / "patient_motion.csv", reference_frame=0)
    assert r["n_frames"] == 4
    assert main(["evaluate-motion", str(est), str(gt / "none.csv")]) == 2
    assert "not found" in capsys.readouterr().err
