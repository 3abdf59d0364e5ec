"""rig.yaml from real calibrations: printed rotations, and malformed files (geometry/rig.py)."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest

from _data import SHARED_DATA
from opticnav.cli.main import main
from opticnav.errors import InputError, InputWarning
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig, load_rig, save_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import (
    PRINTED_ROTATION_TOL,
    ROTATION_TOL,
    matrix_from_quaternion,
    orthonormality_error,
    project_to_rotation,
    rotation_from_printed,
)

DINO = SHARED_DATA / "middlebury_multiview_dinoSparseRing"
DINO_BOX_M = (np.array([-0.061897, -0.018874, -0.057845]),
              np.array([0.010897, 0.068227, 0.015495]))


def _mat(name, rows, cols, values, indent="      "):
    return (f"{indent}{name}: !!opencv-matrix\n{indent}   rows: {rows}\n{indent}   cols: {cols}\n"
            f"{indent}   dt: d\n{indent}   data: [ {', '.join(values)} ]\n")


def _camera(name, K, R, t, dist=("0.",) * 5, size=(640, 480)):
    return (f"   -\n      name: {name}\n      width: {size[0]}\n      height: {size[1]}\n"
            + _mat("K", 3, 3, K) + _mat("dist", 1, 5, dist) + _mat("R", 3, 3, R)
            + _mat("t", 3, 1, t))


def _rig_text(cameras):
    return "%YAML:1.0\n---\nunits: mm\ncameras:\n" + "".join(cameras)


def _dino_rig_text():
    """rig.yaml of the dino's 16 views, K and R as printed in dinoSR_par.txt, t in mm."""
    lines = (DINO / "dinoSR_par.txt").read_text().split("\n")
    cams, printed = [], {}
    for line in lines[1:int(lines[0]) + 1]:
        f = line.split()
        name = f[0].removesuffix(".png")
        t_mm = [repr(float(v) * 1000.0) for v in f[19:22]]
        cams.append(_camera(name, f[1:10], f[10:19], t_mm))
        printed[name] = (np.array(f[1:10], float).reshape(3, 3),
                         np.array(f[10:19], float).reshape(3, 3), np.array(f[19:22], float))
    return _rig_text(cams), printed


