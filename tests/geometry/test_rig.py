"""Rig and rig.yaml I/O against cv2.FileStorage (rig.py); rig files from real calibrations
(printed rotations), malformed files, and a seeded fuzz of the reader."""

from __future__ import annotations

import re
import warnings
from collections import Counter

import cv2
import numpy as np
import pytest

from _data import SHARED_DATA
from _fuzz import FAILURES, make_base_capture, run_case
from opticnav.cli.main import main
from opticnav.errors import InputError, InputWarning
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig, load_rig, save_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import (
    PRINTED_ROTATION_TOL,
    ROTATION_TOL,
    matrix_from_quaternion,
    matrix_from_rodrigues,
    orthonormality_error,
    project_to_rotation,
    rotation_from_printed,
)


def make_rig(n=4, seed=0) -> Rig:
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(n):
        K = np.array([[1480.0 + rng.normal(), 0, 1296.0 + rng.normal()],
                      [0, 1478.0 + rng.normal(), 960.0 + rng.normal()], [0, 0, 1]])
        dist = rng.normal(0, 0.05, 5)
        pose = (Rigid3() if i == 0 else
                Rigid3(matrix_from_rodrigues(rng.uniform(-0.3, 0.3, 3)), rng.uniform(-200, 200, 3)))
        cams.append(Camera(f"cam{i + 1}", 2592, 1920, K, dist, pose))
    return Rig(tuple(cams))


def test_rig_pairs_and_relative_poses():
    rig = make_rig(4)
    assert rig.pairs() == [("cam1", "cam2"), ("cam1", "cam3"), ("cam1", "cam4"),
                           ("cam2", "cam3"), ("cam2", "cam4"), ("cam3", "cam4")]
    assert len(rig) == 4 and "cam3" in rig and "cam9" not in rig
    b_from_a = rig.b_from_a("cam2", "cam3")
    x_world = np.array([[10.0, -20.0, 600.0]])
    x2 = rig["cam2"].world_to_cam(x_world)
    np.testing.assert_allclose(b_from_a.apply(x2), rig["cam3"].world_to_cam(x_world), atol=1e-9)
    np.testing.assert_allclose(rig.baseline_mm("cam1", "cam2"),
                               np.linalg.norm(rig["cam2"].center_world), rtol=1e-12)
    np.testing.assert_allclose(rig.convergence_deg("cam1", "cam1"), 0.0, atol=1e-6)
    with pytest.raises(KeyError, match="cam9"):
        rig["cam9"]


def test_rig_validation():
    cam = make_rig(1).cameras[0]
    with pytest.raises(ValueError, match="duplicate camera names"):
        Rig((cam, cam))
    with pytest.raises(ValueError, match="at least one camera"):
        Rig(())


def test_save_rig_read_back_by_cv2_filestorage(tmp_path):
    rig = make_rig(4)
    path = tmp_path / "rig.yaml"
    save_rig(rig, path)
    assert path.read_text().startswith("%YAML:1.0")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.getNode("units").string() == "mm"
    seq = fs.getNode("cameras")
    assert seq.size() == 4
    for i, cam in enumerate(rig.cameras):
        node = seq.at(i)
        assert node.getNode("name").string() == cam.name
        assert int(node.getNode("width").real()) == cam.width
        assert int(node.getNode("height").real()) == cam.height
        np.testing.assert_array_equal(node.getNode("K").mat(), cam.K)
        np.testing.assert_array_equal(node.getNode("dist").mat(), cam.dist.reshape(1, 5))
        np.testing.assert_array_equal(node.getNode("R").mat(), cam.cam_from_world.R)
        np.testing.assert_array_equal(node.getNode("t").mat(), cam.cam_from_world.t.reshape(3, 1))
    fs.release()
    back = load_rig(path)
    for a, b in zip(rig.cameras, back.cameras):
        assert a.name == b.name and a.size == b.size
        np.testing.assert_array_equal(a.K, b.K)
        np.testing.assert_array_equal(a.dist, b.dist)
        np.testing.assert_array_equal(a.cam_from_world.R, b.cam_from_world.R)
        np.testing.assert_array_equal(a.cam_from_world.t, b.cam_from_world.t)


