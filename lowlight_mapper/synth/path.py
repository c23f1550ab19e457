"""The robot's path through the site and the camera poses along it.

The path is a periodic cubic spline through the site's loop waypoints, re-parametrised by arc
length and driven at a speed that varies smoothly (+-15 %) around a mean chosen so that the
requested number of frames covers at least one lap (clamped to 0.3-1.0 m/s); longer recordings
go round again (revisits). The camera sits at robot height looking along the direction of travel
with a mild pitch down and slow yaw/pitch/roll sway, as a camera on a wheeled or legged robot.
Poses are ``world_from_cam`` (OpenCV axes: x right, y down, z forward) in the site's z-up world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PathConfig:
    """How the robot moves and where its camera looks."""

    rate_hz: float = 30.0  # camera frame rate
    speed_mps: float | None = None  # mean speed; None = one lap in the recording, clamped to [0.3, 1.0]
    camera_height_m: float = 0.75  # camera above the floor
    pitch_deg: float = -6.0  # mean pitch (negative = looking down)
    sway_deg: float = 3.0  # amplitude of the slow yaw sway
    pitch_sway_deg: float = 1.5
    roll_sway_deg: float = 0.8
    bob_m: float = 0.008  # vertical bob amplitude
    start_fraction: float = 0.85  # where on the loop the recording starts (0-1; 0.85: in the lit bay)


class LoopPath:
    """Arc-length parametrised closed spline through ``waypoints`` (K, 2)."""

    def __init__(self, waypoints: np.ndarray):
        from scipy.interpolate import CubicSpline

        w = np.asarray(waypoints, np.float64)
        closed = np.vstack([w, w[:1]])
        chord = np.r_[0, np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))]
        self._spline = CubicSpline(chord, closed, bc_type="periodic")
        s = np.linspace(0, chord[-1], 4000)
        d = np.linalg.norm(self._spline(s, 1), axis=1)
        arc = np.r_[0, np.cumsum((d[1:] + d[:-1]) / 2 * np.diff(s))]
        self.length = float(arc[-1])
        self._arc, self._s = arc, s

    def _param(self, arc_m: np.ndarray) -> np.ndarray:
        a = np.mod(arc_m, self.length)
        return np.interp(a, self._arc, self._s)

    def position(self, arc_m: np.ndarray) -> np.ndarray:
        return self._spline(self._param(np.asarray(arc_m, np.float64)))

    def heading(self, arc_m: np.ndarray) -> np.ndarray:
        d = self._spline(self._param(np.asarray(arc_m, np.float64)), 1)
        return np.arctan2(d[..., 1], d[..., 0])


def camera_rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N,) yaw/pitch/roll (radians; yaw about world z, pitch up positive) -> (N, 3, 3) world_from_cam rotations."""
    yaw, pitch, roll = (np.atleast_1d(np.asarray(a, np.float64)) for a in (yaw, pitch, roll))
    f = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], axis=-1)
    up = np.array([0.0, 0.0, 1.0])
    right = np.cross(f, up)
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(f, right)
    # roll about the forward axis
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right_r = c * right + s * down
    down_r = -s * right + c * down
    return np.stack([right_r, down_r, f], axis=-1)  # columns: cam x, y, z in world


def robot_poses(waypoints: np.ndarray, n_frames: int, cfg: PathConfig | None = None,
                seed: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
    """Camera poses along the loop.

    Returns:
        timestamps (N,) seconds from 0, world_from_cam (N, 4, 4), mean speed in m/s.
    """
    cfg = cfg or PathConfig()
    rng = np.random.default_rng([seed, 3])
    path = LoopPath(waypoints)
    n = int(n_frames)
    t = np.arange(n) / cfg.rate_hz
    duration = max(n / cfg.rate_hz, 1e-6)
    v = cfg.speed_mps if cfg.speed_mps is not None else float(np.clip(path.length / duration, 0.3, 1.0))
    # smooth speed variation: integrate v * (1 + 0.15 sin) with a random phase
    ph = rng.uniform(0, 2 * np.pi)
    wv = 2 * np.pi / 7.0
    arc = v * t + v * 0.15 / wv * (np.cos(ph) - np.cos(wv * t + ph)) + cfg.start_fraction * path.length
    xy = path.position(arc)
    heading = path.heading(arc)
    p = rng.uniform(0, 2 * np.pi, 4)
    yaw = heading + np.radians(cfg.sway_deg) * np.sin(2 * np.pi * 0.23 * t + p[0])
    pitch = np.radians(cfg.pitch_deg) + np.radians(cfg.pitch_sway_deg) * np.sin(2 * np.pi * 0.31 * t + p[1])
    roll = np.radians(cfg.roll_sway_deg) * np.sin(2 * np.pi * 0.17 * t + p[2])
    z = cfg.camera_height_m + cfg.bob_m * np.sin(2 * np.pi * 1.6 * t + p[3])
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = camera_rotation(yaw, pitch, roll)
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = xy[:, 0], xy[:, 1], z
    return t, T, v
