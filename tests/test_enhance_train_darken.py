"""Training on crops darkened with the project's camera model (weights v3): the crops, the content target."""

import numpy as np
import pytest
import torch

from lowlight_mapper.enhance.losses import StructureFeatures, information_difference_loss
from lowlight_mapper.enhance.train import TrainConfig, darken_crop, sample_batch, train
from lowlight_mapper.enhance.uvle import load_weights
from lowlight_mapper.synth.darken import DarkenParams, encode, falloff_map, linearise


def _images(n=4, side=96, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        im = (rng.random((side, side)) * 200 + 30).astype(np.uint8)
        out.append(cv2.GaussianBlur(im, (7, 7), 2.0))
    return out


def test_darkened_crops_levels_share_and_determinism():
    ims = _images()
    x, ref, exp = sample_batch(ims, np.random.default_rng([1, 2]), 32, 64, darken=0.5,
                               darken_exposure=(0.01, 0.1), return_info=True)
    exp = np.array(exp)
    dark = exp < 1.0
    assert 20 <= dark.sum() <= 44  # binomial(64, 0.5): outside this range p < 1e-3
    assert np.all((exp[dark] >= 0.01) & (exp[dark] <= 0.1))
    # plain crops are their own target; darkened ones are much darker than plain ones
    assert np.array_equal(x[~dark], ref[~dark])
    assert x[dark].mean() < 0.5 * x[~dark].mean()
    # the clean target has the input's brightness but not its noise
    assert abs(float(x[dark].mean() - ref[dark].mean())) < 0.01
    assert np.abs(x[dark] - ref[dark]).mean() > 0.002
    # seeded: same generator state -> the same batch
    x2, ref2 = sample_batch(ims, np.random.default_rng([1, 2]), 32, 64, darken=0.5, darken_exposure=(0.01, 0.1))
    assert np.array_equal(x, x2) and np.array_equal(ref, ref2)
    # content_target="input": the noisy crop is its own target
    xi, refi = sample_batch(ims, np.random.default_rng([1, 2]), 32, 64, darken=0.5, darken_exposure=(0.01, 0.1),
                            content_target="input")
    assert np.array_equal(xi, x) and np.array_equal(xi, refi)
    # darken = 0 keeps the old behaviour: one array, the same crops as before
    plain = sample_batch(ims, np.random.default_rng([1, 2]), 32, 8)
    assert isinstance(plain, np.ndarray) and plain.shape == (8, 1, 32, 32)


def test_darken_crop_is_the_camera_model_cut_at_the_window():
    p = DarkenParams()
    im = np.full((60, 80), 180, np.uint8)
    crop = im[10:42, 40:72]
    noisy, clean = darken_crop(crop, 0.05, np.random.default_rng(0), im.shape, (10, 40))
    fall = falloff_map(60, 80, p)[10:42, 40:72]
    assert np.array_equal(clean, encode(linearise(crop, p) * fall * np.float32(0.05), p))
    # Poisson-Gaussian noise around the clean value, in the linear domain: Var = a E + b
    lin_n = linearise(noisy, p).astype(np.float64)
    lin_c = (linearise(crop, p) * fall * 0.05).astype(np.float64)
    var = np.var(lin_n - lin_c)
    expect = p.noise_a * lin_c.mean() + p.noise_b
    assert 0.5 * expect < var < 2.0 * expect  # 8-bit quantisation adds a little
    assert abs(lin_n.mean() - lin_c.mean()) < 0.1 * lin_c.mean()


def test_clean_target_charges_amplified_noise_the_input_target_does_not():
    """The design choice of v3: against the noisy input a gain is free; against the clean crop it is not."""
    v = StructureFeatures()
    ims = _images(2, seed=3)
    x, ref, exp = sample_batch(ims, np.random.default_rng(7), 48, 8, darken=1.0, darken_exposure=(0.02, 0.02),
                               return_info=True)
    x, ref = torch.from_numpy(x), torch.from_numpy(ref)
    losses_clean, losses_input = [], []
    for g in (1.0, 3.0, 9.0):
        losses_clean.append(information_difference_loss(v, (g * x).clamp(0, 1), ref).item())
        losses_input.append(information_difference_loss(v, (g * x).clamp(0, 1), x).item())
    # the clean target charges the noise at every gain, and more the more it is amplified
    assert losses_clean[0] > 10 * max(losses_input[0], 1e-6)
    assert losses_clean[2] > losses_clean[1] > losses_clean[0]
    # the same gains on the noise-free crop cost far less against the same clean target
    free = information_difference_loss(v, (9.0 * ref).clamp(0, 1), ref).item()
    assert losses_clean[2] > 3 * free


def test_training_with_darkened_crops_resumes_exactly(tmp_path):
    import cv2

    d = tmp_path / "photos"
    d.mkdir()
    for i, im in enumerate(_images(3, 80)):
        cv2.imwrite(str(d / f"{i}.png"), im)
    kw = dict(crop=32, batch=2, seed=5, checkpoint_every=0, darken=0.5)
    meta = train(TrainConfig(steps=4, **kw), d, tmp_path / "s.pt")
    assert meta["darken"] == 0.5 and meta["content_target"] == "clean"
    train(TrainConfig(steps=2, **kw), d, tmp_path / "r.pt")
    train(TrainConfig(steps=4, **kw), d, tmp_path / "r.pt", resume=tmp_path / "r.pt.ckpt")
    a, ma = load_weights(tmp_path / "s.pt")
    b, _ = load_weights(tmp_path / "r.pt")
    for k, t in a.state_dict().items():
        assert torch.allclose(t, b.state_dict()[k], atol=1e-6), k
    assert ma["config"]["darken_exposure"] == [0.008, 0.15]


@pytest.mark.parametrize("bad", [dict(darken=1.5), dict(darken_exposure=(0.2, 0.1)), dict(darken_exposure=(0.0, 0.1)),
                                 dict(content_target="noisy")])
def test_darken_config_errors(bad):
    with pytest.raises(ValueError):
        TrainConfig(**bad).validate()


def test_absolute_content_features_see_a_gain_relative_ones_do_not():
    torch.manual_seed(1)
    base = 0.05 + 0.05 * torch.rand(1, 1, 48, 48)
    rel, ab = StructureFeatures(), StructureFeatures(eps=0.25, local_norm=False)
    for g in (2.0, 4.0):
        assert information_difference_loss(rel, g * base, base).item() < 0.05 * information_difference_loss(
            ab, g * base, base).item()
    # absolute responses are linear in the image: a gain g costs (g - 1)^2 times the features' energy
    e = sum((f ** 2).mean() for f in ab(base)).item() / 3
    assert information_difference_loss(ab, 3.0 * base, base).item() == pytest.approx(4.0 * e, rel=1e-4)
    with pytest.raises(ValueError):
        TrainConfig(content_features="vgg").validate()
