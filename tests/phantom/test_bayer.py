"""Bayer mosaic: each pixel samples the channel its pattern names; OpenCV's demosaic codes
are the ones of that pattern (a uniform colour comes back unchanged)."""

from __future__ import annotations

import numpy as np
import pytest

from opticnav.phantom.bayer import DEMOSAIC_METHODS, PATTERNS, channel_map, demosaic, mosaic

BGR = {"B": 0, "G": 1, "R": 2}


@pytest.mark.parametrize("pattern", PATTERNS)
def test_mosaic_samples_the_named_channel_at_each_position(pattern):
    colour = np.array([0.1, 0.5, 0.9])  # B, G, R
    img = np.broadcast_to(colour, (6, 8, 3)).astype(np.float32)
    sens = (0.5, 1.0, 0.75)
    raw = mosaic(img, pattern, sensitivity_bgr=sens)
    for dy in range(2):
        for dx in range(2):
            c = BGR[pattern[2 * dy + dx]]
            np.testing.assert_allclose(raw[dy::2, dx::2], colour[c] * sens[c], rtol=1e-6)
    assert np.array_equal(channel_map(pattern, 3, 5)[:2, :2],
                          [[BGR[pattern[0]], BGR[pattern[1]]], [BGR[pattern[2]], BGR[pattern[3]]]])


@pytest.mark.parametrize("pattern", PATTERNS)
@pytest.mark.parametrize("method", DEMOSAIC_METHODS)
def test_demosaic_returns_a_uniform_colour(pattern, method):
    colour = np.array([40, 120, 210])
    raw = mosaic(np.broadcast_to(colour, (12, 12, 3)).astype(np.float32), pattern)
    dtype = np.uint8 if method == "vng" else np.uint16
    out = demosaic(np.rint(raw).astype(dtype), pattern, method=method)
    assert out.dtype == dtype
    np.testing.assert_array_equal(out[4:8, 4:8].reshape(-1, 3),
                                  np.broadcast_to(colour, (16, 3)))


def test_demosaic_of_a_colour_edge_shows_colour_fringes():
    # a grey step through a Bayer filter: the missing channels are interpolated across
    # the edge differently, so the demosaiced image is not grey there (the zipper artefact)
    img = np.zeros((16, 16, 3), np.float32)
    img[:, 8:] = 200.0
    out = demosaic(np.rint(mosaic(img, "RGGB")).astype(np.uint16), "RGGB", method="bilinear")
    spread = out.max(axis=2).astype(int) - out.min(axis=2)
    assert spread[:, 2:5].max() == 0 and spread[:, 11:14].max() == 0  # flat: grey
    assert spread[:, 7:9].max() >= 50  # at the edge: coloured


def test_bad_input_names_the_problem():
    with pytest.raises(ValueError, match="pattern"):
        mosaic(np.zeros((4, 4, 3)), "RGBG")
    with pytest.raises(ValueError, match="BGR"):
        mosaic(np.zeros((4, 4)), "RGGB")
    with pytest.raises(ValueError, match="VNG"):
        demosaic(np.zeros((4, 4), np.uint16), "RGGB", method="vng")
    with pytest.raises(ValueError, match="method"):
        demosaic(np.zeros((4, 4), np.uint8), "RGGB", method="nearest")
