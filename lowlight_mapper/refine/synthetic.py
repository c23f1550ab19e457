"""Synthetic track folders with known truth: a textured room, a camera walk, KLT-like tracks, VO drift.

Used by the refine tests and benchmarks so refinement can be measured without a tracker:

* the scene is a closed box room whose six walls carry a procedural grey texture (noise at several
  scales plus rectangles), so ORB/SIFT find features and revisits look alike;
* the camera walks a closed loop (a wobbly ellipse) and goes past its start, so the end revisits
  the beginning: the case loop closure is for;
* tracks are wall points projected into the keyframes with pixel noise; a point keeps its track id
  only over consecutive keyframes that see it (as KLT), so a revisit starts new tracks;
* the VO poses accumulate drift (rotation and translation noise with a bias per step, scale drift
  in monocular mode); ``breaks`` cut the walk into segments whose VO restarts at the identity.

:func:`make_synthetic_track` returns a :class:`SyntheticTrack`; :meth:`SyntheticTrack.write` writes
the track folder (contract of ``20_track/``) and optionally a FrameStore of rendered keyframes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..geometry import Intrinsics, Trajectory, invert_pose, make_pose, so3_exp
from .trackdir import TrackData, write_track_dir


@dataclass
class Room:
    """Axis-aligned box ``[-half, half]`` with one texture per wall (uint8, tiled every ``period_m``)."""

    half: np.ndarray
    textures: list[np.ndarray]
    period_m: float = 6.0

    def render(self, intr: Intrinsics, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray-cast ``(grey_u8, depth_m)`` of the room seen from a pose (no occlusion: the room is convex)."""
        u, v = np.meshgrid(np.arange(intr.width, dtype=np.float64), np.arange(intr.height, dtype=np.float64))
        rays_cam = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1).reshape(-1, 3)
        R, c = world_from_cam[:3, :3], world_from_cam[:3, 3]
        d = rays_cam @ R.T
        best_t = np.full(len(d), np.inf)
        best_w = np.zeros(len(d), np.int64)
        with np.errstate(divide="ignore", invalid="ignore"):
            for w in range(6):
                axis, sign = w // 2, (1.0 if w % 2 else -1.0)
                t = (sign * self.half[axis] - c[axis]) / d[:, axis]
                ok = (t > 1e-6) & (t < best_t)
                best_t[ok] = t[ok]
                best_w[ok] = w
        p = c + d * best_t[:, None]
        grey = np.zeros(len(d))
        for w in range(6):
            m = best_w == w
            if not np.any(m):
                continue
            axis = w // 2
            a, b = [k for k in range(3) if k != axis]
            tex = self.textures[w]
            n = tex.shape[0]
            x = (p[m, a] / self.period_m % 1.0) * n
            y = (p[m, b] / self.period_m % 1.0) * n
            x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
            fx, fy = x - x0, y - y0
            x0 %= n
            y0 %= n
            x1, y1 = (x0 + 1) % n, (y0 + 1) % n
            grey[m] = ((1 - fx) * (1 - fy) * tex[y0, x0] + fx * (1 - fy) * tex[y0, x1]
                       + (1 - fx) * fy * tex[y1, x0] + fx * fy * tex[y1, x1])
        shape = (intr.height, intr.width)
        return np.clip(grey, 0, 255).astype(np.uint8).reshape(shape), best_t.reshape(shape).astype(np.float32)


def make_room(seed: int = 0, half=(4.0, 1.5, 3.0), tex_size: int = 512) -> Room:
    import cv2

    rng = np.random.default_rng(seed)
    textures = []
    for _ in range(6):
        img = np.zeros((tex_size, tex_size), np.float32)
        for sigma, amp in ((1.0, 0.5), (3.0, 1.0), (9.0, 1.5)):
            n = rng.normal(0, 1, (tex_size, tex_size)).astype(np.float32)
            n = cv2.GaussianBlur(n, (0, 0), sigma, borderType=cv2.BORDER_REFLECT101)
            img += amp * n / (n.std() + 1e-9)
        for _ in range(40):  # posters / crates: sharp-edged rectangles
            x, y = rng.integers(0, tex_size - 40, 2)
            w, h = rng.integers(8, 40, 2)
            img[y:y + h, x:x + w] += rng.uniform(-3, 3)
        img = (img - img.mean()) / (img.std() + 1e-9)
        textures.append(np.clip(128 + 45 * img, 0, 255).astype(np.float32))
    return Room(np.asarray(half, np.float64), textures)


