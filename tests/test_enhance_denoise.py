"""``enhance.denoise: auto``: the noise estimate, the SNR gate and the pre-filter of the UVLE-Net path."""

from __future__ import annotations

import numpy as np
import pytest

from lowlight_mapper.enhance.api import denoise_frame, denoise_weight, get_enhancer, noise_sigma
from lowlight_mapper.enhance.config import EnhanceConfig


def _scene(h: int = 240, w: int = 320) -> np.ndarray:
    """A smooth shaded background with a few sharp-edged blocks (float, grey levels 0..1 scale free)."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = 0.6 + 0.25 * (xx / w) + 0.15 * (yy / h)
    for k in range(6):  # rectangles: edges the estimator must not count as noise
        y0, x0 = 20 + 35 * k, 15 + 50 * k
        img[y0 : y0 + 30, x0 : x0 + 40] *= 0.5
    return img / img.max()


def _u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("sigma", [1.0, 2.0, 5.0, 10.0])
def test_noise_sigma_recovers_known_sigma(sigma):
    rng = np.random.default_rng(3)
    img = _u8(40 + 150 * _scene() + rng.normal(0, sigma, (240, 320)))
    est = noise_sigma(img.astype(np.float32) / 255.0)
    assert est == pytest.approx(sigma, rel=0.10)


def test_noise_sigma_of_a_clean_image_is_small():
    img = _u8(40 + 150 * _scene())  # only quantisation (std 0.29) and edges
    assert noise_sigma(img.astype(np.float32) / 255.0) < 0.35


def test_weight_ramp():
    assert denoise_weight(1.0, 100.0, 0.12, 0.16) == 0.0  # r = 0.01
    assert denoise_weight(1.4, 7.0, 0.12, 0.16) == 1.0  # r = 0.2 (very dark)
    assert denoise_weight(1.4, 10.0, 0.12, 0.16) == pytest.approx(0.5)  # r = 0.14
    assert denoise_weight(1.0, 0.0, 0.12, 0.16) == 1.0  # black frame: mean floored, no division by 0


def test_auto_leaves_a_clean_bright_image_unchanged():
    rng = np.random.default_rng(0)
    img = _u8(60 + 150 * _scene() + rng.normal(0, 1.0, (240, 320)))
    x = img.astype(np.float32) / 255.0
    y, w = denoise_frame(x, EnhanceConfig(denoise="auto"))
    assert w == 0.0 and y is x
    # through UVLE-Net: bit-identical to denoise none
    a = get_enhancer(EnhanceConfig(denoise="none")).enhance_f32(img)
    b = get_enhancer(EnhanceConfig(denoise="auto")).enhance_f32(img)
    assert np.abs(a - b).max() == 0.0


def test_none_is_a_no_op():
    x = np.random.default_rng(1).random((48, 64), dtype=np.float32) * 0.02  # very dark and noisy
    y, w = denoise_frame(x, EnhanceConfig(denoise="none"))
    assert w == 0.0 and y is x
    assert EnhanceConfig().denoise == "auto"  # the default since session 5
    assert denoise_frame(x, EnhanceConfig())[1] == 1.0


def test_auto_lowers_output_noise_of_a_noisy_dark_image():
    """Flat dark frame, mean ~7.5 grey levels, sensor noise 1.5 (r ~ 0.2, like the darken model's
    very_dark): the 0.5 px blur is applied fully and the enhanced output's noise falls to <= 0.75x
    (i.i.d. noise through the 5-tap sigma 0.5 px Gaussian: 0.64x) at the same gain."""
    rng = np.random.default_rng(2)
    clean = 6.0 + 2.0 * _scene(240, 320)
    img = _u8(clean + rng.normal(0, 1.5, clean.shape))
    x = img.astype(np.float32) / 255.0
    y, w = denoise_frame(x, EnhanceConfig(denoise="auto"))
    assert w == 1.0
    a = get_enhancer(EnhanceConfig(denoise="none")).enhance_f32(img)
    b = get_enhancer(EnhanceConfig(denoise="auto")).enhance_f32(img)
    region = (slice(8, 232), slice(300, 316))  # flat strip right of the blocks
    na, nb = a[region].std(), b[region].std()
    assert nb <= 0.75 * na
    assert b.mean() == pytest.approx(a.mean(), rel=0.02)  # the gain is unchanged, only the noise
    # deterministic (a filter of the frame alone): the same frame gives the same output
    c = get_enhancer(EnhanceConfig(denoise="auto")).enhance_f32(img)
    assert np.array_equal(b, c)


def test_partial_weight_blends_between_input_and_blur():
    rng = np.random.default_rng(4)
    img = _u8(10.0 + rng.normal(0, 1.4, (120, 160)))  # r ~ 0.14: half way up the ramp
    x = img.astype(np.float32) / 255.0
    y, w = denoise_frame(x, EnhanceConfig(denoise="auto"))
    assert 0.1 < w < 0.9
    full, _ = denoise_frame(x, EnhanceConfig(denoise="auto", denoise_start=0.0, denoise_full=0.01))
    np.testing.assert_allclose(y, x + w * (full - x), atol=1e-6)


@pytest.mark.parametrize("kw", [dict(denoise="off"), dict(denoise="on"), dict(denoise_sigma=0.0),
                                dict(denoise_sigma=-1.0), dict(denoise_sigma=4.0),
                                dict(denoise_start=0.2, denoise_full=0.1),
                                dict(denoise_start=0.1, denoise_full=0.1), dict(denoise_start=-0.1)])
def test_config_rejects_bad_values(kw):
    with pytest.raises(ValueError):
        EnhanceConfig(**kw).validate()


def test_recipe_override():
    from lowlight_mapper.config import load_recipe
    from lowlight_mapper.errors import ConfigError

    r = load_recipe("synthetic_site", ["enhance.denoise=auto", "enhance.denoise_sigma=0.7"])
    assert r.enhance.denoise == "auto" and r.enhance.denoise_sigma == 0.7
    with pytest.raises(ConfigError):  # YAML reads an unquoted off as false: not a value of this field
        load_recipe("synthetic_site", ["enhance.denoise=off"])
