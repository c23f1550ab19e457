"""Helpers shared by the readers: frame selection, intrinsics from the recipe, images, ground truth."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import InputError, MissingIntrinsicsError
from ..geometry import Intrinsics, Trajectory, associate_timestamps, interpolate_poses

log = logging.getLogger(__name__)


def select_indices(n: int, reader=None) -> np.ndarray:
    """Source indices kept by ``reader.start/stop/stride`` (a :class:`~lowlight_mapper.config.ReaderConfig`)."""
    if reader is None:
        return np.arange(n)
    check_reader(reader)
    start = 0 if reader.start is None else int(reader.start)
    stop = n if reader.stop is None else min(int(reader.stop), n)
    stride = 1 if reader.stride is None else int(reader.stride)
    return np.arange(start, max(start, stop), stride)


def check_reader(reader) -> None:
    """Raise :class:`~lowlight_mapper.errors.ConfigError` naming the key for a reader value no reader can use.

    ``stride: 0`` or ``depth_scale: 0`` used to be read as "unset" and silently replaced by the default.
    """
    from ..errors import ConfigError

    if reader is None:
        return
    checks = [("start", getattr(reader, "start", 0), lambda v: v >= 0, ">= 0"),
              ("stop", getattr(reader, "stop", None), lambda v: v >= 0, ">= 0 (or null = to the end)"),
              ("stride", getattr(reader, "stride", 1), lambda v: v >= 1, ">= 1"),
              ("depth_scale", getattr(reader, "depth_scale", None), lambda v: v > 0, "> 0 metres per unit (or null)"),
              ("rate_hz", getattr(reader, "rate_hz", None), lambda v: v > 0, "> 0 Hz (or null)"),
              ("tum_max_dt", getattr(reader, "tum_max_dt", 0.02), lambda v: v > 0, "> 0 s")]
    for key, value, ok, want in checks:
        if value is not None and not (np.isfinite(value) and ok(value)):
            raise ConfigError(f"reader.{key} must be {want}, got {value!r}")


def check_camera(camera) -> None:
    """Raise :class:`~lowlight_mapper.errors.ConfigError` for focal lengths that are not positive, or a
    principal point / distortion that is not finite (``--set camera.fx=-5`` used to be accepted)."""
    from ..errors import ConfigError

    if camera is None:
        return
    for key in ("fx", "fy", "depth_fx", "depth_fy"):
        v = getattr(camera, key, None)
        if v is not None and not (np.isfinite(v) and v > 0):
            raise ConfigError(f"camera.{key} must be > 0 pixels (or null), got {v!r}")
    for key in ("cx", "cy", "depth_cx", "depth_cy", "depth_to_color_x_m"):
        v = getattr(camera, key, None)
        if v is not None and not np.isfinite(v):
            raise ConfigError(f"camera.{key} must be a finite number, got {v!r}")
    dist = getattr(camera, "dist", None)
    if dist is not None:
        if len(dist) not in (0, 4, 5, 8, 12, 14):
            raise ConfigError(f"camera.dist must hold 4, 5, 8, 12 or 14 OpenCV coefficients (k1 k2 p1 p2 [k3 ...]), "
                              f"got {len(dist)}")
        if not all(np.isfinite(d) for d in dist):
            raise ConfigError(f"camera.dist must be finite numbers, got {list(dist)!r}")


def camera_intrinsics(base: Intrinsics | None, camera, width: int, height: int, where: Path,
                      fmt: str) -> Intrinsics:
    """Intrinsics of the file (``base``, may be None) with the recipe's ``camera`` section applied.

    Formats that carry none need at least ``camera.fx``; ``fy`` defaults to ``fx`` and the principal
    point to the image centre. Fields left ``null`` keep the file's values.
    """
    fx = getattr(camera, "fx", None) if camera is not None else None
    fy = getattr(camera, "fy", None) if camera is not None else None
    cx = getattr(camera, "cx", None) if camera is not None else None
    cy = getattr(camera, "cy", None) if camera is not None else None
    dist = getattr(camera, "dist", None) if camera is not None else None
    if base is None:
        if fx is None:
            raise MissingIntrinsicsError(where, f"{fmt} recordings carry no intrinsics: give them in the recipe "
                                    f"(camera: {{fx: ..., fy: ..., cx: ..., cy: ...}}) or with --set camera.fx=...")
        return Intrinsics(int(width), int(height), float(fx), float(fy if fy is not None else fx),
                          float(cx if cx is not None else (width - 1) / 2.0),
                          float(cy if cy is not None else (height - 1) / 2.0),
                          tuple(dist) if dist else ())
    return Intrinsics(base.width, base.height,
                      float(fx) if fx is not None else base.fx,
                      float(fy) if fy is not None else (float(fx) if fx is not None else base.fy),
                      float(cx) if cx is not None else base.cx,
                      float(cy) if cy is not None else base.cy,
                      tuple(dist) if dist is not None else base.dist)


JPEG_EXTS = (".jpg", ".jpeg")


def check_jpeg_complete(path: Path) -> None:
    """Raise :class:`InputError` when a JPEG file stops before its end-of-image marker (FF D9).

    OpenCV decodes a truncated JPEG (a copy cut short, a full SD card) without an error: libjpeg
    prints "Premature end of JPEG file" and fills the missing rows with grey, which a tracker then
    takes for a real frame. Padding after the marker (zero bytes, whitespace) is allowed.
    """
    path = Path(path)
    try:
        with open(path, "rb") as f:
            f.seek(0, 2)
            size = f.tell()
            f.seek(max(0, size - 4096))
            tail = f.read()
    except OSError as e:
        raise InputError(path, f"cannot read the image ({e.strerror or e})") from None
    if size == 0:
        raise InputError(path, "empty image file (0 bytes)")
    if not tail.rstrip(b"\x00 \t\r\n").endswith(b"\xff\xd9"):
        raise InputError(path, "truncated or corrupt JPEG (no end-of-image marker): the file was cut short")


def read_image(path: Path, mode: str) -> np.ndarray:
    """Read an image as ``"color"`` (RGB uint8), ``"grey"`` (uint8) or ``"depth"`` (uint16, unchanged)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image file not found")
    if path.suffix.lower() in JPEG_EXTS:
        check_jpeg_complete(path)
    if mode == "depth":
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(path, "unreadable or corrupt depth image")
        if img.ndim != 2 or img.dtype != np.uint16:
            raise InputError(path, f"depth image must be single-channel 16-bit, got {img.dtype} with shape {img.shape}")
        return img
    if mode == "grey":
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(path, "unreadable or corrupt image")
        if img.dtype != np.uint8:
            img = (img / 256).astype(np.uint8) if img.dtype == np.uint16 else img.astype(np.uint8)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
        return img
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "unreadable or corrupt image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file (reads it once)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "unreadable or corrupt image" if Path(path).is_file() else "image file not found")
    return int(img.shape[1]), int(img.shape[0])


