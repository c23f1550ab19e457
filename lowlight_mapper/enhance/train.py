"""Unsupervised training of UVLE-Net (paper Sec. 4.1): Adam, lr 1e-3, losses of Eq. 6.

Data: a folder of photographs (any exposure; the paper uses SICE), read as grey. Each step takes a
batch of random crops, seeded per step (``numpy.random.default_rng([seed, step])``) so that a
resumed run draws exactly the crops an uninterrupted run would have.

Scale mix (``fast_fraction``): with that probability a step trains the *fast path* instead: a
crop ``fast_crop_factor`` times larger is enhanced with maps estimated at 1/f (f drawn from
``fast_downscales``) and upsampled bilinearly, and the losses are computed on the full-resolution
result (smoothness on the low-resolution maps the net produced). This keeps the net's maps
consistent across input scales, which the ``uvle-fast`` inference path relies on. Everything else
is the paper's recipe.

Darkened crops (``darken``, weights v3): with that probability each crop is passed through the
project's low-light camera model (:mod:`lowlight_mapper.synth.darken`: inverse sRGB response,
cos^4 vignetting of the crop's window in its photo, a linear exposure drawn log-uniformly from
``darken_exposure``, Poisson-Gaussian sensor noise, 8-bit quantisation). The other crops are plain
SICE crops (the paper's input). ``content_target`` decides what the information-difference loss
(Eq. 3) compares the enhanced crop with: ``"clean"`` = the same crop darkened *without* sensor
noise (same exposure, vignetting and quantisation), ``"input"`` = the noisy input itself (Eq. 3
read literally). With ``"input"`` a local gain is free (the content features are gain-invariant),
so amplified noise costs nothing; with ``"clean"`` every bit of noise the enhancement makes visible
to the feature extractor is a content error, so the net is taught to brighten only as far as the
signal, not the noise, carries. Plain crops use themselves as target either way. ``darken = 0``
draws exactly the crops of earlier versions (the darkening draws come after the crop draws).

Checkpoints (``CKPT``) hold state dicts only: ``{"model", "optim", "step", "config"}`` loaded with
``weights_only=True``; the final weights are written with :func:`uvle.save_weights`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

#: what the information-difference loss compares darkened crops with (see the module docstring)
CONTENT_TARGETS = ("clean", "input")

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".JPG", ".PNG", ".JPEG")


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (defaults: the paper's, with crop/steps sized for a CPU)."""

    steps: int = 2000  # optimiser steps
    crop: int = 128  # random crop side, pixels
    batch: int = 8  # crops per step
    lr: float = 1e-3  # Adam learning rate (paper: 1e-3)
    seed: int = 0  # seeds init and crops
    iterations: int = 5  # n maps applied during training (paper: 5)
    update: str = "bounded"  # Eq. 2 reading
    exposure_level: float = 0.6  # E of Eq. 4 (paper: 0.6)
    patch: int = 16  # Eq. 4 patch size
    w_idl: float = 0.01  # Eq. 6 weights (paper: 0.01, 50, 100); 0 removes a loss
    w_ecl: float = 50.0
    w_isl: float = 100.0
    vgg: str | None = None  # torchvision VGG-16 state dict; None = built-in structure features
    fast_fraction: float = 0.5  # share of steps that train the downscaled-map (fast) path
    fast_downscales: tuple[int, ...] = (4, 8)
    fast_crop_factor: int = 2  # fast-path steps use crops this many times larger
    checkpoint_every: int = 200  # steps between checkpoints (0 = only at the end)
    device: str = "cpu"  # cpu | cuda | auto
    max_images: int | None = None  # use only the first N images (tests)
    darken: float = 0.0  # share of crops darkened with synth.darken's camera model (0 = paper: plain crops)
    darken_exposure: tuple[float, float] = (0.008, 0.15)  # log-uniform linear exposure range (very_dark 0.012 .. dim 0.12)
    content_target: str = "clean"  # L_idl target for darkened crops: "clean" (noise-free darkened) | "input" (noisy)
    content_features: str = "relative"  # built-in V: "relative" (local-mean normalised, gain-invariant) | "absolute"
    extra: dict = field(default_factory=dict)

    def validate(self) -> None:
        if self.steps < 0 or self.crop < 16 or self.batch < 1:
            raise ValueError("steps >= 0, crop >= 16 and batch >= 1 required")
        if not 0 <= self.iterations <= 8:
            raise ValueError("iterations must be in 0..8")
        if not 0.0 <= self.fast_fraction <= 1.0:
            raise ValueError("fast_fraction must be in [0, 1]")
        if not 0.0 <= self.darken <= 1.0:
            raise ValueError("darken must be in [0, 1]")
        lo, hi = self.darken_exposure
        if not 0.0 < lo <= hi <= 1.0:
            raise ValueError("darken_exposure must be 0 < LO <= HI <= 1")
        if self.content_features not in ("relative", "absolute"):
            raise ValueError("content_features must be relative or absolute")
        if self.content_target not in CONTENT_TARGETS:
            raise ValueError(f"content_target must be one of {', '.join(CONTENT_TARGETS)}")


