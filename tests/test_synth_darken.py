"""The low-light camera model: noise statistics, exposure scaling, schedules, determinism, real data."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lowlight_mapper.errors import ConfigError, InputError
from lowlight_mapper.synth.darken import (LEVELS, DarkenParams, darken_frame, encode, exposure_schedule, linearise,
                                          params_for_level, sensor)
from conftest import need_data


@pytest.mark.parametrize("gain", [1.0, 4.0])
def test_variance_linear_in_signal_with_gain_slope(gain):
    p = DarkenParams(gain=gain, full_well_e=4000.0, read_noise_e=3.0)
    rng = np.random.default_rng(0)
    levels = np.linspace(0.02, 0.2, 8) / gain  # >= 20 e-: no clipping at 0, gain * signal below 1
    flat = np.repeat(levels[:, None], 40000, axis=1).astype(np.float32)
    y = sensor(flat, rng, p)
    mean, var = y.mean(1), y.var(1)
    a, b = np.polyfit(mean, var, 1)
    assert a == pytest.approx(p.noise_a, rel=0.05)  # slope = gain / full well
    assert abs(b - p.noise_b) < 0.5 * float(p.noise_a * mean.min())
    # the signal-independent part alone: zero signal above a black level (so nothing clips)
    y0 = sensor(np.zeros((200, 200), np.float32), rng, replace(p, black_level=0.05))
    assert float(y0.var()) == pytest.approx(p.noise_b, rel=0.05)
    np.testing.assert_allclose(mean, gain * levels, rtol=0.01)  # unbiased
    # residuals of a straight line are at the sampling noise of the variance estimate
    np.testing.assert_allclose(var, a * mean + b, rtol=0.05)


def test_gaussian_approximation_matches_poisson_statistics():
    lam = np.full((200, 200), 0.01, np.float32)
    p1, p2 = DarkenParams(poisson=True), DarkenParams(poisson=False)
    y1 = sensor(lam, np.random.default_rng(1), p1)
    y2 = sensor(lam, np.random.default_rng(1), p2)
    assert y1.mean() == pytest.approx(y2.mean(), rel=0.02)
    assert y1.var() == pytest.approx(y2.var(), rel=0.05)


def _textured(h=240, w=320, seed=0):
    rng = np.random.default_rng(seed)
    base = np.linspace(40, 220, w)[None, :, None] * np.ones((h, 1, 3))
    return np.clip(base + rng.normal(0, 20, (h, w, 3)), 0, 255).astype(np.uint8)


def test_mean_brightness_scales_with_exposure_in_linear_space():
    img = _textured()
    p = DarkenParams(vignetting=0.0)
    lin_in = linearise(img, p).mean()
    for e in (0.5, 0.2, 0.05):
        out = darken_frame(img, e, np.random.default_rng(3), p)
        assert out.shape == img.shape and out.dtype == np.uint8
        assert linearise(out, p).mean() == pytest.approx(e * lin_in, rel=0.04)
    # darker levels give lower mean grey, ordered
    means = [darken_frame(img, LEVELS[k], np.random.default_rng(0), p).mean() for k in ("dim", "dark", "very_dark")]
    assert means[0] > means[1] > means[2] > 2


def test_vignetting_darkens_corners():
    img = np.full((240, 320, 3), 180, np.uint8)
    out = darken_frame(img, 0.3, np.random.default_rng(0), DarkenParams(vignetting=1.0), focal_px=250.0)
    lin = linearise(out).mean(2)
    assert lin[:30, :30].mean() < 0.75 * lin[105:135, 145:175].mean()


def test_response_roundtrip_and_quantisation():
    v = np.arange(256, dtype=np.uint8)
    for p in (DarkenParams(), DarkenParams(response="gamma", gamma=2.2)):
        back = encode(linearise(v, p), p)
        assert np.abs(back.astype(int) - v.astype(int)).max() <= 1


def test_deterministic_given_seed_and_grey_input():
    img = _textured()
    p = DarkenParams(motion_blur_px=5.0)
    a = darken_frame(img, 0.05, np.random.default_rng([7, 3]), p)
    b = darken_frame(img, 0.05, np.random.default_rng([7, 3]), p)
    c = darken_frame(img, 0.05, np.random.default_rng([8, 3]), p)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    g = darken_frame(img[..., 0], 0.05, np.random.default_rng(0), p)
    assert g.shape == img.shape[:2]


def test_schedules():
    p = DarkenParams(schedule="dim-to-dark")
    e = exposure_schedule(100, p)
    assert e[0] == pytest.approx(LEVELS["dim"]) and e[-1] == pytest.approx(LEVELS["very_dark"])
    assert np.all(np.diff(e) <= 1e-12)
    e = exposure_schedule(101, replace(p, schedule="dark-and-back"))
    assert e[0] == pytest.approx(e[-1]) and e.min() == pytest.approx(LEVELS["very_dark"])
    assert np.all(exposure_schedule(10, DarkenParams(exposure=0.2)) == 0.2)
    f = exposure_schedule(30, DarkenParams(schedule="flicker", exposure=0.1), np.arange(30) / 30.0)
    assert 0.06 < f.min() < f.max() < 0.14


def test_validation():
    for bad in (dict(exposure=0.0), dict(gain=-1.0), dict(schedule="nope"), dict(vignetting=2.0)):
        with pytest.raises(ValueError):
            DarkenParams(**bad).validate()
    with pytest.raises(ConfigError):
        params_for_level("pitch_black")
    with pytest.raises(ValueError):
        darken_frame(np.zeros((4, 4), np.float32), 0.1, np.random.default_rng(0))


def test_darken_redkitchen_keeps_ground_truth(shared_data, tmp_path):
    from lowlight_mapper.config import load_recipe
    from lowlight_mapper.io import open_sequence
    from lowlight_mapper.synth.darken import darken_sequence

    src = need_data(shared_data, "redkitchen_0000_0499")
    recipe = load_recipe(None, ["reader.stop=4"])
    out = tmp_path / "dark_kitchen"
    with open_sequence(src, recipe) as seq:
        n = len(seq)
        assert seq.format == "7scenes"
        darken_sequence(seq, out, DarkenParams(schedule="dim-to-dark", seed=4, poisson=False))
        with open_sequence(out) as dark:
            assert dark.format == "7scenes" and len(dark) == n
            np.testing.assert_allclose(dark.groundtruth.world_from_cam, seq.groundtruth.world_from_cam, atol=1e-9)
            for i in (0, n - 1):
                a, b = seq[i], dark[i]
                np.testing.assert_allclose(b.depth_m, a.depth_m, atol=1e-6)
                np.testing.assert_allclose(b.world_from_cam_gt, a.world_from_cam_gt, atol=1e-9)
                assert b.grey_u8.mean() < 0.6 * a.grey_u8.mean()
            # later frames darker (dim -> dark)
            assert dark[n - 1].grey_u8.mean() < dark[0].grey_u8.mean()
    exp = np.loadtxt(out / "exposure.csv", delimiter=",", skiprows=1)
    assert exp.shape == (n, 3) and exp[0, 2] > exp[-1, 2]
    # frame i is darken_frame with default_rng([seed, i]) at the scheduled exposure: reproducible alone
    from lowlight_mapper.synth.darken import falloff_map

    params = DarkenParams(schedule="dim-to-dark", seed=4, poisson=False)
    with open_sequence(src, recipe) as seq, open_sequence(out) as dark:
        f = seq[2]
        fall = falloff_map(f.color_u8.shape[0], f.color_u8.shape[1], params, f.intrinsics.fx)
        again = darken_frame(f.color_u8, exp[2, 2], np.random.default_rng([4, 2]), params, falloff=fall)
        np.testing.assert_array_equal(dark[2].color_u8, again)
    # never into the input
    with open_sequence(src, recipe) as seq:
        with pytest.raises(InputError):
            darken_sequence(seq, src / "dark", DarkenParams())


def test_darken_config_file_is_strict(tmp_path):
    from lowlight_mapper.commands.darken import load_params

    good = tmp_path / "p.yaml"
    good.write_text("exposure: 0.02\ngain: 2.0\nschedule: dim-to-dark\n")
    p = load_params(good)
    assert p.exposure == 0.02 and p.gain == 2.0 and p.schedule == "dim-to-dark"
    bad = tmp_path / "bad.yaml"
    bad.write_text("exposur: 0.02\n")
    with pytest.raises(ConfigError, match="exposur"):
        load_params(bad)
    bad.write_text("gain: -1\n")
    with pytest.raises(ConfigError, match="gain"):
        load_params(bad)
