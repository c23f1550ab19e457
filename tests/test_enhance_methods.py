"""Classic peers, the Enhancer API (colour gain, batching, temporal smoothing), the stage and the CLI."""

import csv

import numpy as np
import pytest

from lowlight_mapper.enhance import classic
from lowlight_mapper.enhance.api import GAIN_EPS, apply_gain, get_enhancer
from lowlight_mapper.enhance.config import EnhanceConfig
from lowlight_mapper.errors import ConfigError


def _dark(h=96, w=128, seed=0):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    img = 0.05 + 0.04 * (np.sin(xx / 4.0) > 0) * (np.cos(yy / 6.0) > 0) + rng.normal(0, 0.003, (h, w))
    return np.clip(img, 0, 1).astype(np.float32)


def test_gamma_and_auto_gamma():
    x = _dark()
    assert np.allclose(classic.gamma(x, 0.5), np.sqrt(x), atol=1e-6)
    y = classic.auto_gamma(x)
    assert abs(y.mean() - 0.5) < 0.06
    assert np.array_equal(classic.none(x), x)


@pytest.mark.parametrize("name", ["msrcr", "lime", "clahe"])
def test_classic_brighten_and_keep_range(name):
    x = _dark()
    y = classic.CLASSIC[name](x)
    assert y.shape == x.shape and y.dtype == np.float32
    assert 0.0 <= y.min() and y.max() <= 1.0
    assert y.mean() > x.mean() * 1.3


def test_lime_illumination_solver():
    # a constant map is its own refinement; a noisy map gets smoother but keeps its mean
    t0 = np.full((20, 30), 0.3, np.float32)
    assert np.allclose(classic.lime_illumination(t0), 0.3, atol=1e-5)
    rng = np.random.default_rng(0)
    noisy = np.clip(0.3 + rng.normal(0, 0.05, (20, 30)), 0, 1).astype(np.float32)
    t = classic.lime_illumination(noisy, alpha=1.0)
    assert np.std(np.diff(t, axis=1)) < 0.7 * np.std(np.diff(noisy, axis=1))
    assert abs(t.mean() - noisy.mean()) < 0.01


def test_msrcr_scales_and_stretch():
    y = classic.msrcr(_dark())
    assert classic.MSRCR_SCALES == (15.0, 80.0, 250.0)
    assert np.quantile(y, 0.005) == 0.0 and np.quantile(y, 0.995) == 1.0  # 1 % simplest colour balance


def test_colour_gain():
    grey = np.array([[0, 20, 100]], np.uint8)
    enh = np.array([[0.0, 40 / 255, 1.0]], np.float32)
    col = np.array([[[0, 0, 0], [10, 20, 30], [100, 50, 200]]], np.uint8)
    out = apply_gain(col, grey, enh)
    g1 = (40 / 255 + GAIN_EPS) / (20 / 255 + GAIN_EPS)
    assert np.allclose(out[0, 1], np.clip(np.array([10, 20, 30]) * g1, 0, 255), atol=1)
    assert np.array_equal(out[0, 0], [0, 0, 0])
    assert out[0, 2, 1] == pytest.approx(min(255, 50 * (1 + GAIN_EPS) / (100 / 255 + GAIN_EPS)), abs=1)


def test_unknown_method_and_bad_config():
    with pytest.raises(ConfigError):
        get_enhancer(EnhanceConfig(method="magic"))
    with pytest.raises(ConfigError):
        get_enhancer(EnhanceConfig(iterations=12))


@pytest.mark.parametrize("method", ["uvle", "clahe", "gamma", "none"])
def test_enhancer_batch_equals_single(method):
    enh = get_enhancer(EnhanceConfig(method=method))
    frames = [(_dark(seed=s) * 255).astype(np.uint8) for s in range(3)]
    colors = [np.stack([f, f, f], -1) for f in frames]
    batch = enh.enhance_batch(frames, colors)
    for f, c, (g, col) in zip(frames, colors, batch):
        g1, c1 = enh.enhance(f, c)
        assert g.shape == f.shape and g.dtype == np.uint8 and col.shape == c.shape
        assert np.abs(g.astype(int) - g1.astype(int)).max() <= 1
    if method != "none":
        assert batch[0][0].mean() > frames[0].mean() * 1.3


def test_uvle_fast_close_to_full_and_temporal_smoothing():
    f = (_dark(240, 320) * 255).astype(np.uint8)
    fast = get_enhancer(EnhanceConfig(method="uvle")).enhance_f32(f)
    full = get_enhancer(EnhanceConfig(method="uvle-full")).enhance_f32(f)
    assert abs(fast.mean() - full.mean()) < 0.1 * full.mean()
    # the smoothing acts on the maps: test it where the gain limit does not clamp them away
    sm = get_enhancer(EnhanceConfig(method="uvle", temporal_smoothing=0.9, max_gain=0))
    f2 = np.clip(f.astype(int) * 2, 0, 255).astype(np.uint8)
    sm.enhance_f32(f)
    b = sm.enhance_f32(f2)  # maps pulled towards those of frame 1
    sm.reset()
    c = sm.enhance_f32(f2)  # after reset: no memory, equal to the unsmoothed result
    assert np.allclose(c, get_enhancer(EnhanceConfig(method="uvle", max_gain=0)).enhance_f32(f2), atol=1e-6)
    assert np.abs(b - c).mean() > 1e-3


