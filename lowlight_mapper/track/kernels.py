"""Compiled helper of the KLT front end (numba): the detection mask's discs around live tracks.

Import lazily (numba; the compiled code is cached beside the module). :func:`disc_runs` takes the
disc OpenCV draws (``cv2.circle(..., thickness=-1)``, 8-connected, integer centre) once and keeps it
as one run of pixels per row; a filled circle with an integer centre is the same set of pixels
wherever it is drawn (clipped at the image border), so :func:`clear_discs` stamping those runs gives
the mask ``cv2.circle`` gives, pixel for pixel (``tests/test_track_kernels.py``), in one call
instead of one Python call per track (~0.5 ms per frame for 200 tracks).
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit


@functools.lru_cache(maxsize=8)
def disc_runs(radius: int) -> np.ndarray:
    """``(2r+1, 2)`` int64: the first and last column offset of each row of cv2's filled disc (dy = -r..r);
    a row without pixels has first > last."""
    import cv2

    r = int(radius)
    stamp = np.zeros((2 * r + 1, 2 * r + 1), np.uint8)
    cv2.circle(stamp, (r, r), r, 255, -1)
    runs = np.empty((2 * r + 1, 2), np.int64)
    for i in range(2 * r + 1):
        cols = np.flatnonzero(stamp[i])
        runs[i] = (cols[0] - r, cols[-1] - r) if len(cols) else (1, 0)
    return runs


@njit(nogil=True, cache=True, boundscheck=False)
def clear_discs(mask, centres, runs):
    """Set ``mask`` (H, W) uint8 to 0 on the disc ``runs`` (:func:`disc_runs`) around every centre (N, 2) int64 (x, y)."""
    h = mask.shape[0]
    w = mask.shape[1]
    r = (runs.shape[0] - 1) // 2
    for k in range(centres.shape[0]):
        x = centres[k, 0]
        y = centres[k, 1]
        for i in range(runs.shape[0]):
            yy = y + i - r
            if yy < 0 or yy >= h:
                continue
            a = x + runs[i, 0]
            b = x + runs[i, 1]
            if a < 0:
                a = 0
            if b > w - 1:
                b = w - 1
            for xx in range(a, b + 1):
                mask[yy, xx] = 0


def warm() -> None:
    """Load (or compile) the kernel now, e.g. in the pipeline's warm-import thread."""
    clear_discs(np.full((4, 4), 255, np.uint8), np.zeros((1, 2), np.int64), disc_runs(1))
