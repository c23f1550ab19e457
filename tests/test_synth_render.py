"""Synthetic site and renderer: analytic depth, re-projection consistency, path, darkness, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from lowlight_mapper.geometry import Intrinsics
from lowlight_mapper.synth.darken import DarkenParams
from lowlight_mapper.synth.path import PathConfig, camera_rotation, robot_poses
from lowlight_mapper.synth.render import CameraModel, DepthNoise, Renderer, d435_intrinsics
from lowlight_mapper.synth.site import SiteConfig, make_site

SMALL = SiteConfig(texture_size=128)


@pytest.fixture(scope="module")
def site():
    return make_site(0, config=SMALL)


@pytest.fixture(scope="module")
def renderer_clean(site):
    """Quarter-resolution renderer without vignetting, blur or depth noise (exact quantities)."""
    cam = CameraModel(sensor=DarkenParams(poisson=False, vignetting=0.0), blur_sigma_px=0.0)
    return Renderer(site, d435_intrinsics(160, 120), cam, DepthNoise(enabled=False), shadow_size=64)


def _pose(position, yaw, pitch, roll=0.0):
    T = np.eye(4)
    T[:3, :3] = camera_rotation(yaw, pitch, roll)[0]
    T[:3, 3] = position
    return T


def test_camera_rotation_is_opencv_and_orthonormal():
    R = camera_rotation(0.0, 0.0, 0.0)[0]
    # looking along +x with z up: camera x (right) = -y world, camera y (down) = -z, camera z (forward) = +x
    np.testing.assert_allclose(R, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    R = camera_rotation(np.array([0.3]), np.array([-0.2]), np.array([0.05]))[0]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_depth_equals_distance_to_known_planes(site, renderer_clean):
    r = renderer_clean
    K = r.K
    # 1) floor z = 0 seen from 1.3 m, pitched 60 deg down: analytic t = -o_z / d_z
    T = _pose([r.site.config.partition_x - 0.6, 5.7, 1.3], yaw=np.pi, pitch=np.radians(-60))
    depth = r.depth_clean(T)
    parts = r.hit_parts(T)
    floor = parts == site.part_names.index("floor")
    assert floor.mean() > 0.15
    v, u = np.nonzero(floor)
    d_cam = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, float)], 0)
    d_world = T[:3, :3] @ d_cam
    t_analytic = -T[2, 3] / d_world[2]
    np.testing.assert_allclose(depth[v, u], t_analytic, rtol=1e-5, atol=2e-5)
    # 2) the west face of the partition (x = px - 0.1) looking straight east: depth = x distance
    px = site.config.partition_x
    T = _pose([px - 1.2, 5.7, 1.2], yaw=0.0, pitch=0.0)
    depth = r.depth_clean(T)
    wall = r.hit_parts(T) == site.part_names.index("partition")
    assert wall.mean() > 0.2
    np.testing.assert_allclose(depth[wall], 1.1, atol=2e-5)
    # through the doors the rays reach further
    assert np.any(depth[~wall] > 1.2)


def test_depth_noise_model_grows_with_distance_squared(site):
    dn = DepthNoise(dropout=0.0, edge_rel=1.0)
    r = Renderer(site, Intrinsics(200, 200, 200.0, 200.0, 99.5, 99.5), depth_noise=dn, shadow_size=16)
    rng = np.random.default_rng(1)
    for z0 in (1.0, 2.5, 4.0):
        z = np.full((200, 200), z0, np.float32)
        errs = np.stack([r.noisy_depth(z, np.ones_like(z), rng) - z for _ in range(4)])
        assert np.std(errs) == pytest.approx(dn.k_per_m * z0**2, rel=0.15)
        assert abs(np.mean(errs)) < 0.2 * dn.k_per_m * z0**2
    # missing beyond range, too near, at grazing incidence
    z = np.array([[7.0, 0.1, 2.0]], np.float32)
    cos = np.array([[1.0, 1.0, 0.05]], np.float32)
    np.testing.assert_array_equal(r.noisy_depth(z, cos, rng), 0.0)


def test_reprojection_with_ground_truth_lands_on_next_frame(site, renderer_clean):
    r = renderer_clean
    K = r.K
    ts, T, _ = robot_poses(site.loop_xy, 300, seed=0)
    checked = 0
    for i in (20, 150):
        j = i + 3
        a = r.render(T[i], ts[i], index=i)
        b = r.render(T[j], ts[j], index=j)
        za, zb = a["depth_true_m"], b["depth_true_m"]
        la, lb = a["linear"].mean(2), b["linear"].mean(2)

        def residuals(T_i, T_j):
            import open3d as o3d

            v, u = np.nonzero(za > 0)
            pts = K.backproject(np.stack([u, v], 1).astype(float), za[v, u])
            pw = pts @ T_i[:3, :3].T + T_i[:3, 3]
            pc = (pw - T_j[:3, 3]) @ T_j[:3, :3]
            uv = K.project(pc)
            ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            ok = (ui >= 2) & (ui < K.width - 2) & (vi >= 2) & (vi < K.height - 2) & (pc[:, 2] > 0.1)
            # geometry, exactly: cast frame j's ray through the sub-pixel projection; its z must be the point's
            dirs = (pc[ok] / pc[ok, 2:3]) @ T_j[:3, :3].T
            rays = np.hstack([np.broadcast_to(T_j[:3, 3], dirs.shape), dirs]).astype(np.float32)
            z_hit = r.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            geo_all = np.abs(z_hit - pc[ok, 2])
            vis = geo_all < 0.02 * pc[ok, 2]  # not occluded in frame j
            phot = np.abs(lb[vi[ok], ui[ok]] - la[v[ok], u[ok]]) / (la[v[ok], u[ok]] + 1e-4)
            return ok.mean(), vis.mean(), np.median(geo_all[vis]), np.median(phot[vis])

        inside, vis, geo, phot = residuals(T[i], T[j])
        assert inside > 0.6 and vis > 0.8
        assert geo < 1e-4  # median depth residual along frame j's rays, m (float32 ray casting)
        assert phot < 0.03  # median relative radiance difference
        # a 5 cm / 1 deg pose error must be clearly visible in both residuals (frame i: geometry, j: photometry)
        Tw = T[j].copy()
        Tw[:3, 3] += [0.05, -0.03, 0.02]
        from scipy.spatial.transform import Rotation

        Tw[:3, :3] = Tw[:3, :3] @ Rotation.from_rotvec(np.radians([0.0, 1.0, 0.0])).as_matrix()
        Twi = T[i].copy()
        Twi[:3, 3] += [-0.04, 0.03, 0.03]
        _, vis_w, geo_w, _ = residuals(Twi, T[j])
        _, _, _, phot_w = residuals(T[i], Tw)
        assert vis_w < 0.6 and geo_w > 0.01 and phot_w > 2 * phot
        checked += 1
    assert checked == 2


def test_path_speed_loop_and_views(site, renderer_clean):
    ts, T, v = robot_poses(site.loop_xy, 300, seed=0)
    assert np.allclose(np.diff(ts), 1 / 30)
    step = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) * 30
    assert 0.3 * 0.8 <= step.min() and step.max() <= 1.0 * 1.2
    assert 0.3 <= v <= 1.0
    # one lap in 300 frames: back near the start, looking the same way
    assert np.linalg.norm(T[-1, :3, 3] - T[0, :3, 3]) < 0.5
    assert np.degrees(np.arccos(np.clip(T[-1, :3, 2] @ T[0, :3, 2], -1, 1))) < 20
    # camera at robot height, never facing a wall at point blank: median depth > 0.8 m everywhere
    assert np.all(np.abs(T[:, 2, 3] - PathConfig().camera_height_m) < 0.02)
    r = Renderer(site, d435_intrinsics(80, 60), depth_noise=DepthNoise(enabled=False), shadows=False)
    med = []
    for i in range(0, 300, 6):
        z = r.depth_clean(T[i])
        med.append(np.median(z[z > 0]) if (z > 0).mean() > 0.3 else 0.0)
    assert min(med) > 0.8


def test_site_is_dark_in_places_and_lit_in_others(site):
    r = Renderer(site, d435_intrinsics(160, 120), shadow_size=128)
    ts, T, _ = robot_poses(site.loop_xy, 300, seed=0)
    means = np.array([r.render(T[i], ts[i], index=i)["color_u8"].mean() for i in range(0, 300, 25)])
    assert means.min() < 20  # unlit zone: mean grey ~5-20 of 255
    assert means.min() > 2  # but not black: ambient + noise
    assert means.max() > 60  # lit zone


def test_moved_wall_second_visit():
    a = make_site(3, config=SMALL)
    b = make_site(3, moved_wall_offset_m=0.1, config=SMALL)
    assert a.triangles.shape == b.triangles.shape
    np.testing.assert_array_equal(a.triangles, b.triangles)
    moved = np.unique(a.triangles[a.part_triangles("moved_wall")])
    assert len(moved) > 0
    diff = b.vertices - a.vertices
    np.testing.assert_allclose(diff[moved], np.tile([0.0, 0.1, 0.0], (len(moved), 1)), atol=1e-12)
    rest = np.setdiff1d(np.arange(len(a.vertices)), moved)
    np.testing.assert_array_equal(diff[rest], 0.0)
    assert b.moved_wall_box[0][1] - a.moved_wall_box[0][1] == pytest.approx(0.1)


def test_site_deterministic_and_seed_dependent():
    a, b, c = make_site(5, config=SMALL), make_site(5, config=SMALL), make_site(6, config=SMALL)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.tri_material, b.tri_material)
    assert a.vertices.shape != c.vertices.shape or not np.allclose(a.vertices, c.vertices)
    names = set(a.part_names)
    for part in ("floor", "ceiling", "partition", "column", "stairs", "ramp", "scaffold", "rebar", "moved_wall",
                 "marking"):
        assert part in names, part
    assert len(a.lamps) == 4


def test_render_deterministic_given_seed(site):
    r = Renderer(site, d435_intrinsics(96, 72), shadow_size=32)
    ts, T, _ = robot_poses(site.loop_xy, 30, seed=0)
    x = r.render(T[5], ts[5], np.random.default_rng([0, 11, 5]))
    y = r.render(T[5], ts[5], np.random.default_rng([0, 11, 5]))
    z = r.render(T[5], ts[5], np.random.default_rng([1, 11, 5]))
    np.testing.assert_array_equal(x["color_u8"], y["color_u8"])
    np.testing.assert_array_equal(x["depth_m"], y["depth_m"])
    assert not np.array_equal(x["color_u8"], z["color_u8"])
    assert x["color_u8"].shape == (72, 96, 3) and x["color_u8"].dtype == np.uint8
    assert x["depth_m"].dtype == np.float32


def test_site_config_validation():
    with pytest.raises(ValueError):
        make_site(0, config=SiteConfig(size=(5.0, 5.0)))
    with pytest.raises(ValueError):
        make_site(0, moved_wall_offset_m=3.0)


def test_lamp_flicker_modulates_lit_zone_only_when_enabled():
    from dataclasses import replace

    base = replace(SMALL, flicker=0.3)
    s_on, s_off = make_site(0, config=base), make_site(0, config=SMALL)
    K = d435_intrinsics(80, 60)
    cam = CameraModel(sensor=DarkenParams(poisson=False, read_noise_e=0.0, vignetting=0.0))
    ts, T, _ = robot_poses(s_on.loop_xy, 300, seed=0)
    pose = T[0]  # in the lit bay
    on = Renderer(s_on, K, cam, shadow_size=32)
    off = Renderer(s_off, K, cam, shadow_size=32)
    times = np.arange(12) / 30.0
    m_on = np.array([on.radiance(pose, t)[0].mean() for t in times])
    m_off = np.array([off.radiance(pose, t)[0].mean() for t in times])
    assert np.ptp(m_off) == 0.0
    assert np.ptp(m_on) / m_on.mean() > 0.1  # 100 Hz flicker sampled at 30 Hz beats visibly


def test_gt_mesh_has_no_unobservable_faces(site):
    n = site.triangle_normals()
    valid = site.valid_triangles()
    c = site.vertices[site.triangles].mean(1)
    H = site.config.height
    L, W = site.config.size
    down_on_floor = valid & (n[:, 2] < -0.99) & (np.abs(c[:, 2]) < 1e-9)
    up_at_ceiling = valid & (n[:, 2] > 0.99) & (np.abs(c[:, 2] - H) < 1e-9)
    outside = valid & (((n[:, 1] < -0.99) & (c[:, 1] < -0.2)) | ((n[:, 1] > 0.99) & (c[:, 1] > W + 0.2))
                       | ((n[:, 0] < -0.99) & (c[:, 0] < -0.2)) | ((n[:, 0] > 0.99) & (c[:, 0] > L + 0.2)))
    assert not down_on_floor.any() and not up_at_ceiling.any() and not outside.any()
    # while the faces a camera inside sees are there: floor top, ceiling underside, inner wall faces
    assert (valid & (n[:, 2] > 0.99) & (np.abs(c[:, 2]) < 1e-9)).any()
    assert (valid & (n[:, 2] < -0.99) & (np.abs(c[:, 2] - H) < 1e-9)).any()
    assert (valid & (n[:, 1] > 0.99) & (np.abs(c[:, 1]) < 1e-9)).any()


@pytest.mark.slow
def test_default_site_is_trackable_by_klt():
    """Enough texture for a KLT front end in most views; lit frames track well, dark ones worse."""
    from lowlight_mapper.bench.synth import _auto_exposed, _klt_stats

    site = make_site(0)
    r = Renderer(site, d435_intrinsics(320, 240), shadow_size=256)
    ts, T, _ = robot_poses(site.loop_xy, 300, seed=0)
    raw_lit, raw_dark, clean, counts = [], [], [], []
    for i in range(0, 299, 15):
        a, b = (r.render(T[k], ts[k], index=k) for k in (i, i + 1))
        ga, gb = (x["color_u8"].mean(axis=2).astype(np.uint8) for x in (a, b))
        corners, surv = _klt_stats([ga, gb])
        (raw_dark if ga.mean() < 20 else raw_lit).append(surv[0])
        c, s = _klt_stats([_auto_exposed(a["linear"]), _auto_exposed(b["linear"])])
        counts.append(c[0])
        clean.append(s[0])
    assert min(counts) >= 30 and np.median(counts) >= 80  # texture in every view (320x240), plenty in most
    assert raw_dark and raw_lit
    assert np.mean(clean) > 0.75
    assert np.mean(raw_lit) > 0.75
    assert np.mean(raw_dark) < np.mean(raw_lit)


def _exact_irradiance(r, T, time_s=0.0):
    """Per-pixel reference: every lamp's irradiance at the hit point with one exact shadow ray each."""
    import open3d as o3d

    t, pid, d = r.cast(T)
    hit = np.isfinite(t)
    p = (d * np.where(hit, t, 0.0)).T.astype(np.float64) + T[:3, 3]
    n = r.site.triangle_normals()[r._tri_index[np.where(hit, pid, 0).astype(np.int64)]]
    n *= np.where((n * d.T).sum(1) > 0, -1.0, 1.0)[:, None]  # the side the camera sees
    E = np.full((len(t), 3), r.site.config.ambient)
    gains = r.lamp_gains(time_s)
    for lamp, g in zip(r.site.lamps, gains):
        L = np.asarray(lamp.position) - p
        dist = np.linalg.norm(L, axis=1)
        Ld = L / dist[:, None]
        w = np.clip((n * Ld).sum(1), 0, None) / dist**2
        cs = -(Ld @ np.asarray(lamp.direction))
        w *= np.clip((cs - lamp.cos_outer) / (lamp.cos_inner - lamp.cos_outer), 0, 1) ** 2
        w *= np.clip(1 - (dist / lamp.range_m) ** 4, 0, 1) ** 2
        if r.shadows:
            o = p + n * 2e-3 + Ld * 1e-3
            th = r.scene.cast_rays(o3d.core.Tensor(np.hstack([o, Ld]).astype(np.float32)))["t_hit"].numpy()
            w *= th >= dist * 0.98 - 0.04
        E += (w * g)[:, None] * np.asarray(lamp.intensity)
    E[~hit] = 0.0
    return E, hit