def test_load_rig_written_by_cv2_filestorage(tmp_path):
    rig = make_rig(2, seed=1)
    path = tmp_path / "rig.yaml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("units", "mm")
    fs.startWriteStruct("cameras", cv2.FILE_NODE_SEQ)
    for c in rig.cameras:
        fs.startWriteStruct("", cv2.FILE_NODE_MAP)
        fs.write("name", c.name)
        fs.write("width", c.width)
        fs.write("height", c.height)
        fs.write("K", c.K)
        fs.write("dist", c.dist.reshape(1, 5))
        fs.write("R", c.cam_from_world.R)
        fs.write("t", c.cam_from_world.t.reshape(3, 1))
        fs.endWriteStruct()
    fs.endWriteStruct()
    fs.release()
    back = load_rig(path)
    assert back.names == ["cam1", "cam2"]
    np.testing.assert_array_equal(back["cam2"].cam_from_world.R, rig["cam2"].cam_from_world.R)
    np.testing.assert_array_equal(back["cam2"].dist, rig["cam2"].dist)


def _mat(name, rows, cols, data, indent="      "):
    vals = ", ".join(repr(float(v)) if np.isfinite(v) else ".nan" for v in data)
    return (f"{indent}{name}: !!opencv-matrix\n{indent}   rows: {rows}\n{indent}   cols: {cols}\n"
            f"{indent}   dt: d\n{indent}   data: [ {vals} ]\n")


def _camera_yaml(name="cam1", *, K=(900.0, 0, 320, 0, 900, 240, 0, 0, 1), drop=(),
                 K_shape=(3, 3), width="640"):
    parts = {"name": f"      name: {name}\n", "width": f"      width: {width}\n",
             "height": "      height: 480\n",
             "K": _mat("K", *K_shape, K),
             "dist": _mat("dist", 1, 5, [-0.1, 0.01, 0.0, 0.0, 0.0]),
             "R": _mat("R", 3, 3, np.eye(3).ravel()),
             "t": _mat("t", 3, 1, [0.0, 0.0, 0.0])}
    return "   -\n" + "".join(v for k, v in parts.items() if k not in drop)


def _rig_yaml(*cams):
    return "%YAML:1.0\n---\nunits: mm\ncameras:\n" + "".join(cams)


def test_load_hand_written_contract_yaml(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_text(_rig_yaml(_camera_yaml("cam1"), _camera_yaml("cam2")))
    rig = load_rig(path)
    assert rig.names == ["cam1", "cam2"]
    np.testing.assert_array_equal(rig["cam1"].K, [[900, 0, 320], [0, 900, 240], [0, 0, 1]])
    np.testing.assert_array_equal(rig["cam2"].dist, [-0.1, 0.01, 0, 0, 0])


@pytest.mark.parametrize(("text", "field", "reason"), [
    (_rig_yaml(_camera_yaml(drop=("K",))), "cameras[cam1].K", "missing"),
    (_rig_yaml(_camera_yaml(drop=("t",))), "cameras[cam1].t", "missing"),
    (_rig_yaml(_camera_yaml(drop=("name",))), "cameras[0].name", "missing"),
    (_rig_yaml(_camera_yaml(drop=("width",))), "cameras[cam1].width", "missing"),
    (_rig_yaml(_camera_yaml(K=(900.0, 0, 320, 0, np.nan, 240, 0, 0, 1))), "cameras[cam1].K",
     "NaN"),
    (_rig_yaml(_camera_yaml(K=(900.0, 0, 0, 900), K_shape=(2, 2))), "cameras[cam1].K",
     "expected 3x3"),
    (_rig_yaml(_camera_yaml("cam1"), _camera_yaml("cam1")), "cameras", "duplicate"),
    (_rig_yaml(_camera_yaml("bad.name")), "cameras[0].name", "must match"),
    (_rig_yaml(_camera_yaml(width="wide")), "cameras[cam1].width", "integer"),
    ("%YAML:1.0\n---\nunits: inch\ncameras: []\n", "units", "units must be 'mm'"),
    ("%YAML:1.0\n---\nunits: mm\n", "cameras", "missing"),
])
def test_malformed_rig_names_file_and_field(tmp_path, text, field, reason):
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    with pytest.raises(InputError, match=re.escape(str(path))) as info:
        load_rig(path)
    assert info.value.field == field
    assert f"field '{field}'" in str(info.value)
    assert reason in str(info.value)


@pytest.mark.parametrize("text", ["this is: [not, yaml\n  - {", "\x00\x01\x02 binary", ""])
def test_not_yaml(tmp_path, text):
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    with pytest.raises(InputError, match=re.escape(str(path))):
        load_rig(path)


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="rig file not found"):
        load_rig(tmp_path / "nope.yaml")


