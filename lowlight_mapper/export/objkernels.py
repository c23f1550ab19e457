"""The numba kernel of :mod:`.objtext` (module level, so that numba's disk cache holds it across processes:
functions defined inside a function were compiled again in every process, 2-3 s each time)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def put_int(buf, pos, n):
    start = pos
    if n == 0:
        buf[pos] = 48
        return pos + 1
    while n > 0:
        buf[pos] = 48 + n % 10
        n //= 10
        pos += 1
    i, j = start, pos - 1
    while i < j:
        t = buf[i]
        buf[i] = buf[j]
        buf[j] = t
        i += 1
        j -= 1
    return pos


@njit(cache=True, nogil=True)
def put_number(buf, pos, x):
    neg = x < 0.0 or (x == 0.0 and np.signbit(x))
    # |x| * 1e8 = p + e exactly (Dekker's product; 1e8 is exact in binary), then round half to even on
    # the exact value: only where d is exactly one half does the residual e decide
    a = abs(x)
    p = a * 1e8
    c = 134217729.0 * a
    ah = c - (c - a)
    al = a - ah
    e = ((ah * 1e8 - p) + al * 1e8)  # 1e8 splits exactly into itself (its low half is zero)
    q = np.floor(p)
    d = p - q
    r = np.int64(q)
    if d > 0.5 or (d == 0.5 and (e > 0.0 or (e == 0.0 and (r & 1) == 1))):
        r += 1
    if neg:
        buf[pos] = 45  # '-'
        pos += 1
    ip = r // 100000000
    fp = r - ip * 100000000
    pos = put_int(buf, pos, ip)
    buf[pos] = 46  # '.'
    pos += 1
    for k in range(7, -1, -1):
        buf[pos + k] = 48 + fp % 10
        fp //= 10
    return pos + 8


@njit(cache=True, nogil=True)
def write(buf, pos, vrows, nrows, faces, with_normals):
    for i in range(vrows.shape[0]):
        buf[pos] = 118  # 'v'
        pos += 1
        for k in range(vrows.shape[1]):
            buf[pos] = 32
            pos = put_number(buf, pos + 1, vrows[i, k])
        buf[pos] = 10
        pos += 1
    for i in range(nrows.shape[0]):
        buf[pos] = 118
        buf[pos + 1] = 110  # 'vn'
        pos += 2
        for k in range(3):
            buf[pos] = 32
            pos = put_number(buf, pos + 1, nrows[i, k])
        buf[pos] = 10
        pos += 1
    for i in range(faces.shape[0]):
        buf[pos] = 102  # 'f'
        pos += 1
        for k in range(3):
            buf[pos] = 32
            pos = put_int(buf, pos + 1, faces[i, k] + 1)
            if with_normals:
                buf[pos] = 47
                buf[pos + 1] = 47  # '//'
                pos = put_int(buf, pos + 2, faces[i, k] + 1)
        buf[pos] = 10
        pos += 1
    buf[pos] = 10  # the empty last line
    return pos + 1
