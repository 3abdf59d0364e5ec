"""The board warp model (paraboloid with two curvatures)."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.calib.boards import ChessboardSpec
from opticnav.calib.warp import BoardWarp


def test_frame_and_model_on_a_chessboard():
    obj = ChessboardSpec(9, 6, 25.0).object_points()
    w = BoardWarp.flat_for([obj[:30], obj[20:]])  # the union of partial views
    assert w.centre_xy_mm == (100.0, 62.5) and w.half_extent_mm == (100.0, 62.5)
    assert w.is_flat and np.array_equal(w.apply(obj), obj)
    b = w.with_curvatures(0.3, -0.1)
    z = b.apply(obj)[:, 2]
    assert b.depth_mm == pytest.approx(0.2)
    assert z[0] == pytest.approx(0.2) and z[-1] == pytest.approx(0.2)  # outer corners
    assert z[4] == pytest.approx(-0.1)           # middle of the top edge: ky only
    np.testing.assert_allclose(b.apply(obj)[:, :2], obj[:, :2])
    np.testing.assert_allclose(b.basis(obj) @ [0.3, -0.1], z)
    d = b.to_json()
    assert d["depth_mm"] == pytest.approx(0.2) and "kx" in d["model"]


def test_validation():
    with pytest.raises(ValueError, match="half_extent_mm"):
        BoardWarp((0, 0), (0, 1))
    with pytest.raises(ValueError, match="kx_mm"):
        BoardWarp((0, 0), (1, 1), float("nan"))
