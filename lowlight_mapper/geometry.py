"""The one pose convention of the project, SE(3)/Sim(3) helpers, intrinsics and trajectories.

Convention: a pose is ``world_from_cam``, a 4x4 float64 matrix in metres that maps a point in
camera coordinates (OpenCV: x right, y down, z forward) to world coordinates:
``p_world = world_from_cam @ p_cam``. Its inverse is ``cam_from_world`` (what COLMAP stores).
Quaternions are written ``qx qy qz qw`` (TUM order) unless a name says ``wxyz``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from .errors import InputError

# --------------------------------------------------------------------------------------------
# Rotations and rigid transforms
# --------------------------------------------------------------------------------------------


def quat_xyzw_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions ``x y z w`` -> (..., 3, 3) rotation matrices (normalised first)."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) quaternions ``x y z w`` with w >= 0."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()  # x y z w
    q[q[:, 3] < 0] *= -1
    return q.reshape(R.shape[:-2] + (4,))


def make_pose(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """Build a 4x4 transform from a 3x3 rotation and a translation (identity where omitted)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transform(s) (..., 4, 4) without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def so3_exp(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) or (N, 3) -> rotation matrix (3, 3) or (N, 3, 3) (Rodrigues).

    One vector (the trackers' Gauss-Newton steps) takes the closed form here (~3 us instead of
    ~50 us through scipy); stacks go through scipy.
    """
    w = np.asarray(rotvec, dtype=np.float64)
    if w.shape != (3,):
        from scipy.spatial.transform import Rotation

        return Rotation.from_rotvec(w).as_matrix()
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    th2 = x * x + y * y + z * z
    if th2 < 1e-16:  # second-order series: exact to double precision below 1e-8 rad
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = th2 ** 0.5
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    # R = I + a [w]x + b [w]x^2
    return np.array([[1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
                     [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
                     [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)]])


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) -> rotation vector (..., 3)."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_rotvec().reshape(R.shape[:-2] + (3,))


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Angle of rotation(s) in degrees."""
    R = np.asarray(R, dtype=np.float64)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 (rigid or similarity) transform to (N, 3) points."""
    points = np.asarray(points, dtype=np.float64)
    return points @ T[:3, :3].T + T[:3, 3]


@dataclass(frozen=True)
class Sim3:
    """Similarity ``x -> s * R @ x + t`` (used for trajectory alignment)."""

    s: float = 1.0
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.s * self.R
        T[:3, 3] = self.t
        return T

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        return self.s * np.asarray(points) @ self.R.T + self.t

    def apply_poses(self, world_from_cam: np.ndarray) -> np.ndarray:
        """Map poses (N,4,4) into the aligned frame; rotation stays orthonormal, scale hits positions."""
        out = np.array(world_from_cam, dtype=np.float64, copy=True)
        out[..., :3, :3] = self.R @ out[..., :3, :3]
        out[..., :3, 3] = self.s * np.einsum("ij,...j->...i", self.R, out[..., :3, 3]) + self.t
        return out

    def inverse(self) -> "Sim3":
        Rinv = self.R.T
        return Sim3(1.0 / self.s, Rinv, -(Rinv @ self.t) / self.s)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares similarity (Umeyama 1991) with ``dst ~ s R src + t``; (N, 3) each, N >= 3."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama needs two (N, 3) arrays, got {src.shape} and {dst.shape}")
    n = src.shape[0]
    if n < 3:
        raise ValueError(f"umeyama needs at least 3 point pairs, got {n}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / n
    U, d, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    if with_scale:
        var_s = (xs**2).sum() / n
        s = float(np.trace(np.diag(d) @ S) / var_s) if var_s > 0 else 1.0
    else:
        s = 1.0
    t = mu_d - s * R @ mu_s
    return Sim3(s, R, t)


def interpolate_poses(times_src: np.ndarray, poses_src: np.ndarray, times_query: np.ndarray) -> np.ndarray:
    """Interpolate poses (N,4,4) at query times: linear in position, slerp in rotation.

    Queries outside ``[times_src[0], times_src[-1]]`` are clamped to the end poses.
    """
    from scipy.spatial.transform import Rotation, Slerp

    times_src = np.asarray(times_src, dtype=np.float64)
    tq = np.clip(np.asarray(times_query, dtype=np.float64), times_src[0], times_src[-1])
    slerp = Slerp(times_src, Rotation.from_matrix(poses_src[:, :3, :3]))
    out = np.tile(np.eye(4), (len(tq), 1, 1))
    out[:, :3, :3] = slerp(tq).as_matrix()
    for k in range(3):
        out[:, k, 3] = np.interp(tq, times_src, poses_src[:, k, 3])
    return out


# --------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels with optional OpenCV radial-tangential distortion.

    ``dist`` is ``(k1, k2, p1, p2[, k3])`` as in OpenCV / EuRoC ``radial-tangential``; empty when
    the images are already undistorted.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = ()

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def has_distortion(self) -> bool:
        return any(abs(d) > 0 for d in self.dist)

    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the image resized by ``factor`` (pixel-centre convention)."""
        return Intrinsics(
            int(round(self.width * factor)),
            int(round(self.height * factor)),
            self.fx * factor,
            self.fy * factor,
            (self.cx + 0.5) * factor - 0.5,
            (self.cy + 0.5) * factor - 0.5,
            self.dist,
        )

    def undistorted(self) -> "Intrinsics":
        return Intrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy, ())

    def to_dict(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "dist": list(self.dist),
        }

    @staticmethod
    def from_dict(d: dict) -> "Intrinsics":
        return Intrinsics(
            int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]), float(d["cx"]), float(d["cy"]),
            tuple(float(x) for x in d.get("dist", ())),
        )

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera points -> (N, 2) pixels (no distortion applied)."""
        p = np.asarray(points_cam, dtype=np.float64)
        z = p[:, 2]
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)

    def backproject(self, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """(N, 2) pixels and (N,) depths (z, metres) -> (N, 3) camera points."""
        uv = np.asarray(uv, dtype=np.float64)
        z = np.asarray(depth_m, dtype=np.float64)
        x = (uv[:, 0] - self.cx) / self.fx * z
        y = (uv[:, 1] - self.cy) / self.fy * z
        return np.stack([x, y, z], axis=1)


# --------------------------------------------------------------------------------------------
# Trajectories
# --------------------------------------------------------------------------------------------


@dataclass
class Trajectory:
    """Timestamped poses: ``timestamps`` (N,) float64 seconds, ``world_from_cam`` (N, 4, 4)."""

    timestamps: np.ndarray
    world_from_cam: np.ndarray

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.world_from_cam = np.asarray(self.world_from_cam, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.timestamps) != len(self.world_from_cam):
            raise ValueError(
                f"trajectory has {len(self.timestamps)} timestamps but {len(self.world_from_cam)} poses"
            )

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def positions_xyz(self) -> np.ndarray:
        return self.world_from_cam[:, :3, 3]

    @property
    def orientations_quat_xyzw(self) -> np.ndarray:
        return matrix_to_quat_xyzw(self.world_from_cam[:, :3, :3])

    def subset(self, idx: np.ndarray) -> "Trajectory":
        return Trajectory(self.timestamps[idx], self.world_from_cam[idx])

    def transformed(self, sim3: Sim3) -> "Trajectory":
        return Trajectory(self.timestamps.copy(), sim3.apply_poses(self.world_from_cam))

    def path_length(self) -> float:
        p = self.positions_xyz
        return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0

    # ---- files -------------------------------------------------------------------------------
    @staticmethod
    def read_tum(path: str | Path, allow_empty: bool = False) -> "Trajectory":
        """Read ``timestamp tx ty tz qx qy qz qw`` lines ('#' comments, commas or spaces).

        A file without poses is an error unless ``allow_empty`` (then an empty trajectory: a stage's
        output for a recording where tracking never started)."""
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "trajectory file not found")
        rows = []
        with open(path, "r", encoding="utf-8", errors="replace") as f:
            for lineno, line in enumerate(f, 1):
                s = line.strip()
                if not s or s.startswith("#"):
                    continue
                parts = s.replace(",", " ").split()
                if len(parts) < 8:
                    raise InputError(path, f"line {lineno}: expected 8 values 't tx ty tz qx qy qz qw', got {len(parts)}")
                try:
                    rows.append([float(x) for x in parts[:8]])
                except ValueError:
                    raise InputError(path, f"line {lineno}: not a number in {s[:60]!r}") from None
        if not rows:
            if allow_empty:
                return Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
            raise InputError(path, "no poses in trajectory file")
        a = np.asarray(rows)
        if not np.all(np.isfinite(a)):
            raise InputError(path, "non-finite values in trajectory")
        if np.any(np.diff(a[:, 0]) < 0):
            bad = int(np.argmax(np.diff(a[:, 0]) < 0)) + 1
            raise InputError(path, f"timestamps out of order at pose {bad + 1}")
        q = a[:, 4:8]
        norms = np.linalg.norm(q, axis=1)
        if np.any(norms < 1e-6):
            raise InputError(path, "zero-length quaternion")
        T = np.tile(np.eye(4), (len(a), 1, 1))
        T[:, :3, :3] = quat_xyzw_to_matrix(q)
        T[:, :3, 3] = a[:, 1:4]
        return Trajectory(a[:, 0], T)

    def write_tum(self, path: str | Path, header: str | None = None) -> Path:
        """Write TUM format atomically (temporary file then rename)."""
        path = Path(path)
        q = self.orientations_quat_xyzw
        p = self.positions_xyz
        lines = []
        if header:
            lines += [f"# {h}" for h in header.splitlines()]
        lines.append("# timestamp tx ty tz qx qy qz qw  (world_from_cam, metres)")
        for t, xyz, qq in zip(self.timestamps, p, q):
            lines.append(
                f"{t:.9f} {xyz[0]:.9f} {xyz[1]:.9f} {xyz[2]:.9f} {qq[0]:.9f} {qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f}"
            )
        tmp = path.with_name(path.name + ".tmp")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text("\n".join(lines) + "\n")
        tmp.replace(path)
        return path


def associate_timestamps(t_a: np.ndarray, t_b: np.ndarray, max_diff: float = 0.02, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Greedy one-to-one nearest-timestamp association (as TUM's associate.py).

    Returns index arrays ``(ia, ib)`` sorted by ``t_a`` with ``|t_a[ia] - (t_b[ib] + offset)| < max_diff``.
    """
    t_a = np.asarray(t_a, dtype=np.float64)
    t_b = np.asarray(t_b, dtype=np.float64) + offset
    if len(t_a) == 0 or len(t_b) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    # candidate pairs: for each a, the nearest b on either side; and vice versa
    cand = []
    jb = np.searchsorted(t_b, t_a)
    for i, j in enumerate(jb):
        for jj in (j - 1, j):
            if 0 <= jj < len(t_b):
                d = abs(t_a[i] - t_b[jj])
                if d < max_diff:
                    cand.append((d, i, jj))
    ia_near = np.searchsorted(t_a, t_b)
    for j, i in enumerate(ia_near):
        for ii in (i - 1, i):
            if 0 <= ii < len(t_a):
                d = abs(t_a[ii] - t_b[j])
                if d < max_diff:
                    cand.append((d, ii, j))
    cand.sort()
    used_a, used_b, pairs = set(), set(), []
    for d, i, j in cand:
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        pairs.append((i, j))
    pairs.sort()
    if not pairs:
        return np.zeros(0, int), np.zeros(0, int)
    a = np.asarray(pairs)
    return a[:, 0], a[:, 1]


def stack_poses(poses: Iterable[np.ndarray]) -> np.ndarray:
    return np.stack([np.asarray(p, dtype=np.float64) for p in poses], axis=0)
