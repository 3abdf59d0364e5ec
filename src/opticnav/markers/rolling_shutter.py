"""Rolling-shutter compensation of marker corners: each corner moved to its frame's time.

A rolling shutter exposes row r of a frame ``r x line_time`` after row 0 (the rig's
``line_time_us``, ``shared/capture-format.md``), and a frame's time is row 0's. A
corner observed at raw pixel (u, v) of frame k was therefore seen at

    tau = t_k + v * line_time

(rows are the v coordinate, row 0's centre at v = 0). A moving marker's corners are
each seen at another instant, and the cameras of a rig see the marker at other
instants too; a pose from them is biased along the motion (10 ms of readout at 20 mm/s
is 0.2 mm across the image, and the middle row is 0.1 mm from row 0's pose).

``corners_at_time`` moves each corner to ``t_k`` through the same corner's observations
in neighbouring frames of the same camera: the polynomial through the samples
``(tau_j, p_j)`` (linear through two, quadratic through three; per corner and per
coordinate, Lagrange form) evaluated at ``t_k``. Offline, with the previous and the
next frame, ``t_k`` lies between their samples (*interpolated*); live, only earlier
frames exist and the line through the previous and the current sample is used, which
still brackets ``t_k`` (the readout is shorter than a frame period) but rests on one
side only (*extrapolated*, as the result says). Without a neighbour the corners stay
as seen (*uncompensated*).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: per-marker compensation, from best to worst (a pose reports the worst of its cameras')
MODES = ("global", "interpolated", "extrapolated", "uncompensated")


def corner_times_s(corners_px: np.ndarray, frame_time_s: float, line_time_s: float
                   ) -> np.ndarray:
    """(N,) instant (s) at which each raw corner (N, 2) of a frame was exposed."""
    c = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
    return frame_time_s + c[:, 1] * line_time_s


def corners_at_time(samples: Sequence[tuple[float, np.ndarray]], line_time_s: float,
                    time_s: float) -> np.ndarray:
    """The corners (N, 2) at ``time_s`` from 1-3 observations ``(frame_time_s, corners)``
    of the same corners in one camera (any order; one sample is returned as it is)."""
    if not 1 <= len(samples) <= 3:
        raise ValueError(f"samples: 1 to 3 observations expected, got {len(samples)}")
    P = np.stack([np.asarray(c, dtype=np.float64).reshape(-1, 2) for _, c in samples])  # (S,N,2)
    if len(samples) == 1:
        return P[0].copy()
    tau = np.stack([corner_times_s(c, t, line_time_s) for (t, _), c in zip(samples, P)])  # (S,N)
    out = np.zeros(P.shape[1:])
    for j in range(len(samples)):
        w = np.ones(P.shape[1])
        for m in range(len(samples)):
            if m != j:
                w *= (time_s - tau[m]) / (tau[j] - tau[m])
        out += w[:, None] * P[j]
    return out


def worst_mode(modes: Sequence[str]) -> str:
    """The least compensated of ``modes`` (``MODES`` order)."""
    return max(modes, key=MODES.index) if modes else "global"
