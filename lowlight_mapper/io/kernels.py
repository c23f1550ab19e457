"""Compiled reader kernels (numba; imported lazily by the readers that use them).

:func:`derived_color` is :func:`lowlight_mapper.io.framestore.derived_color` (a FrameStore's enhanced
colour) in one pass, the same bytes as OpenCV's ``divide`` + ``multiply`` with ~2x less CPU.

:func:`register_depth_into` is :func:`lowlight_mapper.io.sevenscenes.register_depth`'s forward
splat in one pass over the depth image: the same float32 operations in the same order (no fused
multiply-add, no fast-math), the same round-half-to-even pixel, the nearest surface kept where
several depth pixels land on one colour pixel, so the result is bit-identical to the numpy version
(tested) at ~1/15 of its CPU time (25 -> ~1.5 ms for a 640x480 frame). Compiled code is cached
beside the module (``cache=True``); the first process after an install compiles it (~1 s).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(nogil=True, cache=True, fastmath=False, boundscheck=False, error_model="numpy")
def register_depth_into(depth, ifx, ify, dcx, dcy, R, t, identity, fx, fy, cx, cy, out):
    """Splat ``depth`` (H, W) float32 metres into ``out`` (Hc, Wc) float32, zeroed by the caller.

    ``ifx``, ``ify``: 1 / the depth camera's focal lengths; ``dcx``, ``dcy`` its principal point;
    ``R`` (3, 3), ``t`` (3,) float32: colour_from_depth; ``identity``: R is the identity (then only
    ``t`` is added, as the numpy version does); ``fx .. cy``: the colour camera (all float32).
    """
    h, w = depth.shape
    hc, wc = out.shape
    one = np.float32(1.0)
    eps = np.float32(1e-6)
    for v in range(h):
        for u in range(w):
            z = depth[v, u]
            if not z > 0:
                continue
            x = (np.float32(u) - dcx) * ifx * z
            y = (np.float32(v) - dcy) * ify * z
            if identity:
                xc = x + t[0]
                yc = y + t[1]
                zc = z + t[2]
            else:
                xc = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
                yc = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
                zc = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
            if not zc > eps:
                continue
            inv = one / zc
            uc = np.rint(fx * xc * inv + cx)
            vc = np.rint(fy * yc * inv + cy)
            if uc < 0 or uc >= wc or vc < 0 or vc >= hc:
                continue
            iu = np.int64(uc)
            iv = np.int64(vc)
            cur = out[iv, iu]
            if cur == 0 or zc < cur:
                out[iv, iu] = zc
    return out


@njit(nogil=True, cache=True, fastmath=False, boundscheck=False, error_model="numpy")
def derived_color(rgb, grey, enhanced):
    """:func:`~lowlight_mapper.io.framestore.derived_color` in one pass: RGB x ``(E + 2) / (G + 2)``
    (float32), rounded half to even and saturated to uint8, as OpenCV's ``divide`` + ``multiply``."""
    H = rgb.shape[0]
    W = rgb.shape[1]
    out = np.empty((H, W, 3), np.uint8)
    two = np.float32(2.0)
    top = np.float32(255.0)
    # adding and taking away 1.5 * 2^23 rounds a float32 in [0, 2^22) half to even (as cvRound); here
    # 0 <= value <= 255 * 128.5
    magic = np.float32(12582912.0)
    for i in range(H):
        for j in range(W):
            gain = (np.float32(enhanced[i, j]) + two) / (np.float32(grey[i, j]) + two)
            for c in range(3):
                v = np.float32(rgb[i, j, c]) * gain
                v = (v + magic) - magic
                if v > top:
                    v = top
                out[i, j, c] = np.uint8(v)
    return out


def warm() -> None:
    """Load (or compile, the first time) the kernel for the argument types the readers use."""
    f = np.float32
    register_depth_into(np.zeros((2, 2), np.float32), f(1), f(1), f(0), f(0), np.eye(3, dtype=np.float32),
                        np.zeros(3, np.float32), True, f(1), f(1), f(0), f(0), np.zeros((2, 2), np.float32))
    grey = np.zeros((2, 2), np.uint8)
    derived_color(np.zeros((2, 2, 3), np.uint8), grey, grey)