def _load_recording(path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rig = load_rig(path)
    return rig, [w for w in caught if issubclass(w.category, InputWarning)]


# -- printed rotations ---------------------------------------------------------------

@pytest.mark.skipif(not (DINO / "dinoSR_par.txt").is_file(),
                    reason=f"shared data absent: {DINO}")
def test_dino_published_calibration_loads(tmp_path, capsys):
    text, printed = _dino_rig_text()
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    rig, warned = _load_recording(path)
    assert len(rig) == 16
    # one warning per load, naming the file and the cameras
    assert len(warned) == 1
    msg = str(warned[0].message)
    assert str(path) in msg and "cameras[dinoSR0001].R" in msg and "projected" in msg
    _, warned_again = _load_recording(path)
    assert len(warned_again) == 1
    lo, hi = DINO_BOX_M
    centre_m = (lo + hi) / 2
    for cam in rig.cameras:
        K, R_printed, t_m = printed[cam.name]
        R = cam.cam_from_world.R
        assert orthonormality_error(printed[cam.name][1]) > ROTATION_TOL  # what was rejected
        assert orthonormality_error(R) < 1e-14 and np.linalg.det(R) > 0
        assert np.abs(R - R_printed).max() < 1e-6
        # the published projection x = K [R | t] X (X in m) and ours (X in mm) agree
        corners_m = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                              for z in (lo[2], hi[2])] + [centre_m])
        x = (K @ (corners_m @ R_printed.T + t_m).T).T
        want = x[:, :2] / x[:, 2:]
        got = cam.project(corners_m * 1000.0)
        assert np.abs(got - want).max() < 0.01  # px
        # the object's centre is in view
        u, v = got[-1]
        assert 0 <= u < cam.width and 0 <= v < cam.height
    # the CLI says it once, on one line, and goes on
    assert main(["info", str(path)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("opticnav info: warning: ") and str(path) in err[0]


@pytest.mark.parametrize("decimals", [4, 5, 6, 8])
def test_rotations_printed_with_rounding_are_projected(tmp_path, decimals):
    rng = np.random.default_rng(decimals)
    cams, rounded = [], {}
    for i in range(6):
        R = matrix_from_quaternion(rng.normal(size=4))
        Rp = np.round(R, decimals)
        rounded[f"c{i}"] = (R, Rp)
        cams.append(_camera(f"c{i}", ["900.", "0.", "320.", "0.", "900.", "240.", "0.", "0.",
                                      "1."], [repr(float(v)) for v in Rp.ravel()],
                            [repr(float(100 * i)), "0.", "0."]))
    path = tmp_path / "rig.yaml"
    path.write_text(_rig_text(cams))
    rig, warned = _load_recording(path)
    deviations = [orthonormality_error(Rp) for _, Rp in rounded.values()]
    assert max(deviations) <= PRINTED_ROTATION_TOL
    assert len(warned) == (1 if max(deviations) > ROTATION_TOL else 0)
    for cam in rig.cameras:
        R_true, Rp = rounded[cam.name]
        R = cam.cam_from_world.R
        np.testing.assert_allclose(R, project_to_rotation(Rp), atol=1e-15)
        assert orthonormality_error(R) < 1e-14 and np.linalg.det(R) > 0
        # the nearest rotation is at least as close to the true one as the printed matrix
        assert np.abs(R - R_true).max() <= np.abs(Rp - R_true).max() + 1e-15
        # and the rig behaves: inverse and composition stay in Rigid3's tolerance
        assert orthonormality_error((cam.cam_from_world.inverse() @ cam.cam_from_world).R) < 1e-14


def test_near_tolerance_rotation_is_made_exact(tmp_path):
    """R within Rigid3's 1e-6 but whose transpose is not: loaded, it inverts without error."""
    rng = np.random.default_rng(3)
    R = matrix_from_quaternion(rng.normal(size=4))
    for _ in range(1000):
        Rn = R + rng.normal(0, 3e-7, (3, 3))
        if orthonormality_error(Rn) <= ROTATION_TOL < orthonormality_error(Rn.T):
            break
    else:
        pytest.fail("no such matrix found")
    with pytest.raises(ValueError):
        Rigid3(Rn).inverse()  # what crashed `opticnav info` on a rig holding Rn
    path = tmp_path / "rig.yaml"
    path.write_text(_rig_text([_camera("a", ["900.", "0.", "320.", "0.", "900.", "240.", "0.",
                                             "0.", "1."], [repr(float(v)) for v in Rn.ravel()],
                                       ["0.", "0.", "0."])]))
    rig, warned = _load_recording(path)
    assert warned == []  # below Rigid3's tolerance: no word about it
    rig["a"].cam_from_world.inverse()
    assert orthonormality_error(rig["a"].cam_from_world.R) < 1e-14


def test_rigid3_stays_strict():
    R = np.round(matrix_from_quaternion([0.3, 0.1, -0.5, 0.8]), 4)
    with pytest.raises(ValueError, match="not orthonormal"):
        Rigid3(R)


@pytest.mark.parametrize(("R", "reason"), [
    (np.round(matrix_from_quaternion([0.3, 0.1, -0.5, 0.8]), 2), "not a rotation"),
    (np.diag([1.0, 1.0, -1.0]), "reflection"),
    (-np.round(matrix_from_quaternion([0.3, 0.1, -0.5, 0.8]), 6), "reflection"),
    (1.001 * np.eye(3), "not a rotation"),
    (np.zeros((3, 3)), "not a rotation"),
    (np.ones((3, 3)), "not a rotation"),
])
def test_what_is_not_a_rotation_is_rejected(tmp_path, R, reason):
    path = tmp_path / "rig.yaml"
    path.write_text(_rig_text([_camera("cam1", ["900.", "0.", "320.", "0.", "900.", "240.", "0.",
                                                "0.", "1."], [repr(float(v)) for v in R.ravel()],
                                       ["0.", "0.", "0."])]))
    with pytest.raises(InputError, match=reason) as info:
        load_rig(path)
    assert info.value.path == str(path) and info.value.field == "cameras[cam1].R"
    with pytest.raises(ValueError, match=reason):
        rotation_from_printed(R)


def test_printed_tolerance_separates_4_from_3_decimals():
    """The tolerance fits 4-decimal printouts (all of them) and refuses 3 (nearly all)."""
    rng = np.random.default_rng(11)  # not the seed the tolerance was chosen on
    Rs = [matrix_from_quaternion(q) for q in rng.normal(size=(2000, 4))]
    dev4 = np.array([orthonormality_error(np.round(R, 4)) for R in Rs])
    dev3 = np.array([orthonormality_error(np.round(R, 3)) for R in Rs])
    assert np.all(dev4 <= PRINTED_ROTATION_TOL)
    assert np.mean(dev3 > PRINTED_ROTATION_TOL) > 0.99


def test_saved_rig_round_trips_exactly(tmp_path):
    R = matrix_from_quaternion([0.3, 0.1, -0.5, 0.8])
    rig = Rig((Camera("a", 64, 48, np.array([[80.0, 0, 32], [0, 80, 24], [0, 0, 1]]),
                      np.zeros(5), Rigid3(R, [1.0, 2.0, 3.0])),))
    save_rig(rig, tmp_path / "rig.yaml")
    back, warned = _load_recording(tmp_path / "rig.yaml")
    assert warned == []
    np.testing.assert_array_equal(back["a"].cam_from_world.R, R)


# -- malformed rig files: every cv2 crash class, an InputError naming file and field ---------

GOOD_K = ["900.", "0.", "320.", "0.", "900.", "240.", "0.", "0.", "1."]
GOOD_R = ["1.", "0.", "0.", "0.", "1.", "0.", "0.", "0.", "1."]


K_BLOCK = ("      K: !!opencv-matrix\n         rows: 3\n         cols: 3\n         dt: d\n"
           f"         data: [ {', '.join(GOOD_K)} ]\n")


@pytest.mark.parametrize(("new_k", "field", "reason"), [
    (K_BLOCK.replace("900., 0., 320., ", "900., 0., "), "cameras[cam1].K",
     "rows x cols = 3x3 but data has 8 values"),
    (K_BLOCK.replace("         rows: 3\n", ""), "cameras[cam1].K", "missing 'rows'"),
    (K_BLOCK.replace("         rows: 3\n         cols: 3\n", ""), "cameras[cam1].K",
     "missing 'rows'"),
    (K_BLOCK.replace("         dt: d\n", ""), "cameras[cam1].K", "missing 'dt'"),
    (K_BLOCK.replace("         dt: d\n", "         dt: z\n"), "cameras[cam1].K", "dt 'z'"),
    (K_BLOCK.replace("data: [ 900.", "data: [ abc"), "cameras[cam1].K", "data[0] is 'abc'"),
    (K_BLOCK.split("         data")[0], "cameras[cam1].K", "missing 'data'"),
    ("      K: 5\n", "cameras[cam1].K", "not an !!opencv-matrix"),
    (K_BLOCK.replace("rows: 3", "rows: 0"), "cameras[cam1].K", "'rows' must be a positive"),
])
def test_malformed_matrix_in_rig(tmp_path, capsys, new_k, field, reason):
    text = _rig_text([_camera("cam1", GOOD_K, GOOD_R, ["0.", "0.", "0."]),
                      _camera("cam2", GOOD_K, GOOD_R, ["100.", "0.", "0."])])
    assert K_BLOCK in text
    text = text.replace(K_BLOCK, new_k, 1)
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        load_rig(path)
    assert (info.value.path, info.value.field) == (str(path), field)
    assert reason in str(info.value)
    # as a user sees it: exit 2, one line naming the file and the field, no traceback
    assert main(["info", str(path)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip() == f"opticnav info: error: {path}: field '{field}': {info.value.reason}"


@pytest.mark.parametrize(("text", "field", "reason"), [
    ("%YAML:1.0\n---\nunits: mm\ncameras:\n   - cam1\n   - cam2\n", "cameras[0]",
     "expected a map"),
    ("%YAML:1.0\n---\nunits: mm\ncameras:\n   - [1, 2]\n", "cameras[0]", "expected a map"),
    ("%YAML:1.0\n---\n- a\n- b\n", None, "top level is not a map"),
    ("%YAML:1.0\n---\nunits: 5\ncameras: []\n", "units", "the string 'mm'"),
    ("%YAML:1.0\n---\nunits: mm\ncameras: {a: 1}\n", "cameras", "missing or empty"),
    ("%YAML:1.0\n---\nunits: mm\ncameras:\n   - name: \"cam1\\n\"\n", "cameras[0].name",
     "must match"),
    ("%YAML:1.0\n---\nunits: mm\ncameras:\n   - name: {a: 1}\n", "cameras[0].name",
     "not a string"),
    ("%YAML:1.0\n---\nunits: mm\ncameras:\n   - name: a\n     width: 1e308\n",
     "cameras[a].width", "out of range"),
    ("%YAML:1.0\n---\nunits: " + "m" * 100000 + "\n", "units", "units must be 'mm'"),
])
def test_malformed_structure(tmp_path, text, field, reason):
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        load_rig(path)
    assert (info.value.path, info.value.field) == (str(path), field)
    assert reason in str(info.value)
    assert len(str(info.value)) < 400 + len(str(path))  # a bad value is quoted, not dumped


def test_name_that_is_not_utf8(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_bytes(b"%YAML:1.0\n---\nunits: mm\ncameras:\n   - name: \xff\xfe\n")
    with pytest.raises(InputError, match=re.escape("not valid UTF-8")) as info:
        load_rig(path)
    assert info.value.field == "cameras[0].name"