def test_uvle_does_not_flicker_on_a_static_noisy_scene():
    from lowlight_mapper.evaluate.features import flicker

    rng = np.random.default_rng(0)
    clean = _dark(120, 160, seed=0)
    frames = [np.clip((clean + rng.normal(0, 0.006, clean.shape)) * 255, 0, 255).astype(np.uint8) for _ in range(6)]
    enh = get_enhancer(EnhanceConfig(method="uvle"))
    out = [enh.enhance(fr)[0] for fr in frames]
    raw, e = flicker(frames), flicker(out)
    assert np.mean([o.mean() for o in out]) > 2 * np.mean([fr.mean() for fr in frames])
    assert e["mean_change"] < 0.5  # grey levels, frame to frame
    assert e["relative_change"] < 1.5 * raw["relative_change"]  # no flicker beyond the gained noise


class _FakeSeq:
    format = "images"

    def __init__(self, n=4):
        from lowlight_mapper.geometry import Intrinsics

        self.k = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
        self.n = n

    def __len__(self):
        return self.n

    def __iter__(self):
        from lowlight_mapper.io.base import Frame

        for i in range(self.n):
            g = (_dark(48, 64, seed=i) * 255).astype(np.uint8)
            yield Frame(i, i / 30.0, self.k, color_u8=np.stack([g, g, g], -1))


def test_enhance_stage_writes_framestore_and_csv(tmp_path):
    from lowlight_mapper.enhance.stage import enhance_stage
    from lowlight_mapper.io.framestore import FrameStore

    res = enhance_stage(EnhanceConfig(method="uvle", batch_size=3), _FakeSeq(4), tmp_path)
    assert res["frames"] == 4 and res["enhanced_mean"] > 2 * res["raw_mean"]
    fs = FrameStore(tmp_path / "frames")
    assert sorted(fs.index) == [0, 1, 2, 3]
    assert fs.grey(2).shape == (48, 64) and fs.color(2, list(_FakeSeq(4))[2].color_u8).shape == (48, 64, 3)
    rows = list(csv.DictReader(open(tmp_path / "brightness.csv")))
    assert [r.keys() for r in rows][0] == {"index", "timestamp", "raw_mean", "enhanced_mean", "ms"}
    assert len(rows) == 4 and float(rows[1]["enhanced_mean"]) > float(rows[1]["raw_mean"])


def test_cli_enhance_photo_and_folder(tmp_path):
    import cv2

    from lowlight_mapper.cli import main

    src = tmp_path / "in"
    src.mkdir()
    for i in range(2):
        g = (_dark(48, 64, seed=i) * 255).astype(np.uint8)
        cv2.imwrite(str(src / f"p{i}.png"), cv2.merge([g, g, g]))
    assert main(["enhance", str(src / "p0.png"), str(tmp_path / "o.png"), "--method", "gamma"]) == 0
    out = cv2.imread(str(tmp_path / "o.png"))
    assert out.shape == (48, 64, 3) and out.mean() > 2 * cv2.imread(str(src / "p0.png")).mean()
    assert main(["enhance", str(src), str(tmp_path / "out"), "--method", "uvle"]) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["p0.png", "p1.png"]
    # existing output without --force, output inside the input: one-line errors, exit 1
    assert main(["enhance", str(src), str(tmp_path / "out")]) == 1
    assert main(["enhance", str(src), str(src / "sub")]) == 1
    assert main(["enhance", str(tmp_path / "missing.png"), str(tmp_path / "x.png")]) == 1


def test_peers_load_published_weights(shared_data):
    from conftest import need_data

    need_data(shared_data, "peer_weights/zero_dce_epoch99.pth")
    f = (_dark(96, 128) * 255).astype(np.uint8)
    for m in ("zero-dce", "zero-dce-pp"):
        g, _ = get_enhancer(EnhanceConfig(method=m)).enhance(f)
        assert g.mean() > 2.0 * f.mean(), m


def test_cli_enhance_recording_keeps_depth_and_poses(shared_data, tmp_path):
    import shutil

    from conftest import need_data
    from lowlight_mapper.cli import main
    from lowlight_mapper.io.open import open_sequence

    src_root = need_data(shared_data, "redkitchen_0000_0499")
    src = tmp_path / "rec"
    src.mkdir()
    shutil.copy(src_root / "camera-intrinsics.txt", src)
    for i in range(3):
        for ext in ("color.jpg", "depth.png", "pose.txt"):
            shutil.copy(src_root / f"frame-{i:06d}.{ext}", src)
    out = tmp_path / "enh"
    assert main(["enhance", str(src), str(out), "--method", "gamma"]) == 0
    a, b = open_sequence(src), open_sequence(out)
    assert b.format == "7scenes" and len(b) == 3
    fa, fb = a[1], b[1]
    assert fb.grey_u8.mean() > fa.grey_u8.mean() + 20
    assert np.array_equal(fa.depth_m, fb.depth_m)
    assert np.allclose(fa.world_from_cam_gt, fb.world_from_cam_gt)
