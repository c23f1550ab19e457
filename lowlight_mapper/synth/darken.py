"""The low-light camera model: turn well-lit 8-bit frames into physically plausible dark ones.

Pipeline per frame (all in float32, RGB or grey)::

    u8 --inverse camera response--> linear x in [0, 1]
       --spatial falloff (cos^4 vignetting, optional head-lamp spot)--> x * v(u, v)
       --exposure factor k (constant or a schedule over time)--> x * v * k
       --optional motion blur (integration during the exposure)-->
       --photo-electrons: lambda = x * full_well_e--> Poisson(lambda) + N(0, read_noise_e^2)
       --analog gain, normalise by full well, clip, quantise to 8 bits--> camera response --> u8

This is the synthesis of Lv, Li and Lu, "Attention guided low-light image enhancement with a
large scale low-light simulation dataset", IJCV 129 (2021): undo the camera's gamma, scale the
linear image down (exposure), add Poisson-Gaussian noise, re-apply the gamma. The noise follows
the heteroscedastic Poisson-Gaussian model of Foi et al., "Practical Poissonian-Gaussian noise
modeling and fitting for single-image raw-data", IEEE TIP 17 (2008): for a linear output ``y``,
``Var[y] = a * E[y] + b`` with ``a = gain / full_well_e`` and ``b = (gain * read_noise_e /
full_well_e)^2`` (the form also used by Brooks et al., "Unprocessing images for learned raw
denoising", CVPR 2019, and Wei et al., "A physics-based noise formation model for extreme
low-light raw denoising", CVPR 2020).

Default sensor parameters (:class:`DarkenParams`):

* ``full_well_e = 6000`` electrons: typical of 1.4-2 um back-side-illuminated CMOS pixels such as
  the 1080p colour sensor of a RealSense D435 (data sheets of such sensors give 4-10 ke-).
* ``read_noise_e = 2.5`` electrons rms: typical of modern small-pixel CMOS at unity gain (1-3 e-;
  Wei et al. 2020 fit 1-4 e- equivalent at high ISO).
* ``gain = 1``: analog gain (ISO amplification) after the photo-electrons; raising it brightens the
  image and amplifies both noise terms (so ``a`` grows linearly with ``gain``).
* camera response: the sRGB curve (IEC 61966-2-1); ``gamma=2.2`` is the alternative Lv et al. use.
* vignetting: natural ``cos^4`` fall-off of a lens with the recording's focal length, scaled by
  ``vignetting`` (1 = full cos^4, 0 = none).

Named darkness levels are exposure factors on the linear image; on the 7-Scenes kitchen (mean
grey about 95/255 after the default vignetting at exposure 1) they give mean grey of about 31
(``dim``, 0.12), 14 (``dark``, 0.035) and 6 (``very_dark``, 0.012): ``lowlight-mapper bench synth``
measures them (``docs/notes/synth.md``).

Depth and poses pass through unchanged; everything is deterministic given ``seed`` (each frame
draws from ``numpy.random.default_rng([seed, frame_index])``, so frame i is the same whatever
else is darkened).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterable, Iterator

import numpy as np

from ..errors import ConfigError, InputError

log = logging.getLogger(__name__)

#: exposure factors (linear) of the named darkness levels
LEVELS: dict[str, float] = {"lit": 1.0, "dim": 0.12, "dark": 0.035, "very_dark": 0.012}
#: names accepted by ``--schedule``
SCHEDULES = ("constant", "dim-to-dark", "dark-and-back", "flicker")


@dataclass(frozen=True)
class DarkenParams:
    """Parameters of the low-light camera model (see the module docstring for sources)."""

    exposure: float = LEVELS["dark"]  # linear exposure factor (1 = as recorded); schedules scale it over time
    schedule: str = "constant"  # constant | dim-to-dark | dark-and-back | flicker
    schedule_start: float = LEVELS["dim"]  # exposure at the start of a schedule
    schedule_end: float = LEVELS["very_dark"]  # exposure at the darkest point of a schedule
    full_well_e: float = 6000.0  # electrons at linear signal 1.0 (full well)
    read_noise_e: float = 2.5  # Gaussian read noise, electrons rms
    gain: float = 1.0  # analog gain after the photo-electrons (ISO amplification)
    black_level: float = 0.0  # linear offset added before quantisation (0 = black-level subtracted)
    response: str = "srgb"  # srgb | gamma: camera response used to linearise and re-apply
    gamma: float = 2.2  # exponent when response == "gamma"
    vignetting: float = 1.0  # strength of the cos^4 lens fall-off (0 = none, 1 = full)
    spot: float = 0.0  # strength of a head-lamp spot: light = (1 - spot) + spot * gaussian
    spot_sigma: float = 0.35  # spot radius (Gaussian sigma) as a fraction of the image diagonal
    motion_blur_px: float = 0.0  # length of a linear motion blur kernel in pixels (0 = none)
    poisson: bool = True  # exact Poisson shot noise (False: Gaussian approximation, faster)
    seed: int = 0  # random seed (per frame: default_rng([seed, frame_index]))

    def validate(self) -> None:
        if not self.exposure > 0:
            raise ValueError(f"exposure must be > 0, got {self.exposure}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if not (self.schedule_start > 0 and self.schedule_end > 0):
            raise ValueError("schedule_start and schedule_end must be > 0")
        if not self.full_well_e > 0:
            raise ValueError(f"full_well_e must be > 0, got {self.full_well_e}")
        if self.read_noise_e < 0:
            raise ValueError(f"read_noise_e must be >= 0, got {self.read_noise_e}")
        if not self.gain > 0:
            raise ValueError(f"gain must be > 0, got {self.gain}")
        if self.response not in ("srgb", "gamma"):
            raise ValueError(f"response must be srgb or gamma, got {self.response!r}")
        if not self.gamma > 0:
            raise ValueError("gamma must be > 0")
        if not 0 <= self.vignetting <= 1 or not 0 <= self.spot <= 1:
            raise ValueError("vignetting and spot must be in [0, 1]")
        if not self.spot_sigma > 0:
            raise ValueError("spot_sigma must be > 0")
        if self.motion_blur_px < 0:
            raise ValueError("motion_blur_px must be >= 0")

    @property
    def noise_a(self) -> float:
        """Slope of Var[y] against E[y] for the linear output y (Foi et al. 2008 ``a``)."""
        return self.gain / self.full_well_e

    @property
    def noise_b(self) -> float:
        """Signal-independent variance of the linear output (Foi et al. 2008 ``b``)."""
        return (self.gain * self.read_noise_e / self.full_well_e) ** 2


def params_for_level(level: str, **changes) -> DarkenParams:
    """:class:`DarkenParams` at a named level (``dim``, ``dark``, ``very_dark``, ``lit``)."""
    if level not in LEVELS:
        raise ConfigError(f"unknown darkness level {level!r} (known: {', '.join(LEVELS)})")
    return replace(DarkenParams(exposure=LEVELS[level]), **changes)


# --------------------------------------------------------------------------------------------
# camera response
# --------------------------------------------------------------------------------------------


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear (IEC 61966-2-1 EOTF), float32."""
    x = np.asarray(x, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear values in [0, 1] -> sRGB-encoded, float32."""
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, x * 12.92, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


_LUT_CACHE: dict = {}


def _u8_to_linear_lut(params: DarkenParams) -> np.ndarray:
    key = ("inv", params.response, params.gamma)
    if key not in _LUT_CACHE:
        v = np.arange(256, dtype=np.float32) / 255.0
        _LUT_CACHE[key] = srgb_to_linear(v) if params.response == "srgb" else v ** np.float32(params.gamma)
    return _LUT_CACHE[key]


def _linear_to_u8_lut(params: DarkenParams, size: int = 4096) -> np.ndarray:
    """LUT over linear [0, 1] in ``size`` steps -> u8 (applied after clipping); fine steps near 0."""
    key = ("fwd", params.response, params.gamma, size)
    if key not in _LUT_CACHE:
        # sample the linear axis quadratically so the steep part of the curve near 0 is resolved
        s = (np.arange(size, dtype=np.float64) / (size - 1)) ** 2
        enc = linear_to_srgb(s) if params.response == "srgb" else s ** (1.0 / params.gamma)
        _LUT_CACHE[key] = np.clip(np.round(np.asarray(enc, np.float64) * 255.0), 0, 255).astype(np.uint8)
    return _LUT_CACHE[key]


def linearise(color_u8: np.ndarray, params: DarkenParams | None = None) -> np.ndarray:
    """8-bit camera image -> linear float32 in [0, 1] (inverse camera response)."""
    params = params or DarkenParams()
    return _u8_to_linear_lut(params)[np.asarray(color_u8, dtype=np.uint8)]


def encode(linear: np.ndarray, params: DarkenParams | None = None) -> np.ndarray:
    """Linear float image -> 8-bit with the camera response (clips to [0, 1]).

    The quantisation to 8 bits happens on the encoded value (as a camera's ISP does).
    """
    params = params or DarkenParams()
    lut = _linear_to_u8_lut(params)
    n = len(lut) - 1
    x = np.clip(linear, 0.0, 1.0)
    idx = np.sqrt(x, dtype=np.float32) * np.float32(n) + np.float32(0.5)
    return lut[idx.astype(np.int32)]


# --------------------------------------------------------------------------------------------
# the sensor
# --------------------------------------------------------------------------------------------


def falloff_map(height: int, width: int, params: DarkenParams, focal_px: float | None = None) -> np.ndarray:
    """(H, W) float32 spatial light fall-off in (0, 1]: cos^4 vignetting times a head-lamp spot."""
    f = float(focal_px) if focal_px else 0.9 * max(width, height)
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    r2 = ((x - cx) ** 2 + (y - cy) ** 2) / np.float32(f * f)
    cos4 = 1.0 / (1.0 + r2) ** 2  # cos^4(theta) with tan(theta) = r / f
    v = (1.0 - params.vignetting) + params.vignetting * cos4
    if params.spot > 0:
        diag = np.hypot(width, height)
        s2 = ((x - cx) ** 2 + (y - cy) ** 2) / np.float32((params.spot_sigma * diag) ** 2)
        v = v * ((1.0 - params.spot) + params.spot * np.exp(-0.5 * s2))
    return v.astype(np.float32)


def motion_blur(linear: np.ndarray, length_px: float, angle_rad: float) -> np.ndarray:
    """Linear motion blur (box kernel of ``length_px`` along ``angle_rad``) of a float image."""
    import cv2

    if length_px < 1.0:
        return linear
    k = int(np.ceil(length_px)) | 1
    kern = np.zeros((k, k), np.float32)
    c = (k - 1) / 2.0
    for s in np.linspace(-length_px / 2, length_px / 2, max(2 * k, 8)):
        xx, yy = c + s * np.cos(angle_rad), c + s * np.sin(angle_rad)
        xi, yi = int(round(xx)), int(round(yy))
        if 0 <= xi < k and 0 <= yi < k:
            kern[yi, xi] += 1.0
    kern /= kern.sum()
    return cv2.filter2D(linear, -1, kern, borderType=cv2.BORDER_REFLECT)


def sensor(signal_linear: np.ndarray, rng: np.random.Generator, params: DarkenParams) -> np.ndarray:
    """Expose a linear irradiance image (already scaled by exposure; 1 = full well) on the sensor.

    Returns the linear output ``y = gain * (Poisson(x * FW) + N(0, read^2)) / FW + black_level``,
    clipped to [0, 1], float32. ``Var[y] = params.noise_a * E[y] + params.noise_b`` before clipping.
    """
    x = np.clip(np.asarray(signal_linear, dtype=np.float32), 0.0, None)
    fw = np.float32(params.full_well_e)
    lam = x * fw
    r2 = np.float32(params.read_noise_e**2)
    if params.poisson:
        electrons = rng.poisson(lam).astype(np.float32)
        if params.read_noise_e > 0:
            electrons += np.float32(params.read_noise_e) * rng.standard_normal(lam.shape, dtype=np.float32)
    else:  # Gaussian approximation of shot + read noise: one draw with the summed variance
        electrons = lam + np.sqrt(lam + r2) * rng.standard_normal(lam.shape, dtype=np.float32)
    y = electrons * np.float32(params.gain / params.full_well_e)
    if params.black_level:
        y += np.float32(params.black_level)
    return np.clip(y, 0.0, 1.0, out=y)


def darken_frame(color_u8: np.ndarray, exposure: float, rng: np.random.Generator,
                 params: DarkenParams | None = None, falloff: np.ndarray | None = None,
                 focal_px: float | None = None) -> np.ndarray:
    """Darken one 8-bit frame ((H, W, 3) RGB or (H, W) grey) by a linear ``exposure`` factor.

    Args:
        color_u8: the well-lit image, uint8.
        exposure: linear exposure factor (e.g. ``LEVELS["dark"]``); 1 keeps the brightness.
        rng: random generator (shot/read noise, blur direction).
        params: the sensor model; ``params.exposure`` is ignored here (``exposure`` wins).
        falloff: optional precomputed (H, W) spatial fall-off (:func:`falloff_map`).
        focal_px: focal length for the cos^4 vignetting when ``falloff`` is not given.

    Returns:
        uint8 image of the same shape.
    """
    params = params or DarkenParams()
    img = np.asarray(color_u8)
    if img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise ValueError(f"darken_frame needs an (H, W) or (H, W, 3) uint8 image, got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    lin = linearise(img, params)
    if falloff is None and (params.vignetting > 0 or params.spot > 0):
        falloff = falloff_map(h, w, params, focal_px)
    scale = np.float32(exposure)
    if falloff is not None:
        lin = lin * (falloff[..., None] if lin.ndim == 3 else falloff) * scale
    else:
        lin = lin * scale
    if params.motion_blur_px > 0:
        lin = motion_blur(lin, params.motion_blur_px, float(rng.uniform(0, np.pi)))
    return encode(sensor(lin, rng, params), params)


# --------------------------------------------------------------------------------------------
# schedules and sequences
# --------------------------------------------------------------------------------------------


def exposure_schedule(n: int, params: DarkenParams, timestamps: np.ndarray | None = None) -> np.ndarray:
    """(n,) exposure factor per frame.

    * ``constant``: ``params.exposure`` everywhere.
    * ``dim-to-dark``: ``schedule_start`` for the first 20 % of the frames, a log-linear ramp to
      ``schedule_end`` until 60 %, then ``schedule_end`` (walking from a dim area into a dark one).
    * ``dark-and-back``: dim -> dark over the first half, dark -> dim over the second (a revisit).
    * ``flicker``: ``params.exposure`` modulated by a 100 Hz mains flicker sampled at the frame
      times (lamps on 50 Hz mains; +-30 %) — needs timestamps, else assumes 30 Hz.
    """
    if n <= 0:
        return np.zeros(0)
    s = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    la, lb = np.log(params.schedule_start), np.log(params.schedule_end)
    if params.schedule == "constant":
        return np.full(n, params.exposure)
    if params.schedule == "dim-to-dark":
        r = np.clip((s - 0.2) / 0.4, 0.0, 1.0)
        return np.exp(la + (lb - la) * r)
    if params.schedule == "dark-and-back":
        r = 1.0 - np.abs(2.0 * s - 1.0)
        r = np.clip((r - 0.1) / 0.6, 0.0, 1.0)
        return np.exp(la + (lb - la) * r)
    if params.schedule == "flicker":
        t = np.asarray(timestamps, dtype=np.float64) if timestamps is not None else np.arange(n) / 30.0
        # exposure shorter than the 10 ms flicker period: phase of the frame start matters
        return params.exposure * (1.0 + 0.3 * np.sin(2 * np.pi * 100.0 * (t - t[0]) + 0.7))
    raise ConfigError(f"unknown schedule {params.schedule!r}")


def darken_frames(frames: Iterable, exposures: Callable[[int], float] | np.ndarray, params: DarkenParams) -> Iterator:
    """Darken a stream of :class:`~lowlight_mapper.io.base.Frame` (colour and grey); the rest passes through."""
    from ..io.base import Frame

    fall = None
    for fr in frames:
        exp = float(exposures(fr.index) if callable(exposures) else exposures[fr.index])
        rng = np.random.default_rng([params.seed, int(fr.index)])
        src = fr.color_u8 if fr.color_u8 is not None else fr.grey_u8
        if fall is None or fall.shape != src.shape[:2]:
            fall = falloff_map(src.shape[0], src.shape[1], params, fr.intrinsics.fx)
        dark = darken_frame(src, exp, rng, params, falloff=fall)
        meta = dict(fr.meta)
        meta["exposure"] = exp
        if fr.color_u8 is not None:
            yield Frame(fr.index, fr.timestamp, fr.intrinsics, color_u8=dark, depth_m=fr.depth_m,
                        world_from_cam_gt=fr.world_from_cam_gt, meta=meta)
        else:
            yield Frame(fr.index, fr.timestamp, fr.intrinsics, grey_u8=dark, depth_m=fr.depth_m,
                        world_from_cam_gt=fr.world_from_cam_gt, meta=meta)


_WRITABLE = ("bag", "tum", "7scenes")


def darken_sequence(seq, out: str | Path, params: DarkenParams | None = None, fmt: str | None = None,
                    progress_desc: str | None = None, overwrite: bool = False) -> Path:
    """Darken a whole recording and write it in the input's format (or ``fmt``).

    Depth, timestamps, intrinsics and ground truth (poses, mesh) pass through unchanged. The
    per-frame exposures are written beside the output (``exposure.csv`` inside a folder, or
    ``NAME.exposure.csv`` beside a bag).

    Args:
        seq: a :class:`~lowlight_mapper.io.base.Sequence` (from ``open_sequence``).
        out: output path (a folder for tum/7scenes, a ``.bag`` file for bag).
        params: the camera model; ``None`` = :class:`DarkenParams` defaults (level ``dark``).
        fmt: output format; default: the input's (``bag``, ``tum``, ``7scenes``).
        progress_desc: label of an extra progress bar (the writers show one already).
        overwrite: replace an existing output.
    """
    from ..io.write import write_sequence
    from ..progress import progress

    params = params or DarkenParams()
    try:
        params.validate()
    except ValueError as e:
        raise ConfigError(f"darken: {e}") from None
    out = Path(out)
    in_path = Path(seq.path).resolve()
    if out.resolve() == in_path or in_path in out.resolve().parents:
        raise InputError(out, "output must not be the input recording or inside it")
    fmt = fmt or seq.format
    if fmt not in _WRITABLE:
        raise InputError(seq.path, f"cannot write format {fmt!r}; choose one of {', '.join(_WRITABLE)} with --format")
    n = len(seq)
    exposures = exposure_schedule(n, params, seq.timestamps)
    frames = darken_frames(iter(seq), exposures, params)
    if progress_desc:
        frames = progress(frames, total=n, desc=progress_desc)
    gt = seq.groundtruth
    log.info("darkening %d frames of %s (%s, exposure %.4g..%.4g) -> %s (%s)", n, seq.path, params.schedule,
             float(exposures.min()), float(exposures.max()), out, fmt)
    path = write_sequence(frames, out, fmt, intrinsics=seq.intrinsics, rate_hz=seq.rate or 30.0,
                          depth_scale=seq.depth_scale or 0.001, groundtruth=gt, gt_mesh=seq.gt_mesh_path,
                          n_frames=n, overwrite=overwrite)
    _write_exposures(path, fmt, seq.timestamps, exposures)
    return path


def _write_exposures(path: Path, fmt: str, timestamps: np.ndarray, exposures: np.ndarray) -> Path:
    p = Path(path)
    target = (p / "exposure.csv") if p.is_dir() else p.with_name(p.stem + ".exposure.csv")
    tmp = target.with_name(target.name + ".tmp")
    lines = ["index,timestamp,exposure"] + [f"{i},{t:.9f},{e:.6g}" for i, (t, e) in enumerate(zip(timestamps, exposures))]
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(target)
    return target