def test_baked_light_maps_match_per_pixel_lighting(site):
    """The light maps reproduce the lamps' exact per-pixel irradiance; with shadows, up to soft texel-wide edges."""
    K = d435_intrinsics(160, 120)
    ts, T, _ = robot_poses(site.loop_xy, 300, seed=0)
    no_shadow = Renderer(site, K, shadows=False, shadow_size=256)  # 8 cm texels
    shadowed = Renderer(site, K, shadow_size=512)  # 4 cm texels
    for i in (0, 90, 210):
        ref, hit = _exact_irradiance(no_shadow, T[i])
        E = no_shadow.irradiance(T[i])
        rel = np.abs(E - ref).sum(1)[hit] / ref.sum(1)[hit]
        assert np.median(rel) < 1e-3 and np.percentile(rel, 99) < 0.03  # bilinear over smooth fall-off
        ref_s, _ = _exact_irradiance(shadowed, T[i])
        Es = shadowed.irradiance(T[i])
        assert np.abs(Es - ref_s).mean() < 0.03 * ref_s.mean()  # only shadow edges differ
        assert np.median(np.abs(Es - ref_s).sum(1)[hit] / ref_s.sum(1)[hit]) < 1e-3
        # and the shadows are there: far below the unshadowed light in some lit pixels
        assert (Es.sum(1) < 0.5 * E.sum(1))[hit].mean() > 0.02