def load_grey_images(folder: str | Path, max_images: int | None = None, min_side: int = 16) -> list[np.ndarray]:
    """Every image in ``folder`` (sorted, recursive) as grey uint8 arrays."""
    import cv2

    from ..errors import InputError

    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "training data folder not found")
    files = sorted(p for p in folder.rglob("*") if p.suffix in IMAGE_EXTS and p.is_file())
    if max_images:
        files = files[:max_images]
    imgs = []
    for p in files:
        im = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if im is None:
            log.warning("%s: unreadable image, skipped", p)
            continue
        if min(im.shape) >= min_side:
            imgs.append(im)
    if not imgs:
        raise InputError(folder, "no readable images (jpg/png/bmp/tif) in the training folder")
    return imgs


def sample_batch(images: list[np.ndarray], rng: np.random.Generator, crop: int, batch: int,
                 darken: float = 0.0, darken_exposure: tuple[float, float] = (0.008, 0.15),
                 content_target: str = "clean", return_info: bool = False):
    """Random grey crops ``(batch, 1, crop, crop)`` float32 in [0, 1]; smaller images are upscaled.

    With ``darken = 0`` (default) returns the crops only. With ``darken > 0`` returns
    ``(inputs, targets)``: each crop is darkened with probability ``darken`` (see the module
    docstring) and its target for the information-difference loss is the noise-free darkened crop
    (``content_target="clean"``) or the noisy input (``"input"``); plain crops are their own target.
    ``return_info`` adds a list of the exposure per crop (1.0 = not darkened).
    """
    import cv2

    out = np.empty((batch, 1, crop, crop), np.float32)
    ref = out if darken <= 0 else np.empty_like(out)
    info = []
    for b in range(batch):
        im = images[int(rng.integers(len(images)))]
        h, w = im.shape
        if min(h, w) < crop:
            s = crop / min(h, w)
            im = cv2.resize(im, (max(crop, round(w * s)), max(crop, round(h * s))), interpolation=cv2.INTER_LINEAR)
            h, w = im.shape
        y = int(rng.integers(h - crop + 1))
        x = int(rng.integers(w - crop + 1))
        c = im[y : y + crop, x : x + crop]
        if rng.random() < 0.5:
            c = c[:, ::-1]
        exposure = 1.0
        if darken > 0 and rng.random() < darken:
            lo, hi = darken_exposure
            exposure = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
            noisy, clean = darken_crop(np.ascontiguousarray(c), exposure, rng, (h, w), (y, x))
            out[b, 0] = noisy.astype(np.float32) / 255.0
            ref[b, 0] = (clean if content_target == "clean" else noisy).astype(np.float32) / 255.0
        else:
            out[b, 0] = c.astype(np.float32) / 255.0
            if ref is not out:
                ref[b, 0] = out[b, 0]
        info.append(exposure)
    if darken <= 0:
        return (out, info) if return_info else out
    return (out, ref, info) if return_info else (out, ref)


_FALLOFF: dict = {}