def test_save_rig_is_atomic_and_adds_suffix(tmp_path):
    rig = make_rig(2)
    save_rig(rig, tmp_path / "myrig")
    assert (tmp_path / "myrig.yaml").is_file()
    assert [p.name for p in tmp_path.iterdir()] == ["myrig.yaml"]  # no temporary left


# -- rig files from real calibrations: printed rotations; malformed files ----------------

DINO = SHARED_DATA / "middlebury_multiview_dinoSparseRing"
DINO_BOX_M = (np.array([-0.061897, -0.018874, -0.057845]),
              np.array([0.010897, 0.068227, 0.015495]))


def _pmat(name, rows, cols, values, indent="      "):
    """A matrix whose values are the printed tokens, verbatim (``_mat`` formats floats)."""
    return (f"{indent}{name}: !!opencv-matrix\n{indent}   rows: {rows}\n{indent}   cols: {cols}\n"
            f"{indent}   dt: d\n{indent}   data: [ {', '.join(values)} ]\n")


def _pcamera(name, K, R, t, dist=("0.",) * 5, size=(640, 480)):
    return (f"   -\n      name: {name}\n      width: {size[0]}\n      height: {size[1]}\n"
            + _pmat("K", 3, 3, K) + _pmat("dist", 1, 5, dist) + _pmat("R", 3, 3, R)
            + _pmat("t", 3, 1, t))


GOOD_K = ["900.", "0.", "320.", "0.", "900.", "240.", "0.", "0.", "1."]
GOOD_R = ["1.", "0.", "0.", "0.", "1.", "0.", "0.", "0.", "1."]


def _prig(cameras):
    return "%YAML:1.0\n---\nunits: mm\ncameras:\n" + "".join(cameras)


def _dino_rig_text():
    """rig.yaml of the dino's 16 views, K and R as printed in dinoSR_par.txt, t in mm."""
    lines = (DINO / "dinoSR_par.txt").read_text().split("\n")
    cams, printed = [], {}
    for line in lines[1:int(lines[0]) + 1]:
        f = line.split()
        name = f[0].removesuffix(".png")
        t_mm = [repr(float(v) * 1000.0) for v in f[19:22]]
        cams.append(_pcamera(name, f[1:10], f[10:19], t_mm))
        printed[name] = (np.array(f[1:10], float).reshape(3, 3),
                         np.array(f[10:19], float).reshape(3, 3), np.array(f[19:22], float))
    return _prig(cams), printed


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
        cams.append(_pcamera(f"c{i}", GOOD_K, [repr(float(v)) for v in Rp.ravel()],
                             [repr(float(100 * i)), "0.", "0."]))
    path = tmp_path / "rig.yaml"
    path.write_text(_prig(cams))
    rig, warned = _load_recording(path)
    deviations = [orthonormality_error(Rp) for _, Rp in rounded.values()]
    assert max(deviations) <= PRINTED_ROTATION_TOL
    assert len(warned) == (1 if max(deviations) > ROTATION_TOL else 0)
    for cam in rig.cameras:
        R_true, Rp = rounded[cam.name]
        R = cam.cam_from_world.R
        np.testing.assert_allclose(R, project_to_rotation(Rp), atol=1e-15)
        assert orthonormality_error(R) < 1e-14 and np.linalg.det(R) > 0
        # the nearest rotation to the printed matrix: no farther from it than the true one
        assert np.linalg.norm(R - Rp) <= np.linalg.norm(R_true - Rp) + 1e-15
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
    path.write_text(_prig([_pcamera("a", GOOD_K, [repr(float(v)) for v in Rn.ravel()],
                                    ["0.", "0.", "0."])]))
    rig, warned = _load_recording(path)
    assert warned == []  # below Rigid3's tolerance: no word about it
    rig["a"].cam_from_world.inverse()
    assert orthonormality_error(rig["a"].cam_from_world.R) < 1e-14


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
    path.write_text(_prig([_pcamera("cam1", GOOD_K, [repr(float(v)) for v in R.ravel()],
                                    ["0.", "0.", "0."])]))
    with pytest.raises(InputError, match=reason) as info:
        load_rig(path)
    assert info.value.path == str(path) and info.value.field == "cameras[cam1].R"
    with pytest.raises(ValueError, match=reason):
        rotation_from_printed(R)