def loop_walk(n_frames: int, laps: float = 1.15, radius=(2.2, 1.6), seed: int = 0) -> np.ndarray:
    """(n, 4, 4) world_from_cam along a wobbly ellipse, looking outward-forward; ``laps`` > 1 revisits the start."""
    rng = np.random.default_rng(seed + 101)
    s = np.linspace(0.0, 2 * np.pi * laps, n_frames)
    ph = rng.uniform(0, 2 * np.pi, 3)
    pos = np.stack([radius[0] * np.cos(s), 0.15 * np.sin(3 * s + ph[0]), radius[1] * np.sin(s)], 1)
    poses = np.zeros((n_frames, 4, 4))
    for i, (si, p) in enumerate(zip(s, pos)):
        yaw = si + np.pi / 2 - 0.9 + 0.15 * np.sin(2 * si + ph[1])  # heading along the walk, turned outward
        pitch = 0.1 * np.sin(5 * si + ph[2])
        fwd = np.array([np.cos(yaw) * np.cos(pitch), np.sin(pitch), np.sin(yaw) * np.cos(pitch)])
        down = np.array([0.0, 1.0, 0.0])
        x = np.cross(down, fwd)
        x /= np.linalg.norm(x)
        y = np.cross(fwd, x)
        poses[i] = make_pose(np.stack([x, y, fwd], 1), p)
    return poses


@dataclass
class SyntheticTrack:
    data: TrackData
    groundtruth: Trajectory  # every frame
    kf_world_from_cam_gt: np.ndarray
    room: Room
    points_world: np.ndarray

    def write(self, out_dir: str | Path, frames_dir: str | Path | None = None) -> Path:
        """Write the track folder and (with ``frames_dir``) a FrameStore of rendered keyframes."""
        out = write_track_dir(self.data, out_dir)
        self.groundtruth.write_tum(Path(out) / "groundtruth.tum")
        if frames_dir is not None:
            from ..io.framestore import FrameStore

            ts = dict(zip(self.data.frame_index.tolist(), self.data.frame_timestamp.tolist()))
            with FrameStore(frames_dir) as fs:
                for f, T in zip(self.data.kf_frames, self.kf_world_from_cam_gt):
                    grey, _ = self.room.render(self.data.intrinsics, T)
                    fs.write(int(f), ts[int(f)], grey)
        return out


@dataclass
class _RenderedFrame:
    index: int
    timestamp: float
    grey_u8: np.ndarray
    depth_m: np.ndarray


class RenderedRGBD:
    """The synthetic walk as a random-access RGB-D recording (what ``refine_stage`` reads as ``seq``): frame ``f``
    ray-cast at its true pose, depth with Kinect-like noise (std ``depth_noise_z2 x z^2`` metres, fixed seed per
    frame); only what refinement reads (``grey_u8``, ``depth_m``) is there."""

    has_depth = True
    random_access = True

    def __init__(self, syn: "SyntheticTrack", depth_noise_z2: float = 0.0015, seed: int = 0):
        self.syn = syn
        self.intrinsics = syn.data.intrinsics
        self.depth_noise_z2 = depth_noise_z2
        self.seed = seed
        self.groundtruth = syn.groundtruth

    def __len__(self) -> int:
        return len(self.syn.groundtruth)

    def __getitem__(self, f: int) -> _RenderedFrame:
        f = int(f)
        if not 0 <= f < len(self):
            raise IndexError(f)
        grey, depth = self.syn.room.render(self.intrinsics, self.syn.groundtruth.world_from_cam[f])
        rng = np.random.default_rng((self.seed, f))
        depth = depth + rng.normal(0.0, 1.0, depth.shape).astype(np.float32) * np.float32(self.depth_noise_z2) * depth ** 2
        return _RenderedFrame(f, float(self.syn.groundtruth.timestamps[f]), grey, depth.astype(np.float32))

    def close(self) -> None:
        pass


def _noise_pose(rng, rot_sigma, trans_sigma, rot_bias, trans_bias) -> np.ndarray:
    return make_pose(so3_exp(rng.normal(0, rot_sigma, 3) + rot_bias), rng.normal(0, trans_sigma, 3) + trans_bias)


