"""Classic low-light enhancers, the peers UVLE-Net is compared with (same code path as the net).

Every function maps a grey image ``(H, W) float32 in [0, 1]`` to an enhanced grey image of the
same shape and range; colour frames are handled by :mod:`.api` (the grey gain is applied to the
RGB channels, for every method alike). ``color`` (``(H, W, 3) float32 in [0, 1]``), where a
method has a colour-specific step, may be passed along.

* :func:`msrcr` Multi-Scale Retinex with colour restoration (Jobson, Rahman, Woodell 1997):
  Gaussian surrounds of sigma 15, 80 and 250 px, equal weights, natural log. In the grey code
  path the colour-restoration factor ``beta (log(alpha I) - log(sum_c I_c))`` is a constant
  (``beta log(alpha / 1)``, alpha = 125, beta = 46), so MSRCR equals MSR times a constant; the
  gain/offset (G = 192, b = -30 of the paper, an affine map) and the final "simplest colour
  balance" (clip 1 % at each end, stretch to [0, 1]) then fix the output range. The affine
  gain/offset is therefore absorbed by the stretch and the result does not depend on it.
* :func:`lime` LIME (Guo, Li, Ling 2017): initial illumination = max over colour channels
  (grey itself for grey frames), structure-aware refinement with the sped-up solver (strategy
  III weights: Gaussian-smoothed gradients, sigma 2), solved as one sparse linear system with
  scipy on a map downscaled to at most ``max_side`` px and upsampled; ``I / T^gamma`` with
  gamma = 0.8, alpha = 0.15. (LIME's optional BM3D denoising is not applied.)
* :func:`clahe` OpenCV CLAHE; :func:`gamma` fixed power law; :func:`auto_gamma` the exponent that
  maps the mean brightness to 0.5; :func:`none` the identity.
"""

from __future__ import annotations

import numpy as np

MSRCR_SCALES = (15.0, 80.0, 250.0)


def none(grey: np.ndarray, color: np.ndarray | None = None) -> np.ndarray:
    return grey.astype(np.float32, copy=True)


def gamma(grey: np.ndarray, exponent: float = 0.45, color: np.ndarray | None = None) -> np.ndarray:
    """``grey ** exponent``."""
    return np.power(np.clip(grey, 0.0, 1.0), exponent).astype(np.float32)


def auto_gamma(grey: np.ndarray, target: float = 0.5, color: np.ndarray | None = None,
               limits: tuple[float, float] = (0.1, 3.0)) -> np.ndarray:
    """Power law whose exponent maps the mean brightness to ``target`` (clamped to ``limits``)."""
    m = float(np.clip(grey.mean(), 1e-4, 0.9999))
    g = float(np.clip(np.log(target) / np.log(m), *limits))
    return gamma(grey, g)


def clahe(grey: np.ndarray, clip: float = 2.0, tiles: int = 8, color: np.ndarray | None = None) -> np.ndarray:
    """OpenCV CLAHE on the 8-bit image (clip limit, tiles x tiles grid)."""
    import cv2

    u8 = np.clip(grey * 255.0 + 0.5, 0, 255).astype(np.uint8)
    out = cv2.createCLAHE(clipLimit=clip, tileGridSize=(tiles, tiles)).apply(u8)
    return out.astype(np.float32) / 255.0


def _simplest_balance(x: np.ndarray, low: float = 0.01, high: float = 0.01) -> np.ndarray:
    lo, hi = np.quantile(x, [low, 1.0 - high])
    if hi - lo < 1e-9:
        return np.zeros_like(x, dtype=np.float32)
    return np.clip((x - lo) / (hi - lo), 0.0, 1.0).astype(np.float32)


def msr(grey: np.ndarray, scales: tuple[float, ...] = MSRCR_SCALES) -> np.ndarray:
    """Multi-scale retinex response ``mean_s log(I) - log(G_s * I)`` of ``I = 255 grey + 1``."""
    import cv2

    img = grey.astype(np.float32) * 255.0 + 1.0
    logi = np.log(img)
    r = np.zeros_like(img)
    for s in scales:
        blur = cv2.GaussianBlur(img, (0, 0), sigmaX=s, sigmaY=s, borderType=cv2.BORDER_REFLECT)
        r += logi - np.log(blur)
    return r / len(scales)


