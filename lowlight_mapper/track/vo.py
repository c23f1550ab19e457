"""Shared pieces of the back ends: per-frame results, keyframes, seeded PnP with a motion prior.

A back end (``rgbd.RGBDTracker``, ``mono.MonoTracker``) takes frames one at a time through
``process(index, timestamp, grey_u8, depth_m) -> FrameResult`` and keeps keyframes; every frame
gets a status (``tracked``, ``relocalised``, ``lost``, ``new_segment``) and never raises for a bad
frame.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from ..geometry import Intrinsics, invert_pose, rotation_angle_deg
from .config import TrackConfig
from .klt import make_frontend

log = logging.getLogger(__name__)

STATUSES = ("tracked", "relocalised", "lost", "new_segment")


@dataclass
class FrameResult:
    """What the tracker says about one frame (one row of ``frames.csv``)."""

    index: int
    timestamp: float
    status: str
    segment: int
    keyframe: bool
    corners: int  # live tracks after replenishment
    tracked: int  # tracks that came from the previous frame
    inliers: int  # PnP inliers (or ICP-matched points / 10 when depth carried the pose; see source)
    parallax_px: float  # median parallax against the last keyframe
    ms: float
    world_from_cam: np.ndarray | None = None
    source: str = ""  # pnp | icp | reloc-pnp | reloc-icp | init | ""


@dataclass
class Keyframe:
    """A keyframe: pose, the live tracks there (ids, pixels, depth) and what relocalisation needs."""

    frame_index: int
    timestamp: float
    segment: int
    world_from_cam: np.ndarray
    ids: np.ndarray  # (N,) track ids observed here
    uv: np.ndarray  # (N, 2)
    depth_m: np.ndarray  # (N,) 0 = none
    grey: np.ndarray | None = None  # kept for the recent keyframes only (relocalisation)
    depth_image: np.ndarray | None = None  # RGB-D: kept for ICP against this keyframe
    cloud: object = None  # lazily built ICP target
    extra: dict = field(default_factory=dict)


_RNG = np.random.default_rng(0)


def seed_rng(seed: int) -> None:
    """Seed the randomness of the next RANSAC calls.

    OpenCV's RANSAC (solvePnPRansac, findEssentialMat) draws from its own fixed-seed generator,
    so ``cv2.setRNGSeed`` alone leaves it deterministic; the correspondences are therefore also
    shuffled with this seeded generator before each call, which changes the minimal samples.
    """
    import cv2

    global _RNG
    cv2.setRNGSeed(int(seed) & 0x7FFFFFFF)
    _RNG = np.random.default_rng(int(seed) & 0x7FFFFFFFFFFF)


def shuffled(*arrays: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """A seeded permutation and the arrays permuted by it (see :func:`seed_rng`)."""
    perm = _RNG.permutation(len(arrays[0]))
    return perm, [np.ascontiguousarray(a[perm]) for a in arrays]


def reprojection_errors(K: np.ndarray, cam_from_world: np.ndarray, obj: np.ndarray, img: np.ndarray) -> np.ndarray:
    """Pixel errors of world points ``obj`` (N, 3) projected with ``cam_from_world``; inf behind the camera."""
    pc = obj @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[:, 0] / z + K[0, 2]
        v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    e = np.hypot(u - img[:, 0], v - img[:, 1])
    e[~(z > 1e-6)] = np.inf
    e[~np.isfinite(e)] = np.inf
    return e


def _to_rt(cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    rvec, _ = cv2.Rodrigues(cam_from_world[:3, :3])
    return rvec.reshape(3, 1).astype(np.float64), cam_from_world[:3, 3].reshape(3, 1).astype(np.float64)


def _from_rt(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    import cv2

    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, np.float64).reshape(3)
    return T


def solve_pnp(K: np.ndarray, obj: np.ndarray, img: np.ndarray, cfg: TrackConfig,
              prior_world_from_cam: np.ndarray | None = None) -> tuple[np.ndarray | None, np.ndarray]:
    """Robust absolute pose: PnP RANSAC (EPnP samples) and the motion prior compete, LM refines.

    Returns (world_from_cam or None, inlier mask over the correspondences).
    """
    import cv2

    n = len(obj)
    none = (None, np.zeros(n, bool))
    if n < 6:
        return none
    obj = np.ascontiguousarray(obj, np.float64)
    img = np.ascontiguousarray(img, np.float64)
    thr = cfg.ransac_threshold_px
    best_T, best_in = None, np.zeros(n, bool)
    if prior_world_from_cam is not None:
        Tp = invert_pose(prior_world_from_cam)
        inl = reprojection_errors(K, Tp, obj, img) < 2.0 * thr
        if inl.sum() >= 6:
            best_T, best_in = Tp, inl
    _, (obj_s, img_s) = shuffled(obj, img)
    try:
        ok, rvec, tvec, idx = cv2.solvePnPRansac(obj_s, img_s, K, None, iterationsCount=cfg.ransac_iterations,
                                                 reprojectionError=thr, confidence=0.999,
                                                 flags=cv2.SOLVEPNP_EPNP)
    except cv2.error:
        ok, idx = False, None
    if ok and idx is not None and len(idx) >= 6:
        Tr = _from_rt(rvec, tvec)
        inl = reprojection_errors(K, Tr, obj, img) < thr
        if inl.sum() > best_in.sum():
            best_T, best_in = Tr, inl
    if best_T is None:
        return none
    T = best_T
    inl = best_in
    for _ in range(2):
        if inl.sum() < 6:
            return none
        rvec, tvec = _to_rt(T)
        try:
            rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
        except cv2.error:
            return none
        T = _from_rt(rvec, tvec)
        inl = reprojection_errors(K, T, obj, img) < thr
    if inl.sum() < 6 or not np.all(np.isfinite(T)):
        return none
    return invert_pose(T), inl


def refine_pose_rgbd(K: np.ndarray, obj: np.ndarray, img: np.ndarray, depth_m: np.ndarray,
                     world_from_cam: np.ndarray, depth_weight: float = 1.0, depth_sigma: tuple = (0.003, 0.0015),
                     huber_px: float = 1.5, iterations: int = 5) -> np.ndarray:
    """Motion-only refinement on reprojection AND measured depth (the RGB-D analogue of stereo BA).

    Residuals per correspondence: the reprojection error (u, v) in pixels, and, where the frame's
    own depth ``depth_m[i] > 0`` at the tracked pixel, the depth error ``(z_pred - d) / sigma(d)``
    with the Kinect-like noise ``sigma(d) = a + b d^2`` (``depth_sigma``, metres) scaled to pixel
    units (one pixel of reprojection ~ one sigma of depth) and by ``depth_weight``. PnP constrains
    the motion along the optical axis weakly (a small change of the projected spread); the depth
    term fixes it with the frame's own depth. Gauss-Newton with Huber weights on a left
    perturbation of ``cam_from_world``. Returns the refined ``world_from_cam`` (the input when the
    system is degenerate).
    """
    from ..geometry import make_pose, so3_exp

    T = invert_pose(world_from_cam)  # cam_from_world
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    has_d = depth_m > 0
    sig = depth_sigma[0] + depth_sigma[1] * np.square(depth_m)
    wd = np.where(has_d, depth_weight / np.maximum(sig, 1e-6), 0.0)
    for _ in range(iterations):
        pc = obj @ T[:3, :3].T + T[:3, 3]
        z = pc[:, 2]
        if np.any(z <= 1e-6):
            break
        iz = 1.0 / z
        ru = fx * pc[:, 0] * iz + cx - img[:, 0]
        rv = fy * pc[:, 1] * iz + cy - img[:, 1]
        rz = (z - depth_m) * wd
        # d pc / d xi (left perturbation, xi = (omega, v)) = [-[pc]x | I], chained through the
        # projection: rows of d(u, v)/d xi and d z/d xi written out
        x, y = pc[:, 0], pc[:, 1]
        iz2 = iz * iz
        xy = x * y * iz2
        Ju = np.empty((len(z), 6))
        Ju[:, 0] = -fx * xy
        Ju[:, 1] = fx * (1.0 + x * x * iz2)
        Ju[:, 2] = -fx * y * iz
        Ju[:, 3] = fx * iz
        Ju[:, 4] = 0.0
        Ju[:, 5] = -fx * x * iz2
        Jv = np.empty((len(z), 6))
        Jv[:, 0] = -fy * (1.0 + y * y * iz2)
        Jv[:, 1] = fy * xy
        Jv[:, 2] = fy * x * iz
        Jv[:, 3] = 0.0
        Jv[:, 4] = fy * iz
        Jv[:, 5] = -fy * y * iz2
        Jz = np.zeros((len(z), 6))
        Jz[:, 0] = wd * y
        Jz[:, 1] = -wd * x
        Jz[:, 5] = wd
        e = np.sqrt(ru * ru + rv * rv)
        w = np.where(e < huber_px, 1.0, huber_px / np.maximum(e, 1e-9))
        wz = np.where(np.abs(rz) < huber_px, 1.0, huber_px / np.maximum(np.abs(rz), 1e-9)) * has_d
        Juw, Jvw, Jzw = Ju * w[:, None], Jv * w[:, None], Jz * wz[:, None]
        H = Juw.T @ Ju + Jvw.T @ Jv + Jzw.T @ Jz
        g = Juw.T @ ru + Jvw.T @ rv + Jzw.T @ rz
        try:
            dx = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        if not np.all(np.isfinite(dx)):
            break
        T = make_pose(so3_exp(dx[:3]), dx[3:]) @ T
        if np.linalg.norm(dx) < 1e-7:
            break
    return invert_pose(T)


def motion_too_large(a: np.ndarray, b: np.ndarray, max_m: float, max_deg: float = 30.0) -> bool:
    d = invert_pose(a) @ b
    return bool(np.linalg.norm(d[:3, 3]) > max_m or rotation_angle_deg(d[:3, :3]) > max_deg)


class TrackerBase:
    """Front end, keyframes, statuses and segments; back ends fill in the geometry."""

    mode = "?"
    #: the back end estimates the pose from the tracked corners while the front end's detection of new
    #: corners runs in a worker thread (``KLTFrontEnd.track(defer_detection=True)``); it calls
    #: ``self.fe.complete()`` before it uses the full set
    defer_detection = False

    def __init__(self, cfg: TrackConfig, intrinsics: Intrinsics):
        self.cfg = cfg
        self.intr = intrinsics
        self.K = intrinsics.K
        self.fe = make_frontend(cfg, self.mode)
        self.keyframes: list[Keyframe] = []
        self.segment = -1
        self.last_pose: np.ndarray | None = None  # pose of the last frame that had one
        self.velocity = np.eye(4)  # prev_from_cur motion of the last tracked step
        self.lost_count = 0
        self.results: list[FrameResult] = []
        self._last_obs_ids = np.zeros(0, np.int64)
        self._last_obs_uv = np.zeros((0, 2))

    # ---- helpers -----------------------------------------------------------------------------
    def begin_frame(self, index: int, timestamp: float, grey: np.ndarray):
        """Seed RANSAC for this frame, run the front end; return its tracks and ``done(...)``,
        which records the frame's :class:`FrameResult` (with the time since this call)."""
        import time

        t0 = time.perf_counter()
        seed_rng(self.cfg.seed * 1000003 + index)
        tr = self.fe.track(grey, defer_detection=True) if self.defer_detection else self.fe.track(grey)

        def done(status, pose, keyframe=False, inliers=0, parallax=0.0, source=""):
            self.fe.complete()  # a deferred detection belongs to this frame's counts
            r = FrameResult(index, timestamp, status, self.segment, keyframe, len(self.fe.ids), tr.n_tracked, inliers,
                            parallax, (time.perf_counter() - t0) * 1000.0, pose, source)
            self.results.append(r)
            return r

        return tr, done

    def predicted_pose(self) -> np.ndarray | None:
        if self.last_pose is None:
            return None
        return self.last_pose @ self.velocity

    def parallax(self, tracks_ids: np.ndarray, tracks_uv: np.ndarray) -> tuple[float, float]:
        """(median parallax px, share of the last keyframe's tracks still alive)."""
        if not self.keyframes or self.keyframes[-1].segment != self.segment:
            return 0.0, 0.0
        kf = self.keyframes[-1]
        if len(kf.ids) == 0:
            return 0.0, 0.0
        common, ia, ib = np.intersect1d(tracks_ids, kf.ids, assume_unique=True, return_indices=True)
        if len(common) == 0:
            return float("inf"), 0.0
        par = float(np.median(np.linalg.norm(tracks_uv[ia] - kf.uv[ib], axis=1)))
        return par, len(common) / len(kf.ids)

    def recent_keyframes(self, n: int) -> list[Keyframe]:
        return [kf for kf in self.keyframes[::-1] if kf.segment == self.segment][:n]

    def accept_pose(self, pose: np.ndarray) -> None:
        if self.last_pose is not None:
            self.velocity = invert_pose(self.last_pose) @ pose
        self.last_pose = pose

    def mark_lost(self) -> None:
        self.velocity = np.eye(4)
        self.lost_count += 1

    def release_images(self, keep: int) -> None:
        """Keep grey/depth images only for the ``keep`` most recent keyframes (bounded memory)."""
        for kf in self.keyframes[:-keep]:
            kf.grey = None
            kf.depth_image = None
            kf.cloud = None

    @property
    def scale_note(self) -> str:
        return "metric" if self.mode == "rgbd" else "arbitrary (monocular: scale is not observable)"
