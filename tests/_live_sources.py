"""Fake camera sources for the live tests: frames that say their index, and faults on cue."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np

from opticnav.errors import InputError


def index_of(image: np.ndarray) -> int:
    """The frame index a fake frame carries (two pixels, little-endian)."""
    return int(image[0, 0]) + 256 * int(image[0, 1])


class FakeCapture:
    """cv2.VideoCapture's grab/retrieve/get/release over generated frames.

    ``n``: frames before grab() returns False; ``raise_at``: grab() raises there;
    ``period_s``: a live camera's frame period (grab blocks for it); ``frames``:
    images to cycle through instead of blank ones (their index is still written);
    ``retrieve_s``: time retrieve() takes (a slow decoder).
    """

    def __init__(self, size, *, n=None, raise_at=None, period_s=0.0, fps=30.0, start=0,
                 frames=None, colour=False, retrieve_s=0.0):
        self.size, self.n, self.raise_at, self.retrieve_s = size, n, raise_at, retrieve_s
        self.period_s, self.fps, self.frames, self.colour = period_s, fps, frames, colour
        self.i = start
        self.released = False
        self._next_t = None

    def grab(self):
        if self.raise_at is not None and self.i >= self.raise_at:
            raise cv2.error("fake device unplugged")
        if self.n is not None and self.i >= self.n:
            return False
        if self.period_s:
            now = time.perf_counter()
            self._next_t = now if self._next_t is None else self._next_t + self.period_s
            if self._next_t > now:
                time.sleep(self._next_t - now)
        self.i += 1
        return True

    def retrieve(self):
        if self.retrieve_s:
            time.sleep(self.retrieve_s)  # a slow decoder
        w, h = self.size
        k = self.i - 1
        if self.frames is not None:
            img = self.frames[k % len(self.frames)].copy()
        else:
            img = np.zeros((h, w, 3) if self.colour else (h, w), np.uint8)
        img[0, 0], img[0, 1] = k % 256, k // 256
        return True, img

    def get(self, prop):
        return self.fps if prop == cv2.CAP_PROP_FPS else 0.0

    def release(self):
        self.released = True


class FakeSource:
    """A named source; ``captures`` are what successive open() calls return (an exception
    instance is raised instead). The last one is reused when they run out."""

    def __init__(self, name, captures, *, live=False):
        self.name, self.live, self.target = name, live, f"fake:{name}"
        self.captures = list(captures)
        self.opened = 0
        self.lock = threading.Lock()

    def open(self):
        with self.lock:
            c = self.captures[min(self.opened, len(self.captures) - 1)]
            self.opened += 1
        if isinstance(c, BaseException):
            raise c
        return c


def not_found(name):
    return InputError(f"cannot open camera for source {name!r}")
