"""UVLE-Net: the unsupervised V-SLAM light-enhancement network, in one file.

Architecture (Table 1 of the paper), grey input ``(B, 1, H, W)`` in [0, 1]::

    x1 = ReLU(Conv1(I))             32 ch, 3x3, stride 1
    x2 = ReLU(Conv2(x1))            32 ch
    x3 = ReLU(Conv3(x2))            32 ch
    x4 = ReLU(Conv4(x3))            32 ch
    x5 = ReLU(Conv5(cat(x1, x4)))   32 ch  (64 in)
    x6 = ReLU(Conv6(cat(x2, x5)))   32 ch
    x7 = ReLU(Conv7(cat(x3, x6)))   32 ch
    R  = Tanh(Conv8(cat(x4, x7)))   8 ch = reflectance maps R_1..R_8 in [-1, 1]

The image is then enhanced iteratively with the first ``n`` maps (Eq. 2 of the paper,
``log I_i = log I_(i-1) - log L_i``). Three readings of ``L_i`` are implemented:

``bounded`` (``apply_maps``' default, used in training; the paper-literal per-pixel reading)
    ``L_i = 1 / (1 + R_i (1 - I_(i-1)))``, i.e. ``I_i = I_(i-1) + R_i I_(i-1) (1 - I_(i-1))``.
    With ``R_i`` in [-1, 1] every iterate stays in [0, 1] without clipping: no pixel saturates,
    the map is monotone in the input (it preserves the order of neighbouring pixels, hence corner
    responses keep their sign) and its gain is largest in the dark and vanishes towards white.
    This is why it was chosen over ``log``: clipping destroys gradients, which the tracker needs.
``illumination`` (pipeline default since weights v2; a documented reading, see below)
    The same bounded curve, but evaluated on the *illumination* image: the frame at the maps'
    resolution (area-downscaled by ``downscale``), i.e. ``Ib_i = Ib_(i-1) + R_i Ib_(i-1) (1 -
    Ib_(i-1))`` on the low-resolution frame ``Ib_0``, and the full-resolution frame is multiplied by
    the resulting gain ``G = (Ib_n + eps) / (Ib_0 + eps)`` (eps = 2/255), upsampled bilinearly:
    ``I_n = clip(I_0 G, 0, 1)``. This is Eq. 2 read as Retinex proper: ``L_i`` is an illumination,
    smooth in space (what L_isl asks of the maps), and dividing by it scales the reflectance
    (local contrast, corners) instead of re-shaping it. The per-pixel ``bounded`` reading compresses
    the contrast of bright regions (slope ``1 - R`` near white, five times over) and stretches
    the darkest grey levels (slope up to ``2^n``), so quantisation steps and noise in dark areas
    outrank real texture in bright ones; measured on a validation split of darkened kitchen frames
    (``docs/notes/enhance.md``) this reading gives 10-20 % more ground-truth-confirmed KLT tracks
    at the dark levels. At ``downscale = 1`` it is ``bounded`` up to eps near black. The
    paper-literal per-pixel reading stays available as ``update: bounded``. Training always uses ``bounded``; this
    reading applies the same learned curve to the illumination instead of to every pixel.

``log``
    ``L_i = exp(-R_i)``, i.e. ``I_i = clip(I_(i-1) * exp(R_i), 0, 1)``: a pure multiplicative
    Retinex gain per iteration (up to e per step); it can saturate, hence the clip.

Gain limit (``EnhanceConfig.max_gain``, default 3; a DEVIATION from the paper, 0 = off = the
paper): the enhanced frame is at most ``max_gain`` times the input (for ``illumination`` the
smooth gain is clamped before upsampling; per pixel otherwise). Like CLAHE's clip limit it stops
the net from lifting near-black, noise-dominated regions (shadowed cupboards, unlit bays) to the
exposure level E = 0.6 of well-lit ones: there the gain multiplies sensor noise and quantisation
steps into strong false corners that outrank real texture. Chosen on a validation split (kitchen
frames and photos the benchmark does not use), see ``docs/notes/enhance.md``.
Where it binds over a whole frame (very dark input) the result is a plain linear gain; the net
shapes the gain only where its curve stays below the limit (the benchmark shows both).

Weights are versioned: a file holds ``{"format": "uvle-net", "version": 1, "state_dict": ...,
"meta": {...}}`` (tensors and plain types only) and is read with ``torch.load(weights_only=True)``.
A bare state dict is accepted too.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from .uvle_onnx import shipped_weights_path  # noqa: F401  (re-exported: the weights' path needs no torch)

log = logging.getLogger(__name__)

WEIGHTS_FORMAT = "uvle-net"
WEIGHTS_VERSION = 1
MAX_ITERATIONS = 8
UPDATES = ("bounded", "log")  # per-pixel readings (apply_maps)
READINGS = ("illumination", "bounded", "log")  # inference readings (EnhanceConfig.update)
GAIN_EPS = 2.0 / 255.0


def apply_maps(image: torch.Tensor, maps: torch.Tensor, n: int, update: str = "bounded") -> torch.Tensor:
    """Apply the first ``n`` reflectance maps to ``image`` (the iterations of Eq. 2).

    Args:
        image: ``(B, 1, H, W)`` float in [0, 1].
        maps: ``(B, 8, H, W)`` float in [-1, 1] (same size as ``image``).
        n: number of iterations, 0..8 (0 returns the input).
        update: ``"bounded"`` or ``"log"`` (see the module docstring).

    Returns:
        ``(B, 1, H, W)`` float in [0, 1].
    """
    if not 0 <= n <= maps.shape[1]:
        raise ValueError(f"n must be in 0..{maps.shape[1]}, got {n}")
    if update not in UPDATES:
        raise ValueError(f"update must be one of {UPDATES}, got {update!r}")
    x = image
    for i in range(n):
        r = maps[:, i : i + 1]
        if update == "bounded":
            x = x + r * x * (1.0 - x)
        else:
            x = torch.clamp(x * torch.exp(r), 0.0, 1.0)
    return x


def apply_maps_illumination(image: torch.Tensor, small: torch.Tensor, maps_small: torch.Tensor, n: int,
                            max_gain: float = 0.0) -> torch.Tensor:
    """The ``illumination`` reading: bounded updates on the low-resolution frame, applied as a gain.

    Args:
        image: ``(B, 1, H, W)`` in [0, 1]. small: ``(B, 1, h, w)`` the frame at the maps' resolution
            (area-downscaled ``image``). maps_small: ``(B, >=n, h, w)`` maps in [-1, 1].
        n: iterations, 0..8.
        max_gain: if > 0, the gain is clamped to at most this (``EnhanceConfig.max_gain``, a
            documented deviation from the paper; 0 = the paper, no limit).

    Returns:
        ``(B, 1, H, W)`` in [0, 1]: ``clip(image * upsample((Ib_n + eps) / (Ib_0 + eps)))``.
    """
    ys = apply_maps(small, maps_small, n, "bounded")
    gain = (ys + GAIN_EPS) / (small + GAIN_EPS)
    if max_gain > 0:
        gain = torch.clamp(gain, max=max_gain)
    if gain.shape[-2:] != image.shape[-2:]:
        gain = F.interpolate(gain, size=image.shape[-2:], mode="bilinear", align_corners=False)
    return torch.clamp(image * gain, 0.0, 1.0)


def estimate_maps_fast(net: "UVLENet", image: torch.Tensor, downscale: int) -> torch.Tensor:
    """Reflectance maps estimated at ``1/downscale`` and upsampled (bilinear) to the image size.

    Args:
        image: ``(B, 1, H, W)`` in [0, 1]. downscale: integer factor >= 1 (1 = full resolution).

    Returns:
        ``(B, 8, H, W)`` maps in [-1, 1].
    """
    if downscale <= 1:
        return net.maps(image)
    h, w = image.shape[-2:]
    hs, ws = max(1, round(h / downscale)), max(1, round(w / downscale))
    small = F.interpolate(image, size=(hs, ws), mode="area")
    maps = net.maps(small)
    return F.interpolate(maps, size=(h, w), mode="bilinear", align_corners=False)


class UVLENet(nn.Module):
    """UVLE-Net (Table 1). ``maps()`` gives R_1..R_8, ``forward()`` the enhanced image."""

    def __init__(self, channels: int = 32, n_maps: int = MAX_ITERATIONS):
        super().__init__()
        c = channels
        conv = lambda cin, cout: nn.Conv2d(cin, cout, 3, stride=1, padding=1, bias=True)  # noqa: E731
        self.conv1 = conv(1, c)
        self.conv2 = conv(c, c)
        self.conv3 = conv(c, c)
        self.conv4 = conv(c, c)
        self.conv5 = conv(2 * c, c)
        self.conv6 = conv(2 * c, c)
        self.conv7 = conv(2 * c, c)
        self.conv8 = conv(2 * c, n_maps)
        self.n_maps = n_maps

    def maps(self, image: torch.Tensor) -> torch.Tensor:
        """Reflectance maps.

        Args:
            image: ``(B, 1, H, W)`` float in [0, 1], any H, W >= 1.

        Returns:
            ``(B, 8, H, W)`` float in [-1, 1] (Tanh).
        """
        x1 = F.relu(self.conv1(image))
        x2 = F.relu(self.conv2(x1))
        x3 = F.relu(self.conv3(x2))
        x4 = F.relu(self.conv4(x3))
        x5 = F.relu(self.conv5(torch.cat([x1, x4], 1)))
        x6 = F.relu(self.conv6(torch.cat([x2, x5], 1)))
        x7 = F.relu(self.conv7(torch.cat([x3, x6], 1)))
        return torch.tanh(self.conv8(torch.cat([x4, x7], 1)))

    def forward(self, image: torch.Tensor, n: int = 5, update: str = "bounded",
                downscale: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
        """Enhance grey images.

        Args:
            image: ``(B, 1, H, W)`` float32 in [0, 1] (grey; linear scaling of uint8 / 255).
            n: iterations (maps applied), 0..8; the paper uses 5.
            update: ``"bounded"`` (default here, stays in [0, 1]), ``"log"`` or ``"illumination"``
                (gain of the bounded curve on the frame at 1/downscale; see the module docstring).
            downscale: estimate the maps at ``1/downscale`` and upsample them bilinearly (fast
                path); the iterations always run at full resolution.

        Returns:
            ``(enhanced, maps)``: ``(B, 1, H, W)`` in [0, 1] and ``(B, 8, H, W)`` in [-1, 1].

        Example:
            >>> net = UVLENet().eval()
            >>> out, maps = net(torch.rand(2, 1, 64, 64))
            >>> out.shape, maps.shape
            (torch.Size([2, 1, 64, 64]), torch.Size([2, 8, 64, 64]))
        """
        if image.dim() != 4 or image.shape[1] != 1:
            raise ValueError(f"expected (B, 1, H, W), got {tuple(image.shape)}")
        if update == "illumination":
            small = image
            if downscale > 1:
                h, w = image.shape[-2:]
                small = F.interpolate(image, size=(max(1, round(h / downscale)), max(1, round(w / downscale))), mode="area")
            maps = self.maps(small)
            return apply_maps_illumination(image, small, maps, n), maps
        maps = estimate_maps_fast(self, image, downscale)
        return apply_maps(image, maps, n, update), maps


# ------------------------------------------------------------------------------------------------
# weights
# ------------------------------------------------------------------------------------------------


def save_weights(net: UVLENet, path: str | Path, meta: dict | None = None) -> Path:
    """Write versioned weights atomically (temp name, then rename), and their ONNX copy ``path.onnx``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    blob = {"format": WEIGHTS_FORMAT, "version": WEIGHTS_VERSION,
            "state_dict": {k: v.detach().cpu().clone() for k, v in net.state_dict().items()},
            "meta": dict(meta or {})}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    # the ONNX copy the torch-free CPU runtime uses (enhance.backend: auto/opencv), tied to these bytes
    from .uvle_onnx import write_sidecar

    write_sidecar({k: v.numpy() for k, v in blob["state_dict"].items()}, path)
    return path


