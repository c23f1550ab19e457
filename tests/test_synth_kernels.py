"""Compiled renderer (numba kernels) against the numpy / Embree reference path, and its noise streams."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from lowlight_mapper.synth import kernels  # noqa: E402
from lowlight_mapper.synth.darken import DarkenParams  # noqa: E402
from lowlight_mapper.synth.path import robot_poses  # noqa: E402
from lowlight_mapper.synth.render import CameraModel, DepthNoise, Renderer, d435_intrinsics  # noqa: E402
from lowlight_mapper.synth.site import SiteConfig, make_site  # noqa: E402


@pytest.fixture(scope="module")
def pair():
    """The same site rendered by both backends at 160x120 (one atlas, so textures are identical)."""
    site = make_site(0, config=SiteConfig(texture_size=128))
    K = d435_intrinsics(160, 120)
    fast = Renderer(site, K, shadow_size=128, backend="numba")
    ref = Renderer(site, K, shadow_size=128, backend="numpy", atlas=fast.atlas)
    ts, T, _ = robot_poses(site.loop_xy, 300, seed=0)
    return fast, ref, ts, T


def test_rasterised_visibility_equals_ray_casting(pair):
    fast, ref, ts, T = pair
    same_all = []
    for i in range(0, 300, 20):
        zf, pf = fast.visible(T[i])
        zr, pr = ref.visible(T[i])
        hf, hr = np.isfinite(zf), np.isfinite(zr)
        assert (hf != hr).sum() <= 2  # at most a grazing pixel or two
        both = hf & hr
        same = both & (pf == pr)
        same_all.append(same.sum() / both.sum())
        # same triangle: the same depth (float64 plane intersection vs Embree's float32 t, which
        # loses a few digits at grazing incidence)
        rel = np.abs(zf[same] - zr[same]) / zr[same]
        assert np.percentile(rel, 99.9) < 1e-5 and rel.max() < 1e-4
    assert min(same_all) > 0.995  # only pixels on shared edges may pick the neighbour


def test_rasteriser_leaves_no_cracks_inside_a_closed_box():
    """Camera inside a 12-triangle box (each face split on its diagonal): every pixel sees a wall."""
    c = np.array([[x, y, z] for x in (-2.0, 3.0) for y in (-1.5, 2.5) for z in (-1.0, 2.0)])
    faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = []
    for a, b, cc, d in faces:  # each quad split on its diagonal a-cc
        tris += [(a, b, cc), (a, cc, d)]
    V = np.ascontiguousarray(c[np.array(tris)])  # (12, 3, 3)
    K = d435_intrinsics(320, 240)
    xn = (np.arange(K.width) - K.cx) / K.fx
    yn = (np.arange(K.height) - K.cy) / K.fy
    rng = np.random.default_rng(4)
    from scipy.spatial.transform import Rotation

    for R in Rotation.random(20, random_state=5).as_matrix():
        o = rng.uniform([-1.5, -1.0, -0.5], [2.5, 2.0, 1.5])
        z = np.empty((K.height, K.width))
        pid = np.empty((K.height, K.width), np.int32)
        kernels.raster(V, R, o, K.fx, K.fy, K.cx, K.cy, xn, yn, 0.01, z, pid)
        assert (pid >= 0).all()
        # and the depth is the exact distance to the face hit: camera z of the ray's intersection
        d = np.stack(list(np.meshgrid(xn, yn)) + [np.ones((K.height, K.width))], -1) @ R.T
        p = o + d * z[..., None]
        on_face = np.zeros(z.shape, bool)
        for ax in range(3):
            for lim in (c[:, ax].min(), c[:, ax].max()):
                on_face |= np.abs(p[..., ax] - lim) < 1e-9
        assert on_face.all()


def test_compiled_light_maps_and_radiance_match_the_reference(pair):
    fast, ref, ts, T = pair
    np.testing.assert_allclose(fast._lm_maps, ref._lm_maps, rtol=1e-5, atol=1e-7)
    for i in (0, 90, 150, 240):
        rf, zf, hf, cf = fast.radiance(T[i], ts[i])
        rr, zr, hr, cr = ref.radiance(T[i], ts[i])
        _, pf = fast.visible(T[i])
        _, pr = ref.visible(T[i])
        same = hf & hr & (pf == pr)
        rel = np.abs(rf - rr).sum(1)[same] / (rr.sum(1)[same] + 1e-9)
        assert np.median(rel) < 1e-5 and np.percentile(rel, 99.9) < 1e-2
        np.testing.assert_allclose(cf[same], cr[same], atol=1e-5)
        assert np.abs(rf.mean() - rr.mean()) < 1e-3 * rr.mean()


def test_noise_stream_is_standard_normal_and_independent():
    table = kernels.normal_table()
    assert table.shape == (65536,) and abs(table.mean()) < 1e-6 and abs((table.astype(np.float64) ** 2).mean() - 1) < 1e-5
    a = np.empty(2_000_003, np.float32)
    b = np.empty_like(a)
    kernels.fill_normal(12345, table, a)
    kernels.fill_normal(12346, table, b)
    assert abs(a.mean()) < 3e-3 and abs(a.std() - 1) < 3e-3
    assert abs(np.mean(a.astype(np.float64) ** 4) - 3.0) < 0.05  # Gaussian kurtosis
    for x, y in ((a[:-1], a[1:]), (a[:-4], a[4:]), (a[:-1280], a[1280:]), (a, b)):
        assert abs(np.corrcoef(x, y)[0, 1]) < 3e-3  # neighbours, words, rows, streams
    # quantiles of the normal distribution
    q = np.quantile(a, [0.001, 0.025, 0.16, 0.5, 0.84, 0.975, 0.999])
    np.testing.assert_allclose(q, [-3.090, -1.960, -0.994, 0.0, 0.994, 1.960, 3.090], atol=0.02)


@pytest.mark.parametrize("gain", [1.0, 4.0])
def test_compiled_sensor_matches_reference_statistics(pair, gain):
    """Same noise model: per-level mean and spread of the 8-bit output agree with the numpy path."""
    fast, ref, _, _ = pair
    cam = CameraModel(sensor=DarkenParams(poisson=False, gain=gain))
    fast.camera = ref.camera = cam
    try:
        levels = np.array([0.0005, 0.002, 0.01, 0.05, 0.2], np.float32)
        sig = np.repeat(levels, 3 * 40000).reshape(len(levels), 200, 200, 3)
        for s in sig:
            f = fast._expose(s, np.random.default_rng(1)).astype(np.float64)
            r = ref._expose(s, np.random.default_rng(1)).astype(np.float64)
            assert f.mean() == pytest.approx(r.mean(), rel=0.01, abs=0.05)
            assert f.std() == pytest.approx(r.std(), rel=0.03, abs=0.05)
    finally:
        fast.camera = ref.camera = CameraModel()


def test_compiled_depth_errors_dropout_and_edges(pair):
    fast, ref, _, _ = pair
    dn = DepthNoise(edge_rel=1.0)
    fast.depth_noise = dn
    try:
        z = np.full((240, 320), 2.0, np.float32)
        out = fast.noisy_depth(z, np.ones_like(z), np.random.default_rng(3))
        assert (out == 0).mean() == pytest.approx(dn.dropout, abs=0.0015)
        ok = out > 0
        assert np.std(out[ok] - 2.0) == pytest.approx(dn.k_per_m * 4.0, rel=0.15)
        # a depth edge (2 m -> 3 m) invalidates the pixels on both sides of it, as in the reference
        fast.depth_noise = ref.depth_noise = DepthNoise(dropout=0.0)
        z[:, 160:] = 3.0
        a = fast.noisy_depth(z, np.ones_like(z), np.random.default_rng(3))
        b = ref.noisy_depth(z, np.ones_like(z), np.random.default_rng(3))
        np.testing.assert_array_equal(a == 0, b == 0)
        assert (a[:, 159:161] == 0).all() and (a[:, :159] > 0).all() and (a[:, 161:] > 0).all()
    finally:
        fast.depth_noise = ref.depth_noise = DepthNoise()


def test_render_frames_output_does_not_depend_on_workers(pair):
    from lowlight_mapper.synth.generate import render_frames

    fast, _, ts, T = pair
    one = list(render_frames(fast, ts[:5], T[:5], workers=1))
    two = list(render_frames(fast, ts[:5], T[:5], workers=2))
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a.color_u8, b.color_u8)
        np.testing.assert_array_equal(a.depth_m, b.depth_m)
    assert not np.array_equal(one[0].color_u8, one[1].color_u8)


def test_lightmap_cache_reuses_only_identical_bakes(tmp_path, monkeypatch):
    from dataclasses import replace

    site = make_site(1, config=SiteConfig(texture_size=128))
    K = d435_intrinsics(80, 60)
    first = Renderer(site, K, shadow_size=64, lightmap_cache=tmp_path)
    files = list(tmp_path.glob("*.npy"))
    assert len(files) == 1

    def no_bake(*a, **k):
        raise AssertionError("baked although the cache holds these maps")

    monkeypatch.setattr(Renderer, "_bake_maps", no_bake)
    again = Renderer(site, K, shadow_size=64, lightmap_cache=tmp_path, atlas=first.atlas)
    np.testing.assert_array_equal(again._lm_maps, first._lm_maps)
    monkeypatch.undo()
    # a moved lamp, another texel size or the moved wall: new keys, new bakes
    site.lamps[0] = replace(site.lamps[0], position=tuple(np.add(site.lamps[0].position, (0.3, 0.0, 0.0))))
    moved = Renderer(site, K, shadow_size=64, lightmap_cache=tmp_path, atlas=first.atlas)
    assert np.abs(moved._lm_maps - first._lm_maps).max() > 1e-3
    Renderer(site, K, shadow_size=32, lightmap_cache=tmp_path, atlas=first.atlas)
    Renderer(make_site(1, moved_wall_offset_m=0.1, config=site.config), K, shadow_size=64, lightmap_cache=tmp_path,
             atlas=first.atlas)
    assert len(list(tmp_path.glob("*.npy"))) == 4
    # a damaged cache file is ignored and rewritten
    files[0].write_bytes(b"not an npy file")
    site1 = make_site(1, config=SiteConfig(texture_size=128))
    fresh = Renderer(site1, K, shadow_size=64, lightmap_cache=tmp_path, atlas=first.atlas)
    np.testing.assert_array_equal(fresh._lm_maps, first._lm_maps)
    assert np.load(files[0]).shape == (2, first._lm_n, len(site1.lamps))
    assert not list(tmp_path.glob(".*"))  # no temporary files left behind