def make_synthetic_track(
    n_frames: int = 240,
    kf_every: int = 3,
    mode: str = "rgbd",
    seed: int = 0,
    laps: float = 1.15,
    intrinsics: Intrinsics | None = None,
    n_points: int = 5000,
    max_tracks: int = 200,
    pixel_noise: float = 0.5,
    drift_rot_deg: float = 0.08,
    drift_trans: float = 0.004,
    depth_noise: float = 0.005,
    mono_scale: float = 0.6,
    breaks: tuple[int, ...] = (),
    lost_frames: int = 4,
    rate_hz: float = 30.0,
) -> SyntheticTrack:
    """A synthetic track folder's content with known truth (see the module docstring).

    ``drift_rot_deg`` / ``drift_trans`` (metres) are per-frame noise std; a bias of half that size
    per frame (yaw and forward) makes the drift systematic, as a real VO's.
    """
    rng = np.random.default_rng(seed)
    intr = intrinsics or Intrinsics(320, 240, 260.0, 260.0, 159.5, 119.5)
    room = make_room(seed)
    gt = loop_walk(n_frames, laps=laps, seed=seed)
    ts = np.arange(n_frames) / rate_hz + 1000.0
    # ---- segments and lost frames ------------------------------------------------------------
    seg = np.zeros(n_frames, np.int64)
    status = np.array(["tracked"] * n_frames, dtype=object)
    status[0] = "new_segment"
    lost = np.zeros(n_frames, bool)
    for k, b in enumerate(sorted(breaks), 1):
        lost[b:b + lost_frames] = True
        seg[b:] = k
        status[b:b + lost_frames] = "lost"
        if b + lost_frames < n_frames:
            status[b + lost_frames] = "new_segment"
    # ---- VO with drift ------------------------------------------------------------------------
    rot_sig = np.radians(drift_rot_deg)
    rot_bias = np.array([0.0, 0.5 * rot_sig, 0.0])
    trans_bias = np.array([0.0, 0.0, 0.5 * drift_trans])
    vo = np.zeros_like(gt)
    prev = None
    scale = mono_scale if mode == "mono" else 1.0
    for i in range(n_frames):
        if lost[i]:
            prev = None
            continue
        if prev is None:  # a new segment's VO starts at the identity (its own frame)
            vo[i] = np.eye(4) if i > 0 else gt[0]
            prev = i
            continue
        rel = invert_pose(gt[prev]) @ gt[i]
        rel = rel @ _noise_pose(rng, rot_sig, drift_trans, rot_bias, trans_bias)
        if mode == "mono":
            rel[:3, 3] *= 1.0 + rng.normal(0, 0.003) + 0.001  # slow scale drift
        vo[i] = vo[prev] @ rel
        prev = i
    if mode == "mono":  # arbitrary scale of the whole VO (each segment around its own origin)
        for s in np.unique(seg):
            m = (seg == s) & ~lost
            if np.any(m):
                o = vo[np.argmax(m), :3, 3].copy()
                vo[m, :3, 3] = o + (vo[m, :3, 3] - o) * scale
    # ---- keyframes ----------------------------------------------------------------------------
    kf = [i for i in range(0, n_frames) if not lost[i] and (i % kf_every == 0 or status[i] == "new_segment")]
    kf = np.array(sorted(set(kf)), np.int64)
    # ---- points on the walls and observations -------------------------------------------------
    half = room.half
    areas = np.array([4 * half[1] * half[2], 4 * half[1] * half[2], 4 * half[0] * half[2], 4 * half[0] * half[2],
                      4 * half[0] * half[1], 4 * half[0] * half[1]])
    wall = rng.choice(6, n_points, p=areas / areas.sum())
    pts = rng.uniform(-half, half, (n_points, 3))
    for w in range(6):
        m = wall == w
        pts[m, w // 2] = (1.0 if w % 2 else -1.0) * half[w // 2]
    last_seen = np.full(n_points, -10)
    track_of = np.full(n_points, -1)
    next_track = 0
    obs_kf, obs_track, obs_uv, obs_depth = [], [], [], []
    margin = 4
    for k, f in enumerate(kf):
        cfw = invert_pose(gt[f])
        pc = pts @ cfw[:3, :3].T + cfw[:3, 3]
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = intr.project(pc)
        vis = (z > 0.2) & (uv[:, 0] >= margin) & (uv[:, 0] < intr.width - margin) & \
              (uv[:, 1] >= margin) & (uv[:, 1] < intr.height - margin)
        ids = np.nonzero(vis)[0]
        # keep alive tracks first (as KLT does), fill up with new ones to max_tracks
        alive = ids[last_seen[ids] == k - 1]
        new = ids[last_seen[ids] != k - 1]
        if len(alive) > max_tracks:
            alive = rng.choice(alive, max_tracks, replace=False)
        n_new = max(0, max_tracks - len(alive))
        new = rng.choice(new, min(n_new, len(new)), replace=False) if len(new) else new
        for p in new:
            track_of[p] = next_track
            next_track += 1
        sel = np.concatenate([alive, new]).astype(np.int64)
        last_seen[sel] = k
        obs_kf.append(np.full(len(sel), k))
        obs_track.append(track_of[sel])
        obs_uv.append(uv[sel] + rng.normal(0, pixel_noise, (len(sel), 2)))
        if mode == "rgbd":
            obs_depth.append(z[sel] * (1 + rng.normal(0, depth_noise, len(sel))))
        else:
            obs_depth.append(np.zeros(len(sel)))
    has_pose = ~lost
    data = TrackData(
        intrinsics=intr, mode=mode, kf_frames=kf, kf_segment=seg[kf], kf_world_from_cam=vo[kf],
        obs_kf=np.concatenate(obs_kf).astype(np.int64), obs_track=np.concatenate(obs_track).astype(np.int64),
        obs_uv=np.concatenate(obs_uv), obs_depth_m=np.concatenate(obs_depth),
        trajectory=Trajectory(ts[has_pose], vo[has_pose]), frame_index=np.arange(n_frames, dtype=np.int64),
        frame_timestamp=ts, frame_segment=seg, frame_status=status.astype(str),
    )
    return SyntheticTrack(data, Trajectory(ts, gt), gt[kf], room, pts)
