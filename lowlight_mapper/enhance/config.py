"""Config of the enhance stage (owned by the enhance package)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


METHODS = ("uvle", "uvle-fast", "uvle-full", "msrcr", "lime", "clahe", "gamma", "auto-gamma", "none",
           "zero-dce", "zero-dce-pp")


@dataclass(frozen=True)
class EnhanceConfig:
    """Low-light enhancement of every frame before tracking and fusion."""

    # uvle (= uvle-fast: UVLE-Net, maps at 1/downscale, real time) | uvle-full (maps at full resolution)
    # | msrcr | lime | clahe | gamma | auto-gamma | none | zero-dce | zero-dce-pp (published weights)
    method: str = "uvle"
    iterations: int = 5  # UVLE-Net: number n of reflectance maps applied (0..8)
    # uvle-fast: estimate the maps at 1/downscale and upsample them; 1 = full resolution. 0 = auto (session 4;
    # was 8): the largest power of two <= 16 that leaves the maps >= 30 rows: 16 for 480-row frames (the same
    # feature metrics as 8 at 1/2.7 of the cost, docs/notes/enhance.md), 8 for 240 rows
    downscale: int = 0
    weights: Optional[str] = None  # UVLE-Net weights file; null = the shipped weights
    # Eq. 2 reading: illumination (bounded curve on the frame at 1/downscale, applied as a smooth gain;
    # default, see enhance/uvle.py) | bounded (per pixel: I + R I (1 - I), the paper-literal reading) | log
    update: str = "illumination"
    # UVLE-Net gain limit: output <= max_gain x input (0 = off = the paper). A documented deviation
    # (like CLAHE's clip limit): stops noise-dominated near-black regions being lifted to E = 0.6
    max_gain: float = 3.0
    temporal_smoothing: float = 0.0  # 0..1 exponential smoothing of the maps over frames
    # UVLE-Net paths only: noise-aware pre-filter before the gain (session 5, docs/notes/enhance.md). none | auto
    # ("none", not "off": YAML reads an unquoted off as false):
    # each frame's sensor-noise sigma is estimated (robust median of the finest-scale Laplacian residual, grey
    # levels) relative to its mean brightness, r = sigma / mean; a Gaussian blur of denoise_sigma px is blended in
    # with weight clip((r - denoise_start) / (denoise_full - denoise_start), 0, 1). With the defaults only very
    # dark frames (r >= 0.16, e.g. the darken model's very_dark: r ~ 0.18) are smoothed fully; dim (r ~ 0.04) and
    # dark (~0.09) frames and clean photos are returned bit-identical. Default auto since session 5: very_dark
    # confirmed KLT tracks +1.0 % on validation, +0.4 % on bench enhance --quick, dim/dark/photos unchanged
    denoise: str = "auto"
    denoise_sigma: float = 0.5  # Gaussian sigma (px) at full strength
    denoise_start: float = 0.12  # relative noise sigma / mean at which smoothing starts
    denoise_full: float = 0.16  # relative noise at which the blur is applied fully
    gamma: float = 0.45  # gamma method: exponent
    clahe_clip: float = 2.0  # CLAHE clip limit
    clahe_tiles: int = 8  # CLAHE tiles per side
    batch_size: int = 8  # frames per inference batch
    # network arithmetic on CPU: fp32 | bf16 (oneDNN bfloat16, ~4x faster where the CPU has AMX /
    # AVX512-BF16; maps differ by < 3e-3) | auto (bf16 where supported, else fp32). CUDA: always fp32
    precision: str = "fp32"
    device: str = "auto"  # auto | cpu | cuda
    # UVLE-Net's network runtime (session 6): auto | opencv | torch. opencv = OpenCV's DNN module on the weights'
    # ONNX copy (uvle_net.onnx beside uvle_net.pt; train writes one): the same maps to ~1e-7 at torch's speed on
    # the CPU without importing torch (2-3 s per process here). auto = opencv on the CPU when the weights have a
    # matching ONNX copy and fp32 is asked for; torch otherwise (CUDA, bf16, weights without a copy)
    backend: str = "auto"

    def validate(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.update not in ("illumination", "bounded", "log"):
            raise ValueError(f"update must be illumination, bounded or log, got {self.update!r}")
        if self.precision not in ("fp32", "bf16", "auto"):
            raise ValueError(f"precision must be fp32, bf16 or auto, got {self.precision!r}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.backend not in ("auto", "opencv", "torch"):
            raise ValueError(f"backend must be auto, opencv or torch, got {self.backend!r}")
        if self.max_gain != 0 and self.max_gain < 1.0:
            raise ValueError(f"max_gain must be 0 (off) or >= 1, got {self.max_gain}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not 0 <= self.iterations <= 8:
            raise ValueError(f"iterations must be in 0..8, got {self.iterations}")
        if self.downscale < 0:
            raise ValueError(f"downscale must be >= 1, or 0 (auto), got {self.downscale}")
        if self.denoise not in ("none", "auto"):
            raise ValueError(f"denoise must be none or auto, got {self.denoise!r}")
        if not 0.0 < self.denoise_sigma <= 3.0:
            raise ValueError(f"denoise_sigma must be in (0, 3] px, got {self.denoise_sigma}")
        if not 0.0 <= self.denoise_start < self.denoise_full:
            raise ValueError("denoise_start and denoise_full must satisfy 0 <= start < full, got "
                             f"{self.denoise_start}, {self.denoise_full}")
        if not 0.0 <= self.temporal_smoothing < 1.0:
            raise ValueError(f"temporal_smoothing must be in [0, 1), got {self.temporal_smoothing}")