def load_weights(path: str | Path | None = None, map_location: str = "cpu") -> tuple[UVLENet, dict]:
    """Load UVLE-Net weights (``None`` = the shipped weights); returns ``(net in eval mode, meta)``.

    Raises:
        InputError: missing file, not a torch file, wrong format/version or mismatching tensors.
    """
    from ..errors import InputError

    path = shipped_weights_path() if path is None else Path(path)
    if not path.is_file():
        raise InputError(path, "UVLE-Net weights not found")
    try:
        blob = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # unpickling refused or not a torch file
        raise InputError(path, f"not a loadable weights file ({type(e).__name__}: {e})") from None
    meta: dict = {}
    if isinstance(blob, dict) and "state_dict" in blob:
        if blob.get("format") != WEIGHTS_FORMAT:
            raise InputError(path, f"not UVLE-Net weights (format {blob.get('format')!r})")
        if int(blob.get("version", -1)) > WEIGHTS_VERSION:
            raise InputError(path, f"weights version {blob.get('version')} is newer than this code ({WEIGHTS_VERSION})")
        sd, meta = blob["state_dict"], dict(blob.get("meta") or {})
    elif isinstance(blob, dict) and "model" in blob and "optim" in blob:  # a training checkpoint
        sd = blob["model"]
    elif isinstance(blob, dict):
        sd = blob
    else:
        raise InputError(path, "not a state dict")
    net = UVLENet()
    try:
        net.load_state_dict(sd)
    except RuntimeError as e:
        raise InputError(path, f"tensors do not match UVLE-Net: {str(e).splitlines()[0]}") from None
    return net.eval(), meta
