"""UVLE-Net: Table-1 structure, the Eq. 2 updates, the fast path and versioned weights."""

import numpy as np
import pytest
import torch

from lowlight_mapper.enhance.uvle import (UVLENet, apply_maps, estimate_maps_fast, load_weights, save_weights,
                                          shipped_weights_path)
from lowlight_mapper.errors import InputError


def test_table1_structure():
    net = UVLENet()
    convs = [net.conv1, net.conv2, net.conv3, net.conv4, net.conv5, net.conv6, net.conv7, net.conv8]
    assert [c.in_channels for c in convs] == [1, 32, 32, 32, 64, 64, 64, 64]
    assert [c.out_channels for c in convs] == [32] * 7 + [8]
    assert all(c.kernel_size == (3, 3) and c.stride == (1, 1) and c.padding == (1, 1) for c in convs)


def test_forward_shapes_and_ranges():
    torch.manual_seed(0)
    net = UVLENet().eval()
    x = torch.rand(2, 1, 37, 53)
    y, maps = net(x)
    assert y.shape == x.shape and maps.shape == (2, 8, 37, 53)
    assert maps.abs().max() <= 1.0
    assert 0.0 <= y.min() and y.max() <= 1.0
    with pytest.raises(ValueError):
        net(torch.rand(1, 3, 8, 8))


def test_bounded_update_stays_in_range_and_is_monotone():
    x = torch.linspace(0, 1, 101).view(1, 1, 1, 101)
    for r in (-1.0, 1.0):
        y = apply_maps(x, torch.full((1, 8, 1, 101), r), 8, "bounded")
        assert y.min() >= 0.0 and y.max() <= 1.0
        assert torch.all(y[..., 1:] >= y[..., :-1])  # order of pixels preserved
    # one step with R = 1: x + x(1 - x)
    y1 = apply_maps(x, torch.ones(1, 8, 1, 101), 1)
    assert torch.allclose(y1, x + x * (1 - x))
    # n = 0 is the identity
    assert torch.equal(apply_maps(x, torch.ones(1, 8, 1, 101), 0), x)


def test_log_update_is_multiplicative_and_clipped():
    x = torch.full((1, 1, 2, 2), 0.1)
    y = apply_maps(x, torch.full((1, 8, 2, 2), 0.5), 2, "log")
    assert torch.allclose(y, torch.full_like(x, 0.1 * np.exp(1.0)), atol=1e-6)
    assert apply_maps(torch.full((1, 1, 1, 1), 0.9), torch.ones(1, 8, 1, 1), 3, "log").item() == 1.0
    with pytest.raises(ValueError):
        apply_maps(x, torch.zeros(1, 8, 2, 2), 9)
    with pytest.raises(ValueError):
        apply_maps(x, torch.zeros(1, 8, 2, 2), 1, "linear")


def test_gradcheck_tiny():
    torch.manual_seed(0)
    net = UVLENet(channels=4).double()
    x = torch.rand(1, 1, 5, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: net(t, n=3)[0], (x,), eps=1e-6, atol=1e-5)


def test_fast_path_upsamples_maps():
    torch.manual_seed(0)
    net = UVLENet().eval()
    x = torch.rand(1, 1, 48, 64)
    with torch.no_grad():
        m = estimate_maps_fast(net, x, 8)
    assert m.shape == (1, 8, 48, 64)
    # the full-res path is the same function with downscale 1
    with torch.no_grad():
        assert torch.allclose(estimate_maps_fast(net, x, 1), net.maps(x))


def test_weights_round_trip_and_errors(tmp_path):
    torch.manual_seed(1)
    net = UVLENet()
    p = save_weights(net, tmp_path / "w.pt", {"steps": 3})
    net2, meta = load_weights(p)
    assert meta["steps"] == 3
    for k, v in net.state_dict().items():
        assert torch.equal(v, net2.state_dict()[k])
    (tmp_path / "bad.pt").write_bytes(b"not a torch file")
    with pytest.raises(InputError):
        load_weights(tmp_path / "bad.pt")
    with pytest.raises(InputError):
        load_weights(tmp_path / "missing.pt")
    torch.save({"format": "something-else", "version": 1, "state_dict": {}}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="not UVLE-Net"):
        load_weights(tmp_path / "other.pt")
    torch.save({"conv1.weight": torch.zeros(1)}, tmp_path / "wrong.pt")
    with pytest.raises(InputError, match="do not match"):
        load_weights(tmp_path / "wrong.pt")


def test_shipped_weights_brighten_a_dark_frame():
    assert shipped_weights_path().is_file()
    net, meta = load_weights()
    rng = np.random.default_rng(0)
    # a dark textured frame: mean ~ 15/255 with structure
    yy, xx = np.mgrid[0:120, 0:160]
    img = 0.06 + 0.03 * np.sin(xx / 5.0) * np.cos(yy / 7.0) + rng.normal(0, 0.004, xx.shape)
    x = torch.from_numpy(np.clip(img, 0, 1).astype(np.float32))[None, None]
    with torch.no_grad():
        y, _ = net(x, n=5)
    assert float(y.mean()) > 3.0 * float(x.mean())
    assert float(y.mean()) < 0.85
    # monotone in brightness where the maps are smooth: the order of the 5/95 % quantiles is kept
    assert np.quantile(y.numpy(), 0.95) > np.quantile(y.numpy(), 0.05)