def check_increasing(timestamps: np.ndarray, where: Path, what: str = "timestamps") -> None:
    t = np.asarray(timestamps, dtype=np.float64)
    if len(t) and not np.all(np.isfinite(t)):
        raise InputError(where, f"non-finite {what}")
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0)) + 1
        kind = "repeated" if d[i - 1] == 0 else "out of order"
        raise InputError(where, f"{what} {kind} at entry {i + 1} ({t[i - 1]:.6f} then {t[i]:.6f})")


def gt_nearest(frame_times: np.ndarray, gt: Trajectory, max_dt: float) -> tuple[Trajectory | None, list]:
    """Ground truth at frame times by nearest-timestamp association (TUM style).

    Returns the trajectory (frame timestamps of frames that have truth, or None) and a list with
    one pose or None per frame.
    """
    ia, ib = associate_timestamps(frame_times, gt.timestamps, max_dt)
    per_frame: list = [None] * len(frame_times)
    for i, j in zip(ia, ib):
        per_frame[int(i)] = gt.world_from_cam[int(j)]
    if len(ia) == 0:
        return None, per_frame
    return Trajectory(np.asarray(frame_times)[ia], gt.world_from_cam[ib]), per_frame


def gt_interpolated(frame_times: np.ndarray, gt: Trajectory, max_gap: float,
                    end_tol: float = 1e-3) -> tuple[Trajectory | None, list]:
    """Ground truth interpolated at frame times inside the truth's time span (gaps up to ``max_gap``).

    Frames up to ``end_tol`` seconds outside the span get the end pose.
    """
    t = np.asarray(frame_times, dtype=np.float64)
    per_frame: list = [None] * len(t)
    if len(gt) < 2:
        return gt_nearest(t, gt, max_gap)
    j = np.searchsorted(gt.timestamps, t)
    ok = (j > 0) & (j < len(gt))
    jj = np.clip(j, 1, len(gt) - 1)
    gap = gt.timestamps[jj] - gt.timestamps[jj - 1]
    ok &= gap <= max_gap
    # at the ends, up to end_tol beyond the truth (clock jitter): the end pose
    ok |= (np.abs(t - gt.timestamps[0]) <= end_tol) | (np.abs(t - gt.timestamps[-1]) <= end_tol)
    if not np.any(ok):
        return None, per_frame
    poses = interpolate_poses(gt.timestamps, gt.world_from_cam, t[ok])
    for k, i in enumerate(np.flatnonzero(ok)):
        per_frame[int(i)] = poses[k]
    return Trajectory(t[ok], poses), per_frame


def sidecar_groundtruth(recording: Path) -> tuple[Path | None, Path | None]:
    """(ground-truth TUM file, gt mesh) beside a single-file recording or inside a folder."""
    recording = Path(recording)
    if recording.is_dir():
        gt = recording / "groundtruth.txt"
        mesh = recording / "gt_mesh.ply"
    else:
        stem = recording.with_suffix("")
        gt = stem.with_name(stem.name + ".groundtruth.tum")
        mesh = stem.with_name(stem.name + ".gt_mesh.ply")
    return (gt if gt.is_file() else None), (mesh if mesh.is_file() else None)


class Undistorter:
    """Undistort images to the same pinhole K (OpenCV radial-tangential); depth by nearest neighbour."""

    def __init__(self, intrinsics: Intrinsics):
        import cv2

        k = intrinsics
        self.intrinsics = k
        self._maps = cv2.initUndistortRectifyMap(k.K, np.asarray(k.dist, dtype=np.float64), None, k.K,
                                                 (k.width, k.height), cv2.CV_32FC1)

    def image(self, img: np.ndarray) -> np.ndarray:
        import cv2

        return cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        import cv2

        return cv2.remap(depth, self._maps[0], self._maps[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
