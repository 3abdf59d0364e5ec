"""A webcam's image pipeline, from the optical image to the 8-bit frame the user gets.

``webcam_image`` applies, to pixel-integrated scene radiance (H, W[, 3]), in order:

1. defocus: a disc of each pixel's circle of confusion (``opticnav.phantom.defocus``,
   ``coc_px`` from the depth map and the thin lens) and the lens's Gaussian PSF
   (``SensorOptions.blur_sigma_px``);
2. with ``bayer``: the colour filter array (``opticnav.phantom.bayer.mosaic``; a grey
   scene is a spectrally flat one), each channel's relative sensitivity
   ``sensitivity_bgr`` (B and R pixels collect fewer electrons than G);
3. the sensor (``render.sensor_electrons``): vignetting, exposure, shot and read noise;
   then the analog gain and an ``adc_bits`` ADC with the black level;
4. the ISP: black level removed, white balance (1 / sensitivity: it amplifies the B
   and R noise), demosaicing (``demosaic``), then the tone curve ``v ** (1 / gamma)``
   (gamma 1: linear) and 8-bit rounding;
5. with ``jpeg_quality``: the MJPEG stream's JPEG round trip (``chroma`` subsampling);
6. a grey output (``colour=False``) is the decoded frame converted to grey, as the
   user's software does (``cv2.COLOR_BGR2GRAY``).

Without ``bayer``, the sensor sees each channel (or grey) at every pixel, as the
renderer's plain ``sensor``; with every option off, ``webcam_image`` gives exactly
``render.sensor``'s image (the ideal phantom).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from opticnav.phantom.auto_exposure import AutoExposure
from opticnav.phantom.bayer import DEMOSAIC_METHODS, PATTERNS, channel_map, demosaic, mosaic
from opticnav.phantom.compression import CHROMA_SUBSAMPLING, jpeg_roundtrip
from opticnav.phantom.defocus import ThinLens, defocus
from opticnav.phantom.render import SensorOptions, sensor, sensor_electrons


@dataclass(frozen=True)
class WebcamOptions:
    """Webcam conditions; the defaults are the ideal camera (every effect off)."""

    bayer: str | None = None  # CFA pattern (RGGB, BGGR, GRBG, GBRG) or None
    sensitivity_bgr: tuple[float, float, float] = (0.55, 1.0, 0.7)
    demosaic: str = "ea"
    adc_bits: int = 10
    gamma: float = 1.0  # ISP tone curve v ** (1 / gamma); 1 = linear
    jpeg_quality: int = 0  # MJPEG quality 1-100; 0 = no compression
    jpeg_chroma: str = "420"
    lens: ThinLens | None = None  # fixed-focus defocus; None = in focus everywhere
    auto_exposure: AutoExposure | None = None  # None = fixed exposure and gain

    def __post_init__(self):
        def bad(name, why):
            raise ValueError(f"WebcamOptions.{name}: {why}, got {getattr(self, name)!r}")

        if self.bayer is not None and self.bayer not in PATTERNS:
            bad("bayer", f"must be None or one of {PATTERNS}")
        s = tuple(float(v) for v in self.sensitivity_bgr)
        if len(s) != 3 or not all(0 < v <= 1 for v in s):
            bad("sensitivity_bgr", "must be three numbers in (0, 1]")
        object.__setattr__(self, "sensitivity_bgr", s)
        if self.demosaic not in DEMOSAIC_METHODS:
            bad("demosaic", f"must be one of {DEMOSAIC_METHODS}")
        if self.demosaic == "vng" and self.adc_bits != 8:
            bad("demosaic", "vng (OpenCV, 8-bit only) needs adc_bits = 8")
        if isinstance(self.adc_bits, bool) or self.adc_bits not in range(8, 17):
            bad("adc_bits", "must be an integer in [8, 16]")
        if not (np.isfinite(self.gamma) and 0.5 <= self.gamma <= 3.0):
            bad("gamma", "must be in [0.5, 3]")
        if isinstance(self.jpeg_quality, bool) or self.jpeg_quality not in range(0, 101):
            bad("jpeg_quality", "must be an integer in [0, 100] (0 = none)")
        if self.jpeg_chroma not in CHROMA_SUBSAMPLING:
            bad("jpeg_chroma", f"must be one of {CHROMA_SUBSAMPLING}")
        if self.lens is not None and not isinstance(self.lens, ThinLens):
            bad("lens", "must be a ThinLens or None")
        if self.auto_exposure is not None and not isinstance(self.auto_exposure, AutoExposure):
            bad("auto_exposure", "must be an AutoExposure or None")

    @property
    def is_ideal(self) -> bool:
        return (self.bayer is None and self.gamma == 1.0 and self.jpeg_quality == 0
                and self.lens is None and self.auto_exposure is None)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_json(d: dict) -> WebcamOptions:
        d = dict(d)
        if d.get("lens") is not None:
            d["lens"] = ThinLens(**d["lens"])
        if d.get("auto_exposure") is not None:
            ae = dict(d["auto_exposure"])
            ae["light_period_s"] = tuple(ae["light_period_s"])
            d["auto_exposure"] = AutoExposure(**ae)
        d["sensitivity_bgr"] = tuple(d["sensitivity_bgr"])
        return WebcamOptions(**d)


def _adc(electrons: np.ndarray, sensor_options: SensorOptions, bits: int) -> np.ndarray:
    """Digital numbers (float32, integers 0 .. 2^bits - 1) after gain, black level, ADC."""
    full = float(2 ** bits - 1)
    black = sensor_options.black_level_dn * full / 255.0
    dn = electrons * np.float32(sensor_options.gain * full / sensor_options.full_well_e)
    return np.clip(np.rint(dn + np.float32(black)), 0, full)


def webcam_image(radiance: np.ndarray, *, options: WebcamOptions,
                 sensor_options: SensorOptions, rng: np.random.Generator,
                 colour: bool, coc_px: np.ndarray | None = None) -> np.ndarray:
    """8-bit frame (H, W, 3) BGR if ``colour`` else (H, W), from radiance (H, W[, 3])."""
    o = options
    img = radiance.astype(np.float32, copy=False)
    if coc_px is not None and o.lens is not None:
        img = defocus(img, coc_px)
    if o.bayer is None and o.gamma == 1.0 and o.jpeg_quality == 0:  # the plain sensor
        out = sensor(img, options=sensor_options, rng=rng)
        if colour and out.ndim == 2:
            out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR)
        if not colour and out.ndim == 3:
            out = cv2.cvtColor(out, cv2.COLOR_BGR2GRAY)
        return out
    full = float(2 ** o.adc_bits - 1)
    black = sensor_options.black_level_dn * full / 255.0
    if o.bayer is not None:
        if sensor_options.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), sensor_options.blur_sigma_px,
                                   borderType=cv2.BORDER_REFLECT)
        bgr = img if img.ndim == 3 else np.repeat(img[:, :, None], 3, axis=2)
        raw = mosaic(bgr, o.bayer, sensitivity_bgr=o.sensitivity_bgr)
        plain = dataclasses.replace(sensor_options, blur_sigma_px=0.0)
        dn = _adc(sensor_electrons(raw, options=plain, rng=rng), sensor_options, o.adc_bits)
        wb = np.float32(1.0) / np.asarray(o.sensitivity_bgr, np.float32)
        lin = (dn - np.float32(black)) * wb[channel_map(o.bayer, *dn.shape)]
        scale = 65535.0 / (full - black)
        raw16 = np.clip(np.rint(lin * np.float32(scale)), 0, 65535).astype(np.uint16)
        if o.demosaic == "vng":
            rgb = demosaic((raw16 >> 8).astype(np.uint8), o.bayer, method="vng")
            lin3 = rgb.astype(np.float32) / np.float32(255.0)
        else:
            lin3 = demosaic(raw16, o.bayer, method=o.demosaic).astype(np.float32) / 65535.0
    else:
        dn = _adc(sensor_electrons(img, options=sensor_options, rng=rng), sensor_options,
                  o.adc_bits)
        lin3 = np.clip((dn - np.float32(black)) / np.float32(full - black), 0, None)
    v = np.clip(lin3, 0.0, 1.0)
    if o.gamma != 1.0:
        v = v ** np.float32(1.0 / o.gamma)
    out = np.rint(v * np.float32(255.0)).astype(np.uint8)
    if not colour and out.ndim == 2 and o.jpeg_quality:
        return jpeg_roundtrip(out, quality=o.jpeg_quality)
    if out.ndim == 2:
        out = cv2.cvtColor(out, cv2.COLOR_GRAY2BGR) if colour else out
    if o.jpeg_quality:
        out = jpeg_roundtrip(out, quality=o.jpeg_quality, chroma=o.jpeg_chroma)
    if not colour and out.ndim == 3:
        out = cv2.cvtColor(out, cv2.COLOR_BGR2GRAY)
    return out
