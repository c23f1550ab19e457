"""The compiled depth registration (io/kernels.py) gives the numpy version's pixels bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from lowlight_mapper.geometry import Intrinsics, make_pose, so3_exp
from lowlight_mapper.io.sevenscenes import register_depth

K_DEPTH = Intrinsics(640, 480, 585.0, 585.0, 320.0, 240.0)


def _depth(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # smooth surfaces at 0.5-4 m with holes and a step (occlusions: several pixels land on one)
    yy, xx = np.mgrid[0:480, 0:640]
    d = (1.5 + 0.8 * np.sin(xx / 90.0) + 0.4 * np.cos(yy / 70.0) + (xx > 400) * 1.2).astype(np.float32)
    d[rng.random(d.shape) < 0.1] = 0.0
    d[100:140, 200:260] = 0.45
    return d


@pytest.mark.parametrize("color_from_depth", [make_pose(t=[-0.025, 0.0, 0.0]),
                                              make_pose(so3_exp([0.03, -0.02, 0.01]), [0.05, 0.01, -0.02])])
@pytest.mark.parametrize("K_color", [Intrinsics(640, 480, 525.0, 525.0, 320.0, 240.0),
                                     Intrinsics(320, 240, 262.5, 262.5, 159.5, 119.5)])
def test_compiled_registration_is_bit_identical(color_from_depth, K_color):
    for seed in range(3):
        d = _depth(seed)
        a = register_depth(d, K_DEPTH, K_color, color_from_depth)
        b = register_depth(d, K_DEPTH, K_color, color_from_depth, compiled=False)
        assert a.dtype == np.float32 and a.shape == (K_color.height, K_color.width)
        assert np.array_equal(a, b)
        assert (a > 0).mean() > 0.5  # most of the colour image received depth


def test_compiled_registration_on_the_kitchen(shared_data):
    from lowlight_mapper.config import load_recipe
    from lowlight_mapper.io.images import read_image
    from lowlight_mapper.io.open import open_sequence

    seq = open_sequence(shared_data / "redkitchen_0000_0499", load_recipe("sevenscenes", ["reader.stop=5"]))
    for i in range(5):
        d = read_image(seq.path / f"frame-{i:06d}.depth.png", "depth").astype(np.float32) * np.float32(0.001)
        a = register_depth(d, seq.K_depth, seq.intrinsics, seq._color_from_depth)
        b = register_depth(d, seq.K_depth, seq.intrinsics, seq._color_from_depth, compiled=False)
        assert np.array_equal(a, b)


def test_sevenscenes_partial_reads_match_full_frames(shared_data):
    from lowlight_mapper.config import load_recipe
    from lowlight_mapper.io.open import open_sequence
    from lowlight_mapper.io.stream import read_frames

    seq = open_sequence(shared_data / "redkitchen_0000_0499", load_recipe("sevenscenes", ["reader.stop=6"]))
    assert seq.partial_random_access
    full = {f.index: f for f in seq}
    depth_only = list(read_frames(seq, [1, 4], color=False, depth=True))
    assert [f.index for f in depth_only] == [1, 4]
    for f in depth_only:
        assert f.color_u8 is None and f.grey_u8 is None
        assert np.array_equal(f.depth_m, full[f.index].depth_m)
        assert np.array_equal(f.world_from_cam_gt, full[f.index].world_from_cam_gt)
    colour_only = list(read_frames(seq, None, color=True, depth=False))
    assert len(colour_only) == 6
    for f in colour_only:
        assert f.depth_m is None
        assert np.array_equal(f.grey_u8, full[f.index].grey_u8)
    with pytest.raises(IndexError):
        list(seq.iter_frames([6]))
