"""The unsupervised losses of UVLE-Net (Eqs. 3-6 of the paper).

Total loss (Eq. 6): ``L = w_a L_idl + w_b L_ecl + w_c L_isl`` with the paper's weights
``(0.01, 50, 100)``.

``L_ecl`` (Eq. 4, exposure control)
    Mean absolute distance of the mean of every non-overlapping 16x16 patch of the enhanced image
    to the well-exposedness level ``E = 0.6``.
``L_isl`` (Eq. 5, illumination smoothness)
    ``1/N sum_i mean((|d_x R_i| + |d_y R_i|)^2)`` over the ``N`` maps that are applied.
``L_idl`` (Eq. 3, information difference)
    ``||V(I_n) - V(I_0)||^2`` (mean over feature elements) with ``V`` a feature extractor. The
    paper uses VGG-16 ImageNet features. Those weights cannot be downloaded here, so two ``V`` are
    offered:

    * :class:`VGG16Features`: the VGG-16 ``features`` stack up to relu3_3, built here, loading a
      user-given torchvision VGG-16 state dict (``weights_only=True``).
    * :class:`StructureFeatures` (built in, needs no weights): a fixed multi-scale bank of
      derivative filters (Sobel x, Sobel y, Laplacian at 1, 1/2, 1/4 resolution) applied to the
      image *divided by its local mean*. It is not VGG and learns nothing; it measures local
      structure (relative contrast, edges, corners) independent of a global gain. The purpose the
      paper gives VGG in Eq. 3 is to keep the information that feature extraction needs while the
      image is brightened; early VGG layers are themselves mostly oriented edge and blob filters.
      A pure gain (what a good enhancer applies locally) leaves these normalised responses
      unchanged, while contrast compression, clipping, halos and flattened texture change them,
      so the loss penalises exactly the distortions that cost corners and tracks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

#: paper weights (Eq. 6): information difference, exposure control, illumination smoothness
PAPER_WEIGHTS = (0.01, 50.0, 100.0)


def exposure_control_loss(image: torch.Tensor, level: float = 0.6, patch: int = 16) -> torch.Tensor:
    """Eq. 4. ``image`` (B, 1, H, W) in [0, 1]; patches that do not fit at the border are dropped."""
    y = F.avg_pool2d(image, patch, stride=patch)
    return (y - level).abs().mean()


def illumination_smoothness_loss(maps: torch.Tensor) -> torch.Tensor:
    """Eq. 5 on the applied maps ``(B, N, H, W)``; 0 for N = 0."""
    if maps.shape[1] == 0:
        return maps.sum() * 0.0
    dx = (maps[..., :-1, 1:] - maps[..., :-1, :-1]).abs()
    dy = (maps[..., 1:, :-1] - maps[..., :-1, :-1]).abs()
    return ((dx + dy) ** 2).mean(dim=(0, 2, 3)).mean()


class StructureFeatures(nn.Module):
    """Built-in ``V`` for Eq. 3: fixed derivative filters on locally mean-normalised images.

    ``forward(image (B, 1, H, W) in [0, 1]) -> list of (B, 3, h, w)`` feature maps (one per
    scale). ``local_norm=False`` drops the division by the local mean (responses ``scale * r / eps``,
    absolute like VGG's, so a gain scales them and amplified noise shows). Responses are scaled by ``scale`` (default 100) so that their squared differences have
    a magnitude comparable to VGG relu3_3 feature differences, for which the paper's weight 0.01
    was chosen.
    """

    def __init__(self, scales: tuple[int, ...] = (1, 2, 4), window: int = 7, eps: float = 0.01, scale: float = 100.0,
                 local_norm: bool = True):
        super().__init__()
        self.local_norm = local_norm
        sx = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8.0
        lap = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]]) / 4.0
        bank = torch.stack([sx, sx.t(), lap])[:, None]  # (3, 1, 3, 3)
        self.register_buffer("bank", bank, persistent=False)
        self.scales = tuple(scales)
        self.window = window
        self.eps = eps
        self.scale = scale

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        out = []
        for s in self.scales:
            x = F.avg_pool2d(image, s) if s > 1 else image
            r = F.conv2d(F.pad(x, [1, 1, 1, 1], mode="replicate"), self.bank)
            if not self.local_norm:  # absolute responses (like VGG's: a gain scales them)
                out.append(self.scale * r / self.eps)
                continue
            mu = F.avg_pool2d(F.pad(x, [self.window // 2] * 4, mode="replicate"), self.window, stride=1)
            out.append(self.scale * r / (mu + self.eps))
        return out


_VGG16_CFG = [64, 64, "M", 128, 128, "M", 256, 256, 256]  # up to relu3_3 (torchvision features[:16])


class VGG16Features(nn.Module):
    """VGG-16 ``features`` up to relu3_3, same layer indices as torchvision (so its keys load).

    ``forward(image (B, 1, H, W) in [0, 1]) -> [relu3_3 (B, 256, H/4, W/4)]``; the grey image is
    replicated to RGB and normalised with the ImageNet mean/std.
    """

    def __init__(self):
        super().__init__()
        layers: list[nn.Module] = []
        cin = 3
        for v in _VGG16_CFG:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(cin, v, 3, padding=1), nn.ReLU(inplace=False)]
                cin = v
        self.features = nn.Sequential(*layers)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)
        for p in self.parameters():
            p.requires_grad_(False)

    @classmethod
    def from_file(cls, path: str | Path) -> "VGG16Features":
        """Load a torchvision VGG-16 state dict (keys ``features.N.weight``; classifier ignored)."""
        from ..errors import InputError

        path = Path(path)
        if not path.is_file():
            raise InputError(path, "VGG-16 weights not found")
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:
            raise InputError(path, f"not a loadable state dict ({type(e).__name__})") from None
        if isinstance(sd, dict) and "state_dict" in sd:
            sd = sd["state_dict"]
        net = cls()
        want = net.features.state_dict().keys()
        sub = {}
        for k in want:
            for cand in (f"features.{k}", k, f"module.features.{k}"):
                if cand in sd:
                    sub[k] = sd[cand]
                    break
        missing = [k for k in want if k not in sub]
        if missing:
            raise InputError(path, f"not a torchvision VGG-16 state dict (missing features.{missing[0]})")
        try:
            net.features.load_state_dict(sub)
        except RuntimeError as e:
            raise InputError(path, f"tensor shapes do not match VGG-16: {str(e).splitlines()[0]}") from None
        return net.eval()

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        x = (image.expand(-1, 3, -1, -1) - self.mean) / self.std
        return [self.features(x)]


def information_difference_loss(v: nn.Module, enhanced: torch.Tensor, original: torch.Tensor) -> torch.Tensor:
    """Eq. 3: mean squared difference of ``v`` features of the enhanced and the original image."""
    fe = v(enhanced)
    with torch.no_grad():
        fo = v(original)
    return sum(F.mse_loss(a, b) for a, b in zip(fe, fo)) / len(fe)


@dataclass(frozen=True)
class LossWeights:
    """Eq. 6 weights; a weight of 0 removes that loss (ablations)."""

    idl: float = PAPER_WEIGHTS[0]
    ecl: float = PAPER_WEIGHTS[1]
    isl: float = PAPER_WEIGHTS[2]


class UVLELoss(nn.Module):
    """Eq. 6. ``forward(enhanced, original, applied_maps) -> (total, parts dict of floats)``."""

    def __init__(self, weights: LossWeights = LossWeights(), level: float = 0.6, patch: int = 16,
                 content: nn.Module | None = None):
        super().__init__()
        self.w = weights
        self.level = level
        self.patch = patch
        self.content = content if content is not None else StructureFeatures()

    def forward(self, enhanced: torch.Tensor, original: torch.Tensor, maps: torch.Tensor):
        zero = enhanced.sum() * 0.0
        idl = information_difference_loss(self.content, enhanced, original) if self.w.idl else zero
        ecl = exposure_control_loss(enhanced, self.level, self.patch) if self.w.ecl else zero
        isl = illumination_smoothness_loss(maps) if self.w.isl else zero
        total = self.w.idl * idl + self.w.ecl * ecl + self.w.isl * isl
        return total, {"idl": float(idl.detach()), "ecl": float(ecl.detach()), "isl": float(isl.detach()),
                       "total": float(total.detach())}