def msrcr(grey: np.ndarray, color: np.ndarray | None = None, scales: tuple[float, ...] = MSRCR_SCALES,
          alpha: float = 125.0, beta: float = 46.0, gain: float = 192.0, offset: float = -30.0,
          clip: float = 0.01) -> np.ndarray:
    """MSRCR on the grey channel (see the module docstring for the colour-restoration term)."""
    c = beta * np.log(alpha)  # colour restoration of a single channel: a constant
    r = gain * (c * msr(grey, scales)) + offset
    return _simplest_balance(r, clip, clip)


def _lime_weights(t0: np.ndarray, sigma: float, eps: float) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    dx = np.zeros_like(t0)
    dy = np.zeros_like(t0)
    dx[:, :-1] = t0[:, 1:] - t0[:, :-1]
    dy[:-1, :] = t0[1:, :] - t0[:-1, :]
    gx = cv2.GaussianBlur(dx, (0, 0), sigma)
    gy = cv2.GaussianBlur(dy, (0, 0), sigma)
    gauss_sum = 1.0  # a normalised Gaussian sums to one
    wx = gauss_sum / (np.abs(gx) + eps)
    wy = gauss_sum / (np.abs(gy) + eps)
    return wx, wy


def lime_illumination(t0: np.ndarray, alpha: float = 0.15, sigma: float = 2.0, eps: float = 1e-3) -> np.ndarray:
    """Refined illumination: ``argmin_T ||T - T0||^2 + alpha sum_d W_d (d_d T)^2`` (one sparse solve)."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    h, w = t0.shape
    n = h * w
    wx, wy = _lime_weights(t0.astype(np.float64), sigma, eps)
    wx[:, -1] = 0.0  # no forward difference beyond the border
    wy[-1, :] = 0.0
    idx = np.arange(n).reshape(h, w)
    # forward difference operators
    ex = sp.csr_matrix((np.r_[-np.ones(n), np.ones(n)],
                        (np.r_[idx.ravel(), idx.ravel()], np.r_[idx.ravel(), np.roll(idx, -1, axis=1).ravel()])),
                       shape=(n, n))
    ey = sp.csr_matrix((np.r_[-np.ones(n), np.ones(n)],
                        (np.r_[idx.ravel(), idx.ravel()], np.r_[idx.ravel(), np.roll(idx, -1, axis=0).ravel()])),
                       shape=(n, n))
    a = sp.identity(n, format="csr") + alpha * (ex.T @ sp.diags(wx.ravel()) @ ex + ey.T @ sp.diags(wy.ravel()) @ ey)
    t = spla.spsolve(a.tocsc(), t0.ravel().astype(np.float64))
    return np.clip(t.reshape(h, w), 0.0, 1.0).astype(np.float32)


def lime(grey: np.ndarray, color: np.ndarray | None = None, alpha: float = 0.15, gamma_t: float = 0.8,
         max_side: int = 160, floor: float = 0.02) -> np.ndarray:
    """LIME enhancement of the grey image (illumination from the max channel when colour is given)."""
    import cv2

    t0 = (color.max(axis=2) if color is not None else grey).astype(np.float32)
    h, w = t0.shape
    s = min(1.0, max_side / max(h, w))
    small = cv2.resize(t0, (max(2, round(w * s)), max(2, round(h * s))), interpolation=cv2.INTER_AREA) if s < 1 else t0
    t_small = lime_illumination(small, alpha)
    t = cv2.resize(t_small, (w, h), interpolation=cv2.INTER_LINEAR) if s < 1 else t_small
    t = np.maximum(t, floor)  # floor the map: no division blow-up in black regions
    return np.clip(grey / np.power(t, gamma_t), 0.0, 1.0).astype(np.float32)


CLASSIC = {"none": none, "gamma": gamma, "auto-gamma": auto_gamma, "clahe": clahe, "msrcr": msrcr, "lime": lime}
