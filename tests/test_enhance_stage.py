"""The enhance stage's plumbing: grey-only output equal to the enhancer's, colour derived on read, no depth read."""

from __future__ import annotations

import numpy as np
import pytest

from lowlight_mapper.enhance.config import EnhanceConfig
from lowlight_mapper.geometry import Intrinsics
from lowlight_mapper.io.base import Frame

K = Intrinsics(80, 60, 60.0, 60.0, 40.0, 30.0)


class _Seq:
    """A colour+depth recording that records which streams the stage asked for."""

    format = "test"
    streams = ("color", "depth")
    random_access = True

    def __init__(self, n=11):
        rng = np.random.default_rng(0)
        yy, xx = np.mgrid[0:K.height, 0:K.width]
        base = (0.12 + 0.05 * np.sin(xx / 5.0) * np.cos(yy / 7.0))[..., None] * np.array([0.9, 1.0, 1.2])
        self.colors = [np.clip((base * (0.6 + 0.04 * i) + rng.normal(0, 0.01, base.shape)) * 255, 0, 255).astype(np.uint8)
                       for i in range(n)]
        self.timestamps = np.arange(n) / 30.0
        self.calls = []

    def __len__(self):
        return len(self.colors)

    def __getitem__(self, i):
        return Frame(i, float(self.timestamps[i]), K, color_u8=self.colors[i], depth_m=np.ones((K.height, K.width), np.float32))

    def __iter__(self):
        raise AssertionError("the stage must use the fast reader")

    def iter_frames(self, indices=None, color=True, depth=True, depth_as_u16=False):
        self.calls.append((color, depth))
        for i in range(len(self)) if indices is None else sorted(indices):
            f = self[i]
            if not depth:
                f.depth_m = None
            yield f


@pytest.mark.parametrize("method", ["uvle", "clahe", "lime"])
def test_stage_output_equals_the_enhancer_and_reads_no_depth(method, tmp_path):
    from lowlight_mapper.enhance.api import get_enhancer
    from lowlight_mapper.enhance.stage import enhance_stage
    from lowlight_mapper.io.framestore import FrameStore

    seq = _Seq()
    cfg = EnhanceConfig(method=method, batch_size=4)
    res = enhance_stage(cfg, seq, tmp_path)
    assert seq.calls == [(True, False)]  # colour (for grey) only: no depth decoded
    assert res["frames"] == len(seq) and res["color"] == "derived" and res["store_mib"] > 0
    fs = FrameStore(tmp_path / "frames", source=seq)
    assert fs.meta["version"] == 2 and fs.color_mode == "derived"
    # the reference: the enhancer's own output, colour included (what version 1 of the stage stored)
    ref = get_enhancer(cfg)
    ref.reset()
    frames = [seq[i] for i in range(len(seq))]
    want = []
    for b in range(0, len(frames), 4):
        want += ref.enhance_batch([f.grey_u8 for f in frames[b:b + 4]], [f.color_u8 for f in frames[b:b + 4]])
    for f, (g, c) in zip(frames, want):
        assert np.array_equal(fs.grey(f.index), g)  # grey: bit-identical
        got = fs.color(f.index)  # from the recording (source)
        assert got.shape == c.shape and np.abs(got.astype(int) - c.astype(int)).mean() < 0.5
        assert np.array_equal(got, fs.color(f.index, f.color_u8))
    assert res["enhanced_mean"] > res["raw_mean"]


def test_grey_only_batch_equals_enhance_batch():
    from lowlight_mapper.enhance.api import get_enhancer

    seq = _Seq(5)
    enh = get_enhancer(EnhanceConfig(method="uvle"))
    greys = [seq[i].grey_u8 for i in range(5)]
    a = enh.enhance_grey_batch(greys)
    b = [g for g, _ in enh.enhance_batch(greys)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert get_enhancer(EnhanceConfig(method="lime")).uses_color and not enh.uses_color


def test_bf16_precision_is_close_to_fp32():
    from lowlight_mapper.enhance.api import get_enhancer

    seq = _Seq(4)
    greys = [seq[i].grey_u8 for i in range(4)]
    a = get_enhancer(EnhanceConfig(method="uvle", precision="fp32"))
    b = get_enhancer(EnhanceConfig(method="uvle", precision="bf16"))
    assert not a.bf16 and b.bf16
    d = np.concatenate([(x.astype(int) - y.astype(int)).ravel()
                        for x, y in zip(a.enhance_grey_batch(greys), b.enhance_grey_batch(greys))])
    assert np.abs(d).max() <= 2 and np.mean(d != 0) < 0.2
    with pytest.raises(ValueError):
        EnhanceConfig(precision="fp8").validate()
