"""Published peer networks, written here so that the authors' released weights load.

* :class:`ZeroDCE` (Guo et al., CVPR 2020): RGB in, 7 conv layers 3x3x32 with symmetric skip
  concatenations (conv5 on cat(x3, x4), conv6 on cat(x2, x5), conv7 on cat(x1, x6)), 24-channel
  Tanh output = 8 RGB curve maps, each iteration ``x = x + r (x^2 - x)``.
* :class:`ZeroDCEPP` (Li et al., TPAMI 2021): the same topology with depthwise-separable convs,
  one 3-channel Tanh map estimated on an image downscaled by ``scale_factor`` (authors' test
  script: 12 for full-size photos; 1 = full resolution), upsampled and reused for 8 iterations.

Both take ``(B, 3, H, W)`` RGB in [0, 1] and return the enhanced RGB. Grey frames are fed as
three equal channels and the grey of the output is used. Weight files: state dicts with the
authors' key names (``e_conv1.weight`` ... / ``e_conv1.depth_conv.weight`` ...), read with
``weights_only=True``. Bench/peer use only.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

ZERO_DCE_FILE = "zero_dce_epoch99.pth"
ZERO_DCE_PP_FILE = "zero_dce_pp_epoch99.pth"


def _curves(x: torch.Tensor, r: torch.Tensor, n: int) -> torch.Tensor:
    for i in range(n):
        ri = r[:, 3 * i : 3 * i + 3] if r.shape[1] > 3 else r
        x = x + ri * (x * x - x)
    return x


class ZeroDCE(nn.Module):
    def __init__(self, c: int = 32):
        super().__init__()
        conv = lambda cin, cout: nn.Conv2d(cin, cout, 3, 1, 1, bias=True)  # noqa: E731
        self.e_conv1 = conv(3, c)
        self.e_conv2 = conv(c, c)
        self.e_conv3 = conv(c, c)
        self.e_conv4 = conv(c, c)
        self.e_conv5 = conv(2 * c, c)
        self.e_conv6 = conv(2 * c, c)
        self.e_conv7 = conv(2 * c, 24)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` in [0, 1] -> enhanced ``(B, 3, H, W)``."""
        x1 = F.relu(self.e_conv1(x))
        x2 = F.relu(self.e_conv2(x1))
        x3 = F.relu(self.e_conv3(x2))
        x4 = F.relu(self.e_conv4(x3))
        x5 = F.relu(self.e_conv5(torch.cat([x3, x4], 1)))
        x6 = F.relu(self.e_conv6(torch.cat([x2, x5], 1)))
        r = torch.tanh(self.e_conv7(torch.cat([x1, x6], 1)))
        return _curves(x, r, 8)


class _DSConv(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.depth_conv = nn.Conv2d(cin, cin, 3, 1, 1, groups=cin, bias=True)
        self.point_conv = nn.Conv2d(cin, cout, 1, 1, 0, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.point_conv(self.depth_conv(x))


class ZeroDCEPP(nn.Module):
    def __init__(self, scale_factor: int = 1, c: int = 32):
        super().__init__()
        self.scale_factor = scale_factor
        self.e_conv1 = _DSConv(3, c)
        self.e_conv2 = _DSConv(c, c)
        self.e_conv3 = _DSConv(c, c)
        self.e_conv4 = _DSConv(c, c)
        self.e_conv5 = _DSConv(2 * c, c)
        self.e_conv6 = _DSConv(2 * c, c)
        self.e_conv7 = _DSConv(2 * c, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` in [0, 1] -> enhanced ``(B, 3, H, W)``."""
        xd = x if self.scale_factor == 1 else F.interpolate(x, scale_factor=1.0 / self.scale_factor, mode="bilinear")
        x1 = F.relu(self.e_conv1(xd))
        x2 = F.relu(self.e_conv2(x1))
        x3 = F.relu(self.e_conv3(x2))
        x4 = F.relu(self.e_conv4(x3))
        x5 = F.relu(self.e_conv5(torch.cat([x3, x4], 1)))
        x6 = F.relu(self.e_conv6(torch.cat([x2, x5], 1)))
        r = torch.tanh(self.e_conv7(torch.cat([x1, x6], 1)))
        if self.scale_factor != 1:
            r = F.interpolate(r, size=x.shape[-2:], mode="bilinear", align_corners=False)
        return _curves(x, r, 8)


def peer_weights_dir(data_dir: str | Path | None = None) -> Path | None:
    """``DATA/peer_weights`` of the shared data, or None when absent."""
    from ..data import shared_data_dir

    d = shared_data_dir(data_dir)
    if d is None or not (d / "peer_weights").is_dir():
        return None
    return d / "peer_weights"


def load_peer(name: str, path: str | Path | None = None, scale_factor: int = 1) -> nn.Module:
    """``"zero-dce"`` or ``"zero-dce-pp"`` with the published weights (``path`` or the shared data)."""
    from ..errors import InputError

    if name not in ("zero-dce", "zero-dce-pp"):
        raise ValueError(f"unknown peer {name!r}")
    if path is None:
        d = peer_weights_dir()
        if d is None:
            raise InputError("peer_weights", f"{name}: published weights not found (shared data absent); pass a path")
        path = d / (ZERO_DCE_FILE if name == "zero-dce" else ZERO_DCE_PP_FILE)
    path = Path(path)
    if not path.is_file():
        raise InputError(path, f"{name} weights not found")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise InputError(path, f"not a loadable state dict ({type(e).__name__})") from None
    sd = {k.removeprefix("module."): v for k, v in sd.items()}
    net = ZeroDCE() if name == "zero-dce" else ZeroDCEPP(scale_factor)
    try:
        net.load_state_dict(sd)
    except RuntimeError as e:
        raise InputError(path, f"does not match {name}: {str(e).splitlines()[0]}") from None
    return net.eval()
