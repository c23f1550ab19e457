"""The table form of the flying-pixel test in ``filter_depth_u16`` gives the per-pixel float32 rule's pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from lowlight_mapper.fuse.tsdf import filter_depth_u16


def per_pixel_reference(d: np.ndarray, scale: float, dmin: float, dmax: float, edge: float) -> np.ndarray:
    """The rule computed per pixel in float32 (the earlier implementation)."""
    lo = max(1, int(np.ceil(dmin / scale - 1e-6)))
    hi = min(65535, int(np.floor(dmax / scale + 1e-6)))
    mask = cv2.inRange(d, lo, hi)
    out = cv2.bitwise_and(d, d, mask=mask)
    k = np.ones((3, 3), np.uint8)
    dmax_ = cv2.dilate(out, k)
    high = out.copy()
    high[mask == 0] = 65535
    rng = cv2.subtract(dmax_, cv2.erode(high, k))
    thr = cv2.max(out.astype(np.float32), float(np.float32(1.0 / scale)))
    flying = cv2.compare(rng.astype(np.float32), thr * np.float32(edge), cv2.CMP_GT)
    cv2.bitwise_and(flying, mask, dst=flying)
    out[flying > 0] = 0
    return out


@pytest.mark.parametrize("scale,edge", [(0.001, 0.1), (0.000125, 0.05), (0.0001, 0.1), (0.01, 0.3), (0.001, 0.0723)])
def test_table_equals_per_pixel_rule(scale, edge):
    rng = np.random.default_rng(int(scale * 1e6) + int(edge * 1e4))
    h, w = 96, 128
    yy, xx = np.mgrid[0:h, 0:w]
    smooth = (0.6 + 0.01 * xx + 0.8 * (xx > 70) + 0.4 * ((yy > 40) & (xx < 30))) / scale
    cases = [np.clip(smooth + rng.normal(0, 0.004 / scale, smooth.shape), 0, 65535).astype(np.uint16),
             rng.integers(0, 65536, (h, w)).astype(np.uint16),
             rng.integers(0, int(5.0 / scale) if 5.0 / scale < 65535 else 65535, (h, w)).astype(np.uint16)]
    for d in cases:
        d[rng.random(d.shape) < 0.05] = 0
        want = per_pixel_reference(d, scale, 0.15, 4.0, edge)
        got = filter_depth_u16(d, scale, 0.15, 4.0, edge)
        assert got.dtype == np.uint16 and np.array_equal(got, want)
    # the test decides something: some pixels are flying, most of the smooth surface is not
    got = filter_depth_u16(cases[0], scale, 0.15, 4.0, edge)
    valid = cv2.inRange(cases[0], max(1, int(np.ceil(0.15 / scale))), int(4.0 / scale)) > 0
    assert 0 < np.count_nonzero(valid & (got == 0)) < 0.5 * np.count_nonzero(valid)