def darken_crop(crop_u8: np.ndarray, exposure: float, rng: np.random.Generator, image_shape: tuple[int, int],
                offset: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Darken one grey crop with the project's camera model; ``(noisy_u8, noise_free_u8)``.

    The vignetting is that of the whole photo (``image_shape``, focal 0.9 x its larger side), cut
    at the crop's window (``offset`` = top-left corner), so crops from the border are darker, as
    in a real frame. The noise-free version goes through the same response, exposure, vignetting
    and 8-bit quantisation, only without the Poisson-Gaussian sensor.
    """
    from ..synth.darken import DarkenParams, encode, falloff_map, linearise, sensor

    params = DarkenParams()
    key = tuple(image_shape)
    if key not in _FALLOFF:
        if len(_FALLOFF) > 16:
            _FALLOFF.clear()
        _FALLOFF[key] = falloff_map(image_shape[0], image_shape[1], params)
    h, w = crop_u8.shape
    y, x = offset
    fall = _FALLOFF[key][y : y + h, x : x + w]
    lin = linearise(crop_u8, params) * fall * np.float32(exposure)
    return encode(sensor(lin, rng, params), params), encode(lin, params)


def _device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _batch(images, rng, crop: int, cfg: TrainConfig, dev):
    """(input, content target) tensors of one step; the target is the input unless crops are darkened."""
    import torch

    if cfg.darken <= 0:
        x = torch.from_numpy(sample_batch(images, rng, crop, cfg.batch)).to(dev)
        return x, x
    x, ref = sample_batch(images, rng, crop, cfg.batch, cfg.darken, cfg.darken_exposure, cfg.content_target)
    return torch.from_numpy(x).to(dev), torch.from_numpy(ref).to(dev)


def train(cfg: TrainConfig, data: str | Path, out: str | Path, resume: str | Path | None = None,
          on_step=None) -> dict:
    """Train UVLE-Net on the photos in ``data`` and write versioned weights to ``out``.

    ``on_step(step, parts)`` is called after every step (progress/ablation hooks). Returns a
    summary dict (steps, wall time, last/mean loss parts). Checkpoints go to ``out`` + ``.ckpt``.
    """
    import torch

    from ..errors import InputError
    from ..progress import progress
    from .losses import LossWeights, StructureFeatures, UVLELoss, VGG16Features
    from .uvle import UVLENet, apply_maps, save_weights

    cfg.validate()
    out = Path(out)
    ckpt_path = out.with_name(out.name + ".ckpt")
    dev = _device(cfg.device)
    images = load_grey_images(data, cfg.max_images)
    log.info("training UVLE-Net on %d images from %s (%d steps, crop %d, batch %d, %s; darkened share %.2f, "
             "content target %s)", len(images), data, cfg.steps, cfg.crop, cfg.batch, dev, cfg.darken,
             cfg.content_target if cfg.darken > 0 else "input")

    torch.manual_seed(cfg.seed)
    net = UVLENet().to(dev)
    if cfg.vgg:
        content = VGG16Features.from_file(cfg.vgg)
    elif cfg.content_features == "absolute":  # responses / 0.25 instead of / (local mean + 0.01)
        content = StructureFeatures(eps=0.25, local_norm=False)
    else:
        content = StructureFeatures()
    crit = UVLELoss(LossWeights(cfg.w_idl, cfg.w_ecl, cfg.w_isl), cfg.exposure_level, cfg.patch, content).to(dev)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    start = 0
    if resume:
        resume = Path(resume)
        if not resume.is_file():
            raise InputError(resume, "checkpoint not found")
        try:
            ck = torch.load(resume, map_location=dev, weights_only=True)
            net.load_state_dict(ck["model"])
            opt.load_state_dict(ck["optim"])
            start = int(ck["step"])
        except (KeyError, RuntimeError, ValueError) as e:
            raise InputError(resume, f"not a UVLE-Net training checkpoint ({type(e).__name__}: {e})") from None
        log.info("resumed from %s at step %d", resume, start)

    def save_ckpt(step: int) -> None:
        tmp = ckpt_path.with_name(ckpt_path.name + ".tmp")
        ckpt_path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"model": net.state_dict(), "optim": opt.state_dict(), "step": step,
                    "config": {k: v for k, v in asdict(cfg).items() if k != "extra"}}, tmp)
        tmp.replace(ckpt_path)

    t0 = time.time()
    hist: list[dict] = []
    net.train()
    for step in progress(range(start, cfg.steps), total=cfg.steps - start, desc="train UVLE-Net", unit="step"):
        rng = np.random.default_rng([cfg.seed, step])
        fast = rng.random() < cfg.fast_fraction
        if fast:
            f = int(rng.choice(cfg.fast_downscales))
            x, ref = _batch(images, rng, cfg.crop * cfg.fast_crop_factor, cfg, dev)
            small = torch.nn.functional.interpolate(x, scale_factor=1.0 / f, mode="area")
            maps_small = net.maps(small)
            maps = torch.nn.functional.interpolate(maps_small, size=x.shape[-2:], mode="bilinear", align_corners=False)
            y = apply_maps(x, maps, cfg.iterations, cfg.update)
            smooth_maps = maps_small[:, : cfg.iterations]
        else:
            x, ref = _batch(images, rng, cfg.crop, cfg, dev)
            maps = net.maps(x)
            y = apply_maps(x, maps, cfg.iterations, cfg.update)
            smooth_maps = maps[:, : cfg.iterations]
        loss, parts = crit(y, ref, smooth_maps)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        parts["fast"] = bool(fast)
        hist.append(parts)
        if on_step is not None:
            on_step(step, parts)
        if step % 100 == 0:
            log.info("step %d/%d loss %.3f (ecl %.4f isl %.5f idl %.4f) %.0f s", step, cfg.steps, parts["total"],
                     parts["ecl"], parts["isl"], parts["idl"], time.time() - t0)
        if cfg.checkpoint_every and (step + 1) % cfg.checkpoint_every == 0:
            save_ckpt(step + 1)
    wall = time.time() - t0
    if cfg.steps > start or not ckpt_path.exists():
        save_ckpt(cfg.steps)
    tail = hist[-100:] if hist else []
    mean = {k: float(np.mean([h[k] for h in tail])) for k in ("idl", "ecl", "isl", "total")} if tail else {}
    meta = {"steps": cfg.steps, "resumed_from": start, "wall_s": round(wall, 1), "images": len(images),
            "data": str(data), "content_loss": "vgg16-relu3_3" if cfg.vgg else (
                "structure-bank" if cfg.content_features == "relative" else "structure-bank-absolute"),
            "darken": cfg.darken, "content_target": cfg.content_target if cfg.darken > 0 else "input",
            "loss_last100": mean, "config": {k: (list(v) if isinstance(v, tuple) else v)
                                             for k, v in asdict(cfg).items() if k not in ("extra", "vgg")}}
    save_weights(net.cpu(), out, meta)
    log.info("wrote %s (%.0f s)", out, wall)
    return meta
