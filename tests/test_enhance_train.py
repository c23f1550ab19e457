"""UVLE-Net losses (Eqs. 3-6), the VGG-16 loader and training (seeded crops, checkpoints, resume)."""

import numpy as np
import pytest
import torch

from lowlight_mapper.enhance.losses import (StructureFeatures, UVLELoss, VGG16Features, exposure_control_loss,
                                            illumination_smoothness_loss, information_difference_loss)
from lowlight_mapper.enhance.train import TrainConfig, train
from lowlight_mapper.enhance.uvle import load_weights
from lowlight_mapper.errors import InputError


def test_exposure_control_loss_values():
    x = torch.full((2, 1, 32, 32), 0.2)
    assert exposure_control_loss(x, 0.6).item() == pytest.approx(0.4, abs=1e-6)
    # half the 16x16 patches at 0.6, half at 1.0 -> mean |Y - E| = 0.2
    y = torch.full((1, 1, 32, 32), 0.6)
    y[..., :, 16:] = 1.0
    assert exposure_control_loss(y, 0.6).item() == pytest.approx(0.2, abs=1e-6)


def test_illumination_smoothness_loss_values():
    assert illumination_smoothness_loss(torch.ones(1, 5, 8, 8)).item() == 0.0
    ramp = torch.arange(8.0).view(1, 1, 1, 8).expand(1, 2, 8, 8) * 0.1  # d_x = 0.1, d_y = 0
    assert illumination_smoothness_loss(ramp).item() == pytest.approx(0.01, rel=1e-5)
    assert illumination_smoothness_loss(torch.zeros(1, 0, 8, 8)).item() == 0.0


def test_structure_features_ignore_gain_but_see_blur():
    torch.manual_seed(0)
    v = StructureFeatures()
    base = 0.2 + 0.1 * torch.rand(1, 1, 64, 64)
    gained = base * 2.0
    blurred = torch.nn.functional.avg_pool2d(base, 5, 1, 2, count_include_pad=False)
    l_gain = information_difference_loss(v, gained, base).item()
    l_blur = information_difference_loss(v, blurred, base).item()
    assert l_gain < 0.05 * l_blur


def _fake_vgg_state(tmp_path):
    net = VGG16Features()
    sd = {f"features.{k}": torch.randn_like(t) * 0.01 for k, t in net.features.state_dict().items()}
    sd["classifier.0.weight"] = torch.zeros(2, 2)  # ignored
    p = tmp_path / "vgg16.pth"
    torch.save(sd, p)
    return p, sd


def test_vgg16_loads_torchvision_keys(tmp_path):
    p, sd = _fake_vgg_state(tmp_path)
    v = VGG16Features.from_file(p)
    assert torch.equal(v.features[0].weight, sd["features.0.weight"])
    assert torch.equal(v.features[14].bias, sd["features.14.bias"])
    out = v(torch.rand(1, 1, 32, 32))[0]
    assert out.shape == (1, 256, 8, 8)
    bad = tmp_path / "bad.pth"
    torch.save({"features.0.weight": torch.zeros(3)}, bad)
    with pytest.raises(InputError):
        VGG16Features.from_file(bad)


def test_total_loss_weights():
    crit = UVLELoss()
    x = torch.full((1, 1, 32, 32), 0.1)
    y = torch.full((1, 1, 32, 32), 0.3)
    total, parts = crit(y, x, torch.zeros(1, 5, 32, 32))
    assert parts["ecl"] == pytest.approx(0.3, abs=1e-6) and parts["isl"] == 0.0
    assert total.item() == pytest.approx(0.01 * parts["idl"] + 50 * 0.3, rel=1e-5)


@pytest.fixture()
def photo_dir(tmp_path):
    import cv2

    rng = np.random.default_rng(0)
    d = tmp_path / "photos"
    d.mkdir()
    for i in range(3):
        img = (rng.random((80, 80)) * 60 + 10 * i).astype(np.uint8)
        cv2.imwrite(str(d / f"{i}.png"), cv2.GaussianBlur(img, (5, 5), 1.0))
    return d


def test_training_lowers_exposure_loss_and_resume_is_exact(photo_dir, tmp_path):
    cfg = TrainConfig(steps=30, crop=32, batch=2, seed=3, checkpoint_every=0, fast_fraction=0.5, fast_crop_factor=2)
    seen = []
    meta = train(cfg, photo_dir, tmp_path / "a.pt", on_step=lambda s, p: seen.append(p["ecl"]))
    assert meta["steps"] == 30 and (tmp_path / "a.pt").is_file() and (tmp_path / "a.pt.ckpt").is_file()
    from lowlight_mapper.enhance.uvle_onnx import sidecar_for

    assert sidecar_for(tmp_path / "a.pt") == tmp_path / "a.onnx"  # the trained weights run without torch too
    assert np.mean(seen[-5:]) < 0.6 * np.mean(seen[:5])  # dark photos get brighter towards E = 0.6

    # 4 steps straight == 2 steps + resume to 4
    c4 = TrainConfig(steps=4, crop=32, batch=2, seed=5, checkpoint_every=0)
    train(c4, photo_dir, tmp_path / "s.pt")
    c2 = TrainConfig(steps=2, crop=32, batch=2, seed=5, checkpoint_every=0)
    train(c2, photo_dir, tmp_path / "r.pt")
    train(c4, photo_dir, tmp_path / "r.pt", resume=tmp_path / "r.pt.ckpt")
    a, _ = load_weights(tmp_path / "s.pt")
    b, _ = load_weights(tmp_path / "r.pt")
    for k, v in a.state_dict().items():
        assert torch.allclose(v, b.state_dict()[k], atol=1e-6), k


def test_training_errors(tmp_path):
    with pytest.raises(InputError):
        train(TrainConfig(steps=1), tmp_path / "nope", tmp_path / "w.pt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError):
        train(TrainConfig(steps=1), tmp_path / "empty", tmp_path / "w.pt")
    with pytest.raises(ValueError):
        TrainConfig(iterations=9).validate()