def test_saved_rig_round_trips_exactly(tmp_path):
    R = matrix_from_quaternion([0.3, 0.1, -0.5, 0.8])
    rig = Rig((Camera("a", 64, 48, np.array([[80.0, 0, 32], [0, 80, 24], [0, 0, 1]]),
                      np.zeros(5), Rigid3(R, [1.0, 2.0, 3.0])),))
    save_rig(rig, tmp_path / "rig.yaml")
    back, warned = _load_recording(tmp_path / "rig.yaml")
    assert warned == []
    np.testing.assert_array_equal(back["a"].cam_from_world.R, R)


# -- malformed rig files: every cv2 crash class, an InputError naming file and field ---------


K_BLOCK = ("      K: !!opencv-matrix\n         rows: 3\n         cols: 3\n         dt: d\n"
           f"         data: [ {', '.join(GOOD_K)} ]\n")


def _rejected(path, text: str, field: str | None, reason: str) -> InputError:
    """Write ``text`` to ``path``; load_rig must raise an InputError naming it and ``field``."""
    path.write_text(text)
    with pytest.raises(InputError) as info:
        load_rig(path)
    assert (info.value.path, info.value.field) == (str(path), field)
    assert reason in str(info.value)
    return info.value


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
    text = _prig([_pcamera("cam1", GOOD_K, GOOD_R, ["0.", "0.", "0."]),
                  _pcamera("cam2", GOOD_K, GOOD_R, ["100.", "0.", "0."])])
    assert K_BLOCK in text
    path = tmp_path / "rig.yaml"
    error = _rejected(path, text.replace(K_BLOCK, new_k, 1), field, reason)
    # as a user sees it: exit 2, one line naming the file and the field, no traceback
    assert main(["info", str(path)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip() == f"opticnav info: error: {path}: field '{field}': {error.reason}"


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
    error = _rejected(path, text, field, reason)
    assert len(str(error)) < 400 + len(str(path))  # a bad value is quoted, not dumped


def test_name_that_is_not_utf8(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_bytes(b"%YAML:1.0\n---\nunits: mm\ncameras:\n   - name: \xff\xfe\n")
    with pytest.raises(InputError, match=re.escape("not valid UTF-8")) as info:
        load_rig(path)
    assert info.value.field == "cameras[0].name"


# -- seeded fuzz of the rig reader (tests/_fuzz.py) ----------------------------------------

FUZZ_SEED = 20260  # the mutator was written on other seeds (1, 7, 100-106)


@pytest.fixture(scope="module")
def fuzz_base(tmp_path_factory):
    return make_base_capture(tmp_path_factory.mktemp("fuzz") / "capture")


@pytest.mark.parametrize("block", range(4))
def test_fuzz_rig_reader(fuzz_base, tmp_path, block):
    """100 cases per block, rig.yaml mutated only (lines dropped, duplicated, swapped,
    re-indented; numbers, sizes, dt, names changed; bits flipped; truncated; keys and
    cameras removed; rotations perturbed or reflected; valid extreme numbers): load_rig
    gives proper rotations or an InputError naming the file, nothing else."""
    results = [run_case(fuzz_base, tmp_path, FUZZ_SEED, c, commands=("rig",), rig_only=True)
               for c in range(block * 100, block * 100 + 100)]
    counts = Counter(r.outcomes["rig"] for r in results)
    failed = [f"case {r.case} {r.mutations}: {r.outcomes['rig']}: {r.details['rig'][-1500:]}"
              for r in results if r.failed]
    assert failed == []
    # both outcomes occur: the mutations are neither all harmless nor all fatal
    assert counts["ok"] >= 10 and counts["input_error"] >= 30, counts
    assert not set(counts) & set(FAILURES)
