"""Frame-to-frame tracking: pyramidal Lucas-Kanade with a forward-backward check."""

from __future__ import annotations

import cv2
import numpy as np


def to_uint8(gray: np.ndarray, scale: float) -> np.ndarray:
    """(H, W) uint8 of a float image in [0, 1] stretched by ``scale`` (KLT works on 8 bit)."""
    return np.clip(gray * (255.0 * scale), 0, 255).astype(np.uint8)


def stretch(gray: np.ndarray) -> float:
    """Gain that maps the 99.5th percentile of the lit pixels to ~0.9 of full scale."""
    lit = gray[::4, ::4]
    lit = lit[lit > 0.01]
    if lit.size == 0:
        return 1.0
    return float(np.clip(0.9 / max(np.percentile(lit, 99.5), 1e-3), 1.0, 50.0))


def klt_track(prev8: np.ndarray, next8: np.ndarray, uv: np.ndarray, half_window: int,
              levels: int, fb_max_px: float, guess: np.ndarray | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Track points from ``prev8`` to ``next8``.

    uv : (N, 2) [px] in prev; returns uv_next (N, 2) [px] and ok (N,) bool: found both
    ways and back within ``fb_max_px`` of where it started.  guess : (N, 2) [px] initial
    positions in next (e.g. predicted by the rigid map), default uv.
    """
    if len(uv) == 0:
        return np.zeros((0, 2)), np.zeros(0, bool)
    p0 = np.asarray(uv, np.float32).reshape(-1, 1, 2)
    win = (2 * half_window + 1, 2 * half_window + 1)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    if guess is None:
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev8, next8, p0, None, winSize=win,
                                              maxLevel=levels, criteria=crit)
    else:
        p1 = np.asarray(guess, np.float32).reshape(-1, 1, 2).copy()
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(prev8, next8, p0, p1, winSize=win,
                                              maxLevel=levels, criteria=crit,
                                              flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p0b, st2, _ = cv2.calcOpticalFlowPyrLK(next8, prev8, p1, None, winSize=win,
                                           maxLevel=levels, criteria=crit)
    fb = np.linalg.norm((p0b - p0).reshape(-1, 2), axis=1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb <= fb_max_px)
    return p1.reshape(-1, 2).astype(np.float64), ok
