"""Keypoints as plain arrays: the one type every detector returns."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Keypoints:
    """N image features, in pixels of the image they were detected in.

    xy:       (N, 2) float64, pixel centre of the feature ((0, 0) = centre of top-left pixel)
    scale:    (N,) float64, Gaussian-equivalent scale sigma in pixels
    angle:    (N,) float64, dominant orientation in radians (0 for upright features)
    response: (N,) float64, detector strength (Hessian determinant, region stability, ...)
    sign:     (N,) int8, sign of the Laplacian (+1 dark blob on bright, -1 bright, 0 unknown)
    """

    xy: np.ndarray
    scale: np.ndarray
    angle: np.ndarray
    response: np.ndarray
    sign: np.ndarray

    def __post_init__(self):
        n = len(self.xy)
        xy = np.asarray(self.xy, dtype=np.float64).reshape(n, 2)
        object.__setattr__(self, "xy", xy)
        for name, dt in (("scale", np.float64), ("angle", np.float64),
                         ("response", np.float64), ("sign", np.int8)):
            a = np.asarray(getattr(self, name), dtype=dt).reshape(-1)
            if a.shape != (n,):
                raise ValueError(f"Keypoints.{name}: expected shape ({n},), got {a.shape}")
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return len(self.xy)

    @staticmethod
    def empty() -> Keypoints:
        z = np.zeros(0)
        return Keypoints(np.zeros((0, 2)), z, z, z, np.zeros(0, np.int8))

    def subset(self, index) -> Keypoints:
        return Keypoints(self.xy[index], self.scale[index], self.angle[index],
                         self.response[index], self.sign[index])
