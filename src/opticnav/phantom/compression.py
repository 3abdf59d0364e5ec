"""Lossy compression of webcam images: MJPEG frames and inter-frame coded videos.

* ``jpeg_roundtrip``: what a UVC webcam streaming MJPEG delivers, a JPEG encoded
  and decoded by OpenCV (libjpeg; IJG quality scaling of the Annex K tables) with
  the chroma subsampling webcams use (4:2:0; a grey image is one luma component).
  Measured on the real data in ``../shared/data``: the MJPEG webcam clip of
  SciKit-Surgery (``output.avi``, 640x480) streams 4:2:0 frames whose luminance
  quantizers are as coarse overall (geometric mean 18.9) as IJG quality 79's
  (``estimate_jpeg_quality``), though shaped otherwise: twice as coarse at the low
  frequencies (u + v = 1-5), 1.5x finer at the middle-high ones (u + v = 7-12).
* ``write_video``: a capture's video per camera, ``CAPTURE/<camera>.mp4``. The pip
  build of OpenCV has **no H.264 encoder** (its FFmpeg holds only the
  ``h264_v4l2m2m`` hardware encoder, which needs a device; ``avc1``, ``H264``,
  ``X264`` fail to open). It encodes MPEG-4 Part 2 (``mp4v``: 8x8 DCT, motion
  compensated P-frames, no deblocking filter) and VP9 (``vp09``, slow). Videos are
  therefore written with a real inter-frame encoder, not an emulation, and the
  codec is named in the ground truth (MPEG-4 Part 2 needs about 1.5-2x the bitrate
  of H.264 for the same quality). The target bitrate is passed as
  ``VIDEOWRITER_PROP_BITRATE``; the encoder's rate control honours it only between
  its quantizer limits (measured on 1080p30 phantom captures: a 1 Mbps target gives
  1.3-1.6 Mbps, 2 Mbps 2.3-2.8, any target above 4 Mbps the finest quantizer's
  2.3-3 Mbps), so the bitrate achieved (file size / duration) is returned and written
  to the ground truth. ``vp09`` honours its target but encodes ~3 s per 1080p frame.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from opticnav.io.atomic import atomic_path

CHROMA_SUBSAMPLING = ("420", "422", "444")
VIDEO_CODECS = ("mp4v", "vp09")
_SAMPLING = {"420": "IMWRITE_JPEG_SAMPLING_FACTOR_420",
             "422": "IMWRITE_JPEG_SAMPLING_FACTOR_422",
             "444": "IMWRITE_JPEG_SAMPLING_FACTOR_444"}

#: JPEG Annex K luminance quantization table, natural (row-major) order
ANNEX_K_LUMINANCE = np.array([
    16, 11, 10, 16, 24, 40, 51, 61, 12, 12, 14, 19, 26, 58, 60, 55,
    14, 13, 16, 24, 40, 57, 69, 56, 14, 17, 22, 29, 51, 87, 80, 62,
    18, 22, 37, 56, 68, 109, 103, 77, 24, 35, 55, 64, 81, 104, 113, 92,
    49, 64, 78, 87, 103, 121, 120, 101, 72, 92, 95, 98, 112, 100, 103, 99])
_ZIGZAG = np.array([
    0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34,
    27, 20, 13, 6, 7, 14, 21, 28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37,
    44, 51, 58, 59, 52, 45, 38, 31, 39, 46, 53, 60, 61, 54, 47, 55, 62, 63])


def ijg_luminance_table(quality: int) -> np.ndarray:
    """(64,) luminance quantizers libjpeg uses at ``quality`` (1-100), natural order."""
    if not 1 <= quality <= 100:
        raise ValueError(f"jpeg quality: in [1, 100], got {quality!r}")
    scale = 5000 // quality if quality < 50 else 200 - 2 * quality
    return np.clip((ANNEX_K_LUMINANCE * scale + 50) // 100, 1, 255)


def jpeg_encode(image: np.ndarray, *, quality: int, chroma: str = "420") -> bytes:
    """JPEG bytes of an 8-bit grey or BGR image (``chroma`` subsampling for BGR)."""
    if int(quality) != quality or not 1 <= quality <= 100:
        raise ValueError(f"jpeg quality: an integer in [1, 100], got {quality!r}")
    if chroma not in CHROMA_SUBSAMPLING:
        raise ValueError(f"jpeg chroma subsampling: one of {CHROMA_SUBSAMPLING}, got {chroma!r}")
    if image.dtype != np.uint8:
        raise ValueError("jpeg_encode: expected an 8-bit image")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    if image.ndim == 3:
        params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, getattr(cv2, _SAMPLING[chroma])]
    ok, buf = cv2.imencode(".jpg", image, params)
    if not ok:
        raise RuntimeError("cv2.imencode('.jpg') failed")
    return buf.tobytes()


def jpeg_roundtrip(image: np.ndarray, *, quality: int, chroma: str = "420") -> np.ndarray:
    """The image as a webcam's MJPEG stream delivers it: encoded and decoded (same shape)."""
    data = np.frombuffer(jpeg_encode(image, quality=quality, chroma=chroma), np.uint8)
    flag = cv2.IMREAD_COLOR if image.ndim == 3 else cv2.IMREAD_GRAYSCALE
    return cv2.imdecode(data, flag)


