"""The ``illumination`` reading of Eq. 2 and the gain limit (``max_gain``) of the UVLE-Net enhancer."""

import numpy as np
import pytest
import torch

from lowlight_mapper.enhance.api import UVLEEnhancer, get_enhancer
from lowlight_mapper.enhance.config import EnhanceConfig
from lowlight_mapper.enhance.uvle import GAIN_EPS, UVLENet, apply_maps_illumination
from lowlight_mapper.errors import ConfigError


def constant_net(r: float) -> UVLENet:
    """A UVLE-Net whose eight maps are the constant ``r`` everywhere (Conv8 weights 0, bias atanh r)."""
    net = UVLENet()
    with torch.no_grad():
        net.conv8.weight.zero_()
        net.conv8.bias.fill_(float(np.arctanh(r)))
    return net.eval()


def scene(bright: float = 0.6, contrast: float = 0.3) -> np.ndarray:
    """Left half dark (mean 0.05), right half ``bright``, both with a 2 px checkerboard of +-``contrast``."""
    yy, xx = np.mgrid[0:96, 0:128]
    checker = ((yy // 2 + xx // 2) % 2).astype(np.float32) * 2 - 1  # +-1
    base = np.where(xx < 64, 0.05, bright).astype(np.float32)
    return np.clip(base * (1 + contrast * checker), 0, 1)


def michelson(x: np.ndarray) -> float:
    return float((x.max() - x.min()) / (x.max() + x.min()))


def enhancer(net, **kw):
    return UVLEEnhancer(EnhanceConfig(device="cpu", denoise="none", **kw), net=net)  # the net alone, no pre-filter


def test_illumination_reading_keeps_local_contrast_bounded_crushes_it():
    img = scene(bright=0.3, contrast=0.1)
    g8 = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    net = constant_net(0.5)
    ill = enhancer(net, update="illumination", max_gain=0, downscale=8).enhance_f32(g8)
    per_px = enhancer(net, update="bounded", max_gain=0, downscale=8).enhance_f32(g8)
    x = g8.astype(np.float32) / 255
    bright_in, bright_ill, bright_px = (a[16:80, 72:120] for a in (x, ill, per_px))
    # the gain is constant over a 8x8 cell of the checkerboard: contrast kept exactly (no clipping here)
    assert bright_ill.max() < 1.0
    assert michelson(bright_ill) == pytest.approx(michelson(bright_in), rel=0.02)
    # per pixel, five bounded steps with R = 0.5 compress the highlights' contrast by far more than half
    assert michelson(bright_px) < 0.5 * michelson(bright_in)
    # both brighten the dark half a lot
    assert ill[16:80, 8:56].mean() > 4 * x[16:80, 8:56].mean()
    assert per_px[16:80, 8:56].mean() > 4 * x[16:80, 8:56].mean()


def test_max_gain_limits_output_and_zero_is_the_paper():
    img = scene()
    g8 = np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)
    x = g8.astype(np.float32) / 255
    net = constant_net(0.9)
    for update in ("illumination", "bounded", "log"):
        free = enhancer(net, update=update, max_gain=0).enhance_f32(g8)
        capped = enhancer(net, update=update, max_gain=3.0).enhance_f32(g8)
        gain_free = (free + GAIN_EPS) / (x + GAIN_EPS)
        gain_cap = (capped + GAIN_EPS) / (x + GAIN_EPS)
        assert gain_free.max() > 5.0, update  # the dark half is lifted far more than 3x without the limit
        assert gain_cap.max() <= 3.0 + 1e-3, update
        assert np.all(capped <= free + 1e-6), update
        # where the limit does not bind (away from the dark half: the smooth gain is interpolated), nothing changes
        loose = gain_free < 2.5
        loose[:, :80] = False
        assert loose.any()
        np.testing.assert_allclose(capped[loose], free[loose], atol=2e-3)


def test_torch_and_cpu_paths_agree():
    torch.manual_seed(0)
    net = UVLENet().eval()
    rng = np.random.default_rng(0)
    g8 = np.clip(rng.normal(25, 8, (120, 160)), 0, 255).astype(np.uint8)
    cpu = enhancer(net, update="illumination", max_gain=4.0, downscale=8).enhance_f32(g8)
    x = torch.from_numpy(g8.astype(np.float32) / 255)[None, None]
    small = torch.nn.functional.interpolate(x, size=(15, 20), mode="area")
    with torch.no_grad():
        ref = apply_maps_illumination(x, small, net.maps(small), 5, max_gain=4.0)[0, 0].numpy()
    np.testing.assert_allclose(cpu, ref, atol=1e-5)
    with torch.no_grad():
        fwd, _ = net(x, 5, "illumination", downscale=8)
        ref0 = apply_maps_illumination(x, small, net.maps(small), 5)[0, 0].numpy()
    np.testing.assert_allclose(fwd[0, 0].numpy(), ref0, atol=1e-6)


def test_config_rejects_bad_gain_and_reading():
    with pytest.raises(ConfigError):
        get_enhancer(EnhanceConfig(max_gain=0.5))
    with pytest.raises(ConfigError):
        get_enhancer(EnhanceConfig(update="gamma"))
    assert EnhanceConfig().update == "illumination" and EnhanceConfig().max_gain == 3.0


def test_auto_downscale_keeps_the_maps_in_the_training_regime():
    from lowlight_mapper.enhance.api import auto_downscale
    from lowlight_mapper.enhance.config import EnhanceConfig

    assert EnhanceConfig().downscale == 0  # auto by default
    assert [auto_downscale(h) for h in (60, 120, 240, 480, 720, 1080)] == [2, 4, 8, 16, 16, 16]
    for h in range(30, 2000, 7):
        f = auto_downscale(h)
        assert h // f >= 30 and (f == 16 or h // (2 * f) < 30)
    with pytest.raises(ValueError):
        EnhanceConfig(downscale=-1).validate()
