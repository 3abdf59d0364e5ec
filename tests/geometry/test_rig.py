"""Rig and rig.yaml I/O against cv2.FileStorage (rig.py)."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from opticnav.errors import InputError
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig, load_rig, save_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.geometry.rotation import matrix_from_rodrigues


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


# -- the rolling shutter's row time (line_time_us, optional per camera) -------------------

def test_line_time_round_trip_and_contract_yaml(tmp_path):
    rig = make_rig(2).with_line_times({"cam1": 9.26})
    assert rig.line_time_us("cam1") == 9.26 and rig.line_time_us("cam2") == 0.0
    save_rig(rig, tmp_path / "rig.yaml")
    fs = cv2.FileStorage(str(tmp_path / "rig.yaml"), cv2.FILE_STORAGE_READ)
    cams = fs.getNode("cameras")
    assert cams.at(0).getNode("line_time_us").real() == 9.26
    assert cams.at(1).getNode("line_time_us").empty()  # global shutter: not written
    fs.release()
    back = load_rig(tmp_path / "rig.yaml")
    assert back.line_times_us == {"cam1": 9.26}
    # hand-written, as the contract's paragraph says (an integer, and 0 = global)
    text = _rig_yaml(_camera_yaml("a") + "      line_time_us: 10\n",
                     _camera_yaml("b") + "      line_time_us: 0.\n")
    (tmp_path / "hand.yaml").write_text(text)
    assert load_rig(tmp_path / "hand.yaml").line_times_us == {"a": 10.0}


@pytest.mark.parametrize(("value", "reason"), [("-1.", ">= 0"), ("fast", "expected a number"),
                                               (".nan", "finite")])
def test_bad_line_time_names_the_field(tmp_path, value, reason):
    path = tmp_path / "rig.yaml"
    path.write_text(_rig_yaml(_camera_yaml("cam1") + f"      line_time_us: {value}\n"))
    with pytest.raises(InputError) as info:
        load_rig(path)
    assert info.value.field == "cameras[cam1].line_time_us" and reason in str(info.value)


def test_rig_line_times_are_validated():
    rig = make_rig(1)
    with pytest.raises(ValueError, match="no camera named 'x'"):
        rig.with_line_times({"x": 1.0})
    with pytest.raises(ValueError, match=r"line_times_us\[cam1\]"):
        rig.with_line_times({"cam1": -2.0})
