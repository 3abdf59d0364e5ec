"""The reference grid's file and its rig identity (opticnav.skin.reference_grid); the grid
built from a rendered phantom is tested in test_tracking_acceptance.py."""

from __future__ import annotations

import numpy as np
import pytest

from _patient import four_camera_rig, synthetic_grid
from opticnav.errors import InputError
from opticnav.geometry.camera import Camera
from opticnav.geometry.rig import Rig, load_rig, save_rig
from opticnav.geometry.rigid import Rigid3
from opticnav.skin.reference_grid import GridOptions, RigIdentity, load_grid, save_grid

RIG = four_camera_rig()


def _with_camera(rig: Rig, i: int, **changes) -> Rig:
    cams = list(rig.cameras)
    c = cams[i]
    kw = dict(name=c.name, width=c.width, height=c.height, K=c.K, dist=c.dist,
              cam_from_world=c.cam_from_world)
    kw.update(changes)
    cams[i] = Camera(**kw)
    return Rig(tuple(cams))


def test_rig_identity_survives_the_rig_file(tmp_path):
    save_rig(RIG, tmp_path / "rig.yaml")
    RigIdentity.of(RIG).check(load_rig(tmp_path / "rig.yaml"))


@pytest.mark.parametrize("change, field", [
    (dict(name="camX"), "cameras"),
    (dict(width=2590), "sizes[cam2]"),
    (dict(K=np.array([[3451.0, 0, 1296], [0, 3450, 960], [0, 0, 1]])), "intrinsics_sha"),
    (dict(dist=np.array([0.021, -0.01, 0, 0, 0])), "intrinsics_sha"),
    (dict(cam_from_world=Rigid3.from_rodrigues([0, 0.001, 0], [1, 0, 0])), "extrinsics_sha"),
])
def test_another_rig_is_refused_naming_the_field(change, field, tmp_path):
    other = _with_camera(RIG, 1, **change)
    with pytest.raises(InputError) as e:
        RigIdentity.of(RIG).check(other, path=tmp_path / "grid.npz")
    assert e.value.field == field and "another rig" in str(e.value)
    assert str(tmp_path / "grid.npz") in str(e.value)


def test_grid_file_round_trip(tmp_path):
    grid, _ = synthetic_grid(RIG, np.random.default_rng(0), n=30)
    save_grid(grid, tmp_path / "g.npz")
    g = load_grid(tmp_path / "g.npz")
    assert g.rig == grid.rig and g.detector == "surf" and g.reference_frame == 0
    for f in ("points_mm", "cov_mm2", "xy_px", "scale_px", "sign", "descriptors", "target_mm",
              "beneath"):
        np.testing.assert_array_equal(getattr(g, f), getattr(grid, f))
    assert g.sigma_px == grid.sigma_px
    np.testing.assert_array_equal(g.surface.normal, grid.surface.normal)
    assert g.target_depth_mm == pytest.approx(60.0)
    assert not list(tmp_path.glob(".*"))  # no temporary file left


def test_bad_grid_files(tmp_path):
    grid, _ = synthetic_grid(RIG, np.random.default_rng(1), n=10)
    with pytest.raises(InputError, match="not found"):
        load_grid(tmp_path / "none.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(InputError, match="not a readable"):
        load_grid(tmp_path / "junk.npz")
    save_grid(grid, tmp_path / "g.npz")
    data = dict(np.load(tmp_path / "g.npz"))
    for field, value in (("points_mm", None), ("cov_mm2", np.zeros((3, 3, 3))),
                         ("version", np.array(99)), ("descriptors", np.zeros((4, 10, 3))),
                         ("surface_kind", np.array("torus"))):
        d = dict(data)
        if value is None:
            del d[field]
        else:
            d[field] = value
        np.savez(tmp_path / "bad.npz", **d)
        with pytest.raises(InputError) as e:
            load_grid(tmp_path / "bad.npz")
        assert e.value.field == field, (field, str(e.value))


def test_grid_options_validated():
    for bad in ({"min_features": 2}, {"relocate_radius_px": 0}, {"target_depth_mm": -1.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            GridOptions(**bad)