def jpeg_tables(data: bytes) -> dict:
    """Quantization tables (natural order, by table id) and the frame's components
    ``[(id, h, v), ...]`` (sampling factors) of the first image in JPEG ``data``."""
    out: dict = {"tables": {}, "components": []}
    i = data.find(b"\xff\xd8")
    if i < 0:
        raise ValueError("no JPEG start-of-image marker")
    i += 2
    while i + 4 <= len(data) and data[i] == 0xFF:
        marker, length = data[i + 1], int.from_bytes(data[i + 2:i + 4], "big")
        body = data[i + 4:i + 2 + length]
        if marker == 0xDB:  # DQT
            j = 0
            while j < len(body):
                precision, tid = body[j] >> 4, body[j] & 15
                n = 128 if precision else 64
                vals = np.frombuffer(body[j + 1:j + 1 + n], ">u2" if precision else np.uint8)
                table = np.empty(64, int)
                table[_ZIGZAG] = vals
                out["tables"][tid] = table
                j += 1 + n
        elif marker in (0xC0, 0xC1, 0xC2):  # SOF
            for k in range(body[5]):
                cid, hv = body[6 + 3 * k], body[7 + 3 * k]
                out["components"].append((cid, hv >> 4, hv & 15))
        elif marker == 0xDA:  # start of scan: headers are over
            break
        i += 2 + length
    return out


def estimate_jpeg_quality(data: bytes) -> tuple[int, float]:
    """IJG quality (1-100) whose luminance quantizers have the geometric mean of the file's
    (the same overall coarseness), and the RMS of the log ratio of the quantizers at that
    quality (0 for a libjpeg file: how far the table's shape differs from Annex K's)."""
    table = jpeg_tables(data)["tables"].get(0)
    if table is None:
        raise ValueError("no luminance quantization table")
    logs = np.log(table)
    offsets = [float(np.mean(np.log(ijg_luminance_table(q)) - logs)) for q in range(1, 101)]
    q = int(np.argmin(np.abs(offsets))) + 1
    rms = float(np.sqrt(np.mean((np.log(ijg_luminance_table(q)) - logs) ** 2)))
    return q, rms


def write_video(path: str | Path, frames: Iterable[np.ndarray], *, fps: float, codec: str,
                bitrate_mbps: float, gop_frames: int = 30) -> float:
    """Encode 8-bit frames (grey or BGR, all the same size) into ``path`` atomically.

    Returns the bitrate achieved in Mbit/s (file size x 8 / duration).
    """
    if codec not in VIDEO_CODECS:
        raise ValueError(f"video codec: one of {VIDEO_CODECS}, got {codec!r}")
    if not (np.isfinite(bitrate_mbps) and bitrate_mbps > 0):
        raise ValueError(f"video bitrate_mbps: must be > 0, got {bitrate_mbps!r}")
    path = Path(path)
    n = 0
    with atomic_path(path) as tmp:
        writer = None
        try:
            for img in frames:
                bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img
                if writer is None:
                    size = (bgr.shape[1], bgr.shape[0])
                    writer = cv2.VideoWriter(
                        str(tmp), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*codec), float(fps),
                        size, [cv2.VIDEOWRITER_PROP_BITRATE, int(round(bitrate_mbps * 1e6)),
                               cv2.VIDEOWRITER_PROP_GOP_SIZE, int(gop_frames)])
                    if not writer.isOpened():
                        raise RuntimeError(f"{path}: cv2.VideoWriter cannot encode {codec!r}")
                writer.write(bgr)
                n += 1
        finally:
            if writer is not None:
                writer.release()
        if n == 0:
            raise ValueError(f"{path}: no frames to encode")
        size_bytes = tmp.stat().st_size
    return size_bytes * 8 / (n / fps) / 1e6
