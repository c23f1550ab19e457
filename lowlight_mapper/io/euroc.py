"""EuRoC MAV ASL folders: ``mav0/cam0`` (and ``cam1``), ``state_groundtruth_estimate0``.

Intrinsics and radial-tangential distortion come from ``camN/sensor.yaml``; with
``reader.undistort`` (default) images are undistorted to the same pinhole K (then
``intrinsics.dist`` is empty). Ground truth (``data.csv``: ``t_ns, p_RS_R xyz, q_RS wxyz, ...``,
the body/IMU frame in the world) becomes camera poses with the camera's ``T_BS``
(``world_from_cam = world_from_body @ body_from_cam``), interpolated at frame times.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import yaml

from ..errors import InputError
from ..geometry import Intrinsics, Trajectory, quat_xyzw_to_matrix
from .base import Frame, Sequence
from .common import camera_intrinsics, check_increasing, gt_interpolated, read_image, select_indices

log = logging.getLogger(__name__)


def find_mav0(path: Path) -> Path | None:
    path = Path(path)
    if (path / "mav0").is_dir():
        return path / "mav0"
    if path.name == "mav0" and path.is_dir():
        return path
    if (path / "cam0" / "data.csv").is_file():
        return path
    return None


def read_sensor_yaml(path: Path) -> dict:
    if not path.is_file():
        raise InputError(path, "sensor.yaml not found")
    text = "\n".join(line for line in path.read_text(errors="replace").splitlines() if not line.startswith("%"))
    try:
        d = yaml.safe_load(text) or {}
    except yaml.YAMLError:
        raise InputError(path, "not valid YAML") from None
    if not isinstance(d, dict):
        raise InputError(path, "expected a YAML mapping")
    return d


def sensor_intrinsics(path: Path) -> tuple[Intrinsics, np.ndarray]:
    """(Intrinsics with distortion, body_from_cam 4x4) from an EuRoC camera ``sensor.yaml``."""
    d = read_sensor_yaml(path)
    try:
        fu, fv, cu, cv = (float(x) for x in d["intrinsics"])
        w, h = (int(x) for x in d["resolution"])
    except (KeyError, TypeError, ValueError):
        raise InputError(path, "needs 'intrinsics: [fu, fv, cu, cv]' and 'resolution: [w, h]'") from None
    model = str(d.get("camera_model", "pinhole"))
    if model != "pinhole":
        raise InputError(path, f"camera_model {model!r} not supported (pinhole only)")
    dist_model = str(d.get("distortion_model", "radial-tangential"))
    dist = tuple(float(x) for x in d.get("distortion_coefficients", []) or [])
    if dist and dist_model not in ("radial-tangential", "radtan", "plumb_bob"):
        raise InputError(path, f"distortion_model {dist_model!r} not supported (radial-tangential only)")
    T = np.eye(4)
    tbs = d.get("T_BS")
    if tbs is not None:
        try:
            T = np.asarray(tbs["data"], dtype=np.float64).reshape(4, 4)
        except (KeyError, TypeError, ValueError):
            raise InputError(path, "T_BS must have 16 values in 'data'") from None
    return Intrinsics(w, h, fu, fv, cu, cv, dist), T


def read_groundtruth_csv(path: Path) -> Trajectory:
    """EuRoC ``state_groundtruth_estimate0/data.csv`` -> body poses (world_from_body)."""
    try:
        a = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
    except ValueError as e:
        raise InputError(path, f"not a numeric CSV ({e})") from None
    if a.shape[1] < 8 or len(a) == 0:
        raise InputError(path, f"expected at least 8 columns 't_ns,px,py,pz,qw,qx,qy,qz', got {a.shape[1]}")
    t = a[:, 0] / 1e9
    check_increasing(t, path)
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = quat_xyzw_to_matrix(a[:, [5, 6, 7, 4]])
    T[:, :3, 3] = a[:, 1:4]
    return Trajectory(t, T)


class EurocSequence(Sequence):
    format = "euroc"
    sensor = "mono"

    def __init__(self, path: str | Path, recipe=None):
        reader = recipe.reader if recipe is not None else None
        camera = recipe.camera if recipe is not None else None
        mav0 = find_mav0(Path(path))
        if mav0 is None:
            raise InputError(path, "not an EuRoC folder (no mav0/cam0/data.csv)")
        cam = reader.euroc_camera if reader is not None else "cam0"
        cdir = mav0 / cam
        csv = cdir / "data.csv"
        if not csv.is_file():
            raise InputError(csv, f"camera {cam!r} not found")
        t_ns, names = [], []
        with open(csv, encoding="utf-8", errors="replace") as f:
            for lineno, line in enumerate(f, 1):
                s = line.strip()
                if not s or s.startswith("#"):
                    continue
                parts = [p.strip() for p in s.split(",")]
                try:
                    t_ns.append(int(parts[0]))
                except ValueError:
                    raise InputError(csv, f"line {lineno}: timestamp is not an integer (ns): {parts[0][:30]!r}") from None
                names.append(parts[1] if len(parts) > 1 else f"{parts[0]}.png")
        if not t_ns:
            raise InputError(csv, "no images listed")
        t_all = np.asarray(t_ns, dtype=np.int64)
        check_increasing(t_all.astype(np.float64), csv)
        sel = select_indices(len(t_all), reader)
        if len(sel) == 0:
            raise InputError(path, "no frames selected (check reader.start/stop/stride)")
        self._files = [cdir / "data" / names[i] for i in sel]
        self._t_ns = t_all[sel]
        self._source_index = sel
        K_raw, body_from_cam = sensor_intrinsics(cdir / "sensor.yaml")
        K_raw = camera_intrinsics(K_raw, camera, K_raw.width, K_raw.height, cdir, "EuRoC")
        self.undistort = bool((reader.undistort if reader is not None else True) and K_raw.has_distortion)
        self.raw_intrinsics = K_raw
        super().__init__(mav0.parent if (Path(path) / "mav0").is_dir() else Path(path),
                         K_raw.undistorted() if self.undistort else K_raw, self._t_ns / 1e9, ("grey",))
        self.body_from_cam = body_from_cam
        self._maps = None
        self._gt_per_frame = [None] * len(self)
        gt_csv = mav0 / "state_groundtruth_estimate0" / "data.csv"
        if gt_csv.is_file():
            body = read_groundtruth_csv(gt_csv)
            cams = Trajectory(body.timestamps, body.world_from_cam @ body_from_cam)
            self.groundtruth, self._gt_per_frame = gt_interpolated(self.timestamps, cams, max_gap=0.1)
        self.extra = {"camera": cam, "undistorted": self.undistort, "raw_intrinsics": K_raw.to_dict()}
        if (mav0 / "cam1" / "data.csv").is_file():
            self.extra["stereo"] = True

    def _undistort(self, img: np.ndarray) -> np.ndarray:
        import cv2

        if self._maps is None:
            k = self.raw_intrinsics
            self._maps = cv2.initUndistortRectifyMap(k.K, np.asarray(k.dist, dtype=np.float64), None, k.K,
                                                     (k.width, k.height), cv2.CV_32FC1)
        return cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def _load(self, index: int) -> Frame:
        p = self._files[index]
        img = read_image(p, "grey")
        k = self.intrinsics
        if img.shape != (k.height, k.width):
            raise InputError(p, f"image is {img.shape[1]}x{img.shape[0]}, sensor.yaml says {k.width}x{k.height}")
        if self.undistort:
            img = self._undistort(img)
        return Frame(index, float(self.timestamps[index]), k, grey_u8=img, world_from_cam_gt=self._gt_per_frame[index],
                     meta={"source_index": int(self._source_index[index]), "timestamp_ns": int(self._t_ns[index])})
