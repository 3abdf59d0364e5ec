"""MJPEG round trip against the JPEG standard (IJG quantizers, sampling factors), the
quality of the real webcam clip, and the video writer's round trip."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from _data import SHARED_DATA
from opticnav.phantom.compression import (
    estimate_jpeg_quality,
    ijg_luminance_table,
    jpeg_encode,
    jpeg_roundtrip,
    jpeg_tables,
    write_video,
)
from opticnav.phantom.markers_conditions import conditions_preset


def _texture(h=64, w=96, seed=0):
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (h, w, 3)).astype(np.float32), (0, 0), 2.0)
    img = (img - img.min()) / (img.max() - img.min()) * 230 + 10
    return np.rint(img).astype(np.uint8)


@pytest.mark.parametrize("quality", [30, 50, 85, 95])
def test_quantizers_are_the_ijg_scaling_of_annex_k(quality):
    data = jpeg_encode(_texture(), quality=quality)
    table = jpeg_tables(data)["tables"][0]
    np.testing.assert_array_equal(table, ijg_luminance_table(quality))
    assert estimate_jpeg_quality(data) == (quality, 0.0)
    # the two values of the IJG formula at quality 50 and 100
    assert ijg_luminance_table(50)[0] == 16 and np.all(ijg_luminance_table(100) == 1)


def test_sampling_factors_and_chroma_subsampling():
    img = _texture()
    comps = {c: jpeg_tables(jpeg_encode(img, quality=90, chroma=c))["components"]
             for c in ("420", "444")}
    assert [(h, v) for _, h, v in comps["420"]] == [(2, 2), (1, 1), (1, 1)]
    assert [(h, v) for _, h, v in comps["444"]] == [(1, 1), (1, 1), (1, 1)]
    assert len(jpeg_tables(jpeg_encode(img[:, :, 1], quality=90))["components"]) == 1
    # 1-px red/blue stripes at equal luma: 4:2:0 averages the chroma away, 4:4:4 keeps it
    stripes = np.zeros((32, 32, 3), np.uint8)
    stripes[:, 0::2] = (0, 60, 200)
    stripes[:, 1::2] = (200, 60, 0)
    err = {c: np.abs(jpeg_roundtrip(stripes, quality=95, chroma=c).astype(int) - stripes).mean()
           for c in ("420", "444")}
    assert err["420"] > 30 > 5 > err["444"]


def test_roundtrip_error_falls_with_quality_and_shows_8x8_blocks():
    grey = _texture(128, 128)[:, :, 1]
    errs = [np.sqrt(np.mean((jpeg_roundtrip(grey, quality=q).astype(float) - grey) ** 2))
            for q in (20, 50, 85, 100)]
    assert errs[0] > errs[1] > errs[2] > errs[3] and errs[3] < 1.0
    out = jpeg_roundtrip(grey, quality=20).astype(float)
    assert out.shape == grey.shape
    d = np.abs(np.diff(out - grey, axis=1)).mean(axis=0)  # error jumps between columns
    at_block_edges = d[7::8].mean()
    inside = np.delete(d, np.s_[7::8]).mean()
    assert at_block_edges > 1.3 * inside


@pytest.mark.skipif(not (SHARED_DATA / "sksurgery_arucotracker_videos").is_dir(),
                    reason="../shared/data/sksurgery_arucotracker_videos is absent")
def test_the_realistic_preset_streams_like_the_real_webcam_mjpeg_clip():
    data = (SHARED_DATA / "sksurgery_arucotracker_videos" / "output.avi").read_bytes()
    q, rms_log = estimate_jpeg_quality(data)
    webcam = conditions_preset("realistic")["webcam"]
    assert abs(q - webcam.jpeg_quality) <= 2 and rms_log > 0.3  # not libjpeg's own tables
    assert [(h, v) for _, h, v in jpeg_tables(data)["components"]] == [(2, 2), (1, 1), (1, 1)]


def test_video_roundtrip_and_bitrate(tmp_path):
    rng = np.random.default_rng(3)
    base = _texture(240, 320, 1)[:, :, 1].astype(float)
    frames = [np.clip(np.roll(base, 2 * k, axis=1) + rng.normal(0, 4, base.shape), 0, 255)
              .astype(np.uint8) for k in range(10)]
    lo = write_video(tmp_path / "lo.mp4", frames, fps=30, codec="mp4v", bitrate_mbps=0.2)
    hi = write_video(tmp_path / "hi.mp4", frames, fps=30, codec="mp4v", bitrate_mbps=3.0)
    assert 0 < lo < hi
    errs = {}
    for name in ("lo", "hi"):
        cap = cv2.VideoCapture(str(tmp_path / f"{name}.mp4"))
        got = []
        while True:
            ok, im = cap.read()
            if not ok:
                break
            got.append(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY))
        assert len(got) == len(frames) and got[0].shape == frames[0].shape
        errs[name] = np.mean([np.sqrt(np.mean((g.astype(float) - f) ** 2))
                              for g, f in zip(got, frames)])
    assert errs["hi"] < errs["lo"] and errs["hi"] < 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["hi.mp4", "lo.mp4"]  # no temp left
    with pytest.raises(ValueError, match="codec"):
        write_video(tmp_path / "x.mp4", frames, fps=30, codec="avc1", bitrate_mbps=1)
