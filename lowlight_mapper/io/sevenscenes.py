"""Microsoft 7-Scenes-style frame folders.

``frame-NNNNNN.color.{png,jpg}``, ``frame-NNNNNN.depth.png`` (uint16 millimetres, 0 = invalid),
``frame-NNNNNN.pose.txt`` (4x4 camera-to-world = ``world_from_cam``), ``camera-intrinsics.txt``
(3x3 K). Optional, written by this project: ``timestamps.txt`` (one time in seconds per frame);
otherwise frame times are ``index / reader.rate_hz`` (default 30 Hz, Kinect v1).

Colour and depth cameras differ in the real dataset (the file's K, fx = 585, is the depth
camera's; colour is commonly fx = 525, 2.5 cm along +x). With ``reader.register_depth`` (default)
and a colour camera that differs from the depth camera (``camera.fx/fy/cx/cy`` vs
``camera.depth_*`` or the file's K, and ``camera.depth_to_color_x_m``), depth is reprojected into
the colour camera (nearest surface wins) and ground-truth poses, which are of the depth camera,
are moved to the colour camera. With nothing in the recipe both cameras use the file's K.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import Intrinsics, Trajectory, make_pose
from .base import Frame, Sequence
from .common import camera_intrinsics, check_increasing, image_size, read_image, select_indices, sidecar_groundtruth

log = logging.getLogger(__name__)

WRITTEN_MARKER = "depth-registered-to-color.txt"  # written beside the frames by write_sevenscenes_folder
_FRAME_RE = re.compile(r"^frame-(\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)
DEPTH_SCALE = 0.001


def read_intrinsics_txt(path: Path, width: int, height: int) -> Intrinsics:
    try:
        K = np.loadtxt(path, ndmin=2)
    except (ValueError, OSError) as e:
        raise InputError(path, f"not a 3x3 matrix ({e})") from None
    if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(path, f"expected a 3x3 intrinsics matrix with positive focal lengths, got shape {K.shape}")
    return Intrinsics(width, height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))


def read_pose_txt(path: Path) -> np.ndarray:
    try:
        T = np.loadtxt(path, ndmin=2)
    except (ValueError, OSError) as e:
        raise InputError(path, f"not a 4x4 matrix ({e})") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(path, f"expected a finite 4x4 pose, got shape {T.shape}")
    # KinectFusion poses are stored in single precision and drift off SO(3) by ~1e-4: project
    # the rotation back onto SO(3) (nearest rotation, SVD) so every pose is rigid
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        raise InputError(path, "pose rotation is a reflection (determinant < 0)")
    T = T.copy()
    T[:3, :3] = R
    T[3] = (0.0, 0.0, 0.0, 1.0)
    return T


def register_depth(depth_m: np.ndarray, K_depth: Intrinsics, K_color: Intrinsics,
                   color_from_depth: np.ndarray, compiled: bool = True) -> np.ndarray:
    """Reproject a depth map (metres) from the depth camera into the colour camera.

    Forward splatting to the nearest colour pixel with a z-buffer (the nearest surface wins);
    pixels nothing lands on are 0. Returns (H_c, W_c) float32 metres. ``compiled``: one pass of the
    numba kernel (:func:`.kernels.register_depth_into`, bit-identical, ~1.5 ms for 640x480);
    False (or without numba): the numpy version (~20-25 ms).
    """
    if compiled:
        try:
            from .kernels import register_depth_into
        except ImportError:  # numba is a dependency; the numpy path still works without it
            compiled = False
    if compiled:
        f = np.float32
        R = np.ascontiguousarray(color_from_depth[:3, :3], dtype=np.float32)
        t = np.ascontiguousarray(color_from_depth[:3, 3], dtype=np.float32)
        out = np.zeros((K_color.height, K_color.width), np.float32)
        return register_depth_into(np.ascontiguousarray(depth_m, dtype=np.float32), f(1.0 / K_depth.fx),
                                   f(1.0 / K_depth.fy), f(K_depth.cx), f(K_depth.cy), R, t,
                                   bool(np.allclose(R, np.eye(3), atol=0)), f(K_color.fx), f(K_color.fy),
                                   f(K_color.cx), f(K_color.cy), out)
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u].astype(np.float32)
    hc, wc = K_color.height, K_color.width
    out = np.zeros(hc * wc, np.float32)
    if len(z) == 0:
        return out.reshape(hc, wc)
    x = (u.astype(np.float32) - np.float32(K_depth.cx)) * np.float32(1.0 / K_depth.fx) * z
    y = (v.astype(np.float32) - np.float32(K_depth.cy)) * np.float32(1.0 / K_depth.fy) * z
    R = color_from_depth[:3, :3].astype(np.float32)
    t = color_from_depth[:3, 3].astype(np.float32)
    if np.allclose(R, np.eye(3), atol=0):
        xc, yc, zc = x + t[0], y + t[1], z + t[2]
    else:
        xc = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
        yc = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
        zc = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
    front = zc > 1e-6
    inv = np.float32(1.0) / np.where(front, zc, np.float32(1.0))
    uc = np.rint(np.float32(K_color.fx) * xc * inv + np.float32(K_color.cx)).astype(np.int64)
    vc = np.rint(np.float32(K_color.fy) * yc * inv + np.float32(K_color.cy)).astype(np.int64)
    ok = front & (uc >= 0) & (uc < wc) & (vc >= 0) & (vc < hc)
    lin = vc[ok] * wc + uc[ok]
    zc = zc[ok]
    out[lin] = zc  # one arbitrary winner per pixel ...
    multi = np.bincount(lin, minlength=hc * wc)[lin] > 1
    if np.any(multi):  # ... then the nearest where several land on one pixel
        lm = lin[multi]
        out[lm] = np.inf
        np.minimum.at(out, lm, zc[multi])
    return out.reshape(hc, wc)


class SevenScenesSequence(Sequence):
    format = "7scenes"
    sensor = "rgbd"
    partial_random_access = True  # one PNG per stream: depth alone skips the colour JPEG/PNG

    def __init__(self, path: str | Path, recipe=None):
        root = Path(path)
        reader = recipe.reader if recipe is not None else None
        camera = recipe.camera if recipe is not None else None
        ids, color_paths = [], {}
        for p in root.iterdir():
            m = _FRAME_RE.match(p.name)
            if m:
                i = int(m.group(1))
                if i in color_paths:
                    raise InputError(p, f"frame {i} has more than one colour image")
                color_paths[i] = p
                ids.append(i)
        if not ids:
            raise InputError(root, "no frame-NNNNNN.color.{png,jpg} files")
        ids.sort()
        n_all = len(ids)
        ts_file = root / "timestamps.txt"
        if ts_file.is_file():
            try:
                t_all = np.loadtxt(ts_file, ndmin=1, comments="#").reshape(-1)
            except ValueError as e:
                raise InputError(ts_file, f"not a list of numbers ({e})") from None
            if len(t_all) != n_all:
                raise InputError(ts_file, f"{len(t_all)} timestamps for {n_all} frames")
            check_increasing(t_all, ts_file)
        else:
            rate = float(reader.rate_hz) if reader is not None and reader.rate_hz else 30.0
            t_all = np.asarray(ids, dtype=np.float64) / rate
        sel = select_indices(n_all, reader)
        if len(sel) == 0:
            raise InputError(root, "no frames selected (check reader.start/stop/stride)")
        self._ids = [ids[i] for i in sel]
        self._color = [color_paths[i] for i in self._ids]
        self._source_index = sel
        w, h = image_size(self._color[0])
        kfile = root / "camera-intrinsics.txt"
        K_file = read_intrinsics_txt(kfile, w, h) if kfile.is_file() else None
        # depth camera: camera.depth_* over the file's K; colour camera: camera.fx.. over the file's K
        if K_file is None and (camera is None or camera.fx is None):
            raise InputError(kfile, "camera-intrinsics.txt not found and no camera.fx in the recipe")
        K_color = camera_intrinsics(K_file, camera, w, h, root, "7-Scenes")
        dfx = getattr(camera, "depth_fx", None) if camera is not None else None
        base_d = K_file if K_file is not None else K_color
        K_depth = Intrinsics(w, h,
                             float(dfx) if dfx is not None else base_d.fx,
                             float(camera.depth_fy) if camera is not None and camera.depth_fy is not None
                             else (float(dfx) if dfx is not None else base_d.fy),
                             float(camera.depth_cx) if camera is not None and camera.depth_cx is not None else base_d.cx,
                             float(camera.depth_cy) if camera is not None and camera.depth_cy is not None else base_d.cy)
        baseline = float(camera.depth_to_color_x_m) if camera is not None else 0.0
        if (root / WRITTEN_MARKER).is_file():
            # written by this project (``write_sevenscenes_folder``): depth is already in the colour
            # camera of camera-intrinsics.txt and the poses are the colour camera's; registering again
            # would move depth and truth a second time
            K_depth = K_file if K_file is not None else K_color
            baseline = 0.0
            log.info("%s: depth already registered to colour (%s): not registered again", root, WRITTEN_MARKER)
        differs = (K_depth.undistorted() != K_color.undistorted()) or baseline != 0.0
        self.registered = bool((reader.register_depth if reader is not None else True) and differs)
        # colour camera centre sits at +baseline along the depth camera's x axis
        self._depth_from_color = make_pose(t=[baseline, 0.0, 0.0])
        self._color_from_depth = make_pose(t=[-baseline, 0.0, 0.0])
        self.K_depth = K_depth
        self._have_depth = (root / f"frame-{self._ids[0]:06d}.depth.png").is_file()
        if not self._have_depth:
            self.sensor = "mono"
            self.registered = False
        super().__init__(root, K_color, t_all[sel], ("color", "depth") if self._have_depth else ("color",))
        self.depth_scale = float(reader.depth_scale) if reader is not None and reader.depth_scale else DEPTH_SCALE
        # ground truth: pose files (depth camera) -> colour camera when registering
        poses, have = [], []
        for i in self._ids:
            pf = root / f"frame-{i:06d}.pose.txt"
            if pf.is_file():
                T = read_pose_txt(pf)
                if self.registered:
                    T = T @ self._depth_from_color
                poses.append(T)
                have.append(True)
            else:
                poses.append(None)
                have.append(False)
        self._gt = poses
        if any(have):
            idx = np.flatnonzero(have)
            self.groundtruth = Trajectory(self.timestamps[idx], np.stack([poses[i] for i in idx]))
        _, self.gt_mesh_path = sidecar_groundtruth(root)
        self.extra = {"depth_intrinsics": K_depth.to_dict(), "depth_registered": self.registered,
                      "depth_to_color_x_m": baseline}

    def iter_frames(self, indices=None, color: bool = True, depth: bool = True, depth_as_u16: bool = False):
        """Frames ``indices`` (default: all; ascending) decoding only the streams asked for.

        ``color=False`` yields frames without colour and grey (depth only: the track stage with an
        enhanced FrameStore, the refine stage's depth reads), ``depth=False`` skips the depth PNG
        and its registration (the enhance stage). ``depth_as_u16`` is a hint this reader ignores
        (registered depth is metres).
        """
        n = len(self)
        pos = range(n) if indices is None else sorted({int(i) for i in indices})
        for p in pos:
            if not 0 <= p < n:
                raise IndexError(f"frame index {p} out of range (0..{n - 1})")
            yield self._load(p, color=color, depth=depth)

    def _load(self, index: int, color: bool = True, depth: bool = True) -> Frame:
        i = self._ids[index]
        k = self.intrinsics
        meta = {"source_index": int(self._source_index[index]), "frame_id": i}
        rgb = None
        if color:
            rgb = read_image(self._color[index], "color")
            if rgb.shape[:2] != (k.height, k.width):
                raise InputError(self._color[index], f"image is {rgb.shape[1]}x{rgb.shape[0]}, expected {k.width}x{k.height}")
        if not self._have_depth or not depth:
            return Frame(index, float(self.timestamps[index]), k, color_u8=rgb, world_from_cam_gt=self._gt[index],
                         meta=meta)
        dpath = self.path / f"frame-{i:06d}.depth.png"
        d = read_image(dpath, "depth")
        if d.shape != (self.K_depth.height, self.K_depth.width):
            raise InputError(dpath, f"depth image is {d.shape[1]}x{d.shape[0]} but the colour image is {k.width}x{k.height}")
        depth_m = d.astype(np.float32) * np.float32(self.depth_scale)
        if self.registered:
            depth_m = register_depth(depth_m, self.K_depth, k, self._color_from_depth)
        return Frame(index, float(self.timestamps[index]), k, color_u8=rgb, depth_m=depth_m,
                     world_from_cam_gt=self._gt[index], meta=meta)


def write_sevenscenes_folder(frames, out_dir: Path, intrinsics: Intrinsics, progress_desc: str = "write 7scenes",
                             n_frames: int | None = None) -> int:
    """Write ``frame-NNNNNN.{color.png,depth.png,pose.txt}``, ``camera-intrinsics.txt``, ``timestamps.txt``.

    Depth is stored in millimetres; poses (``world_from_cam_gt``) where the frame has one. The
    written intrinsics are those of the (registered) images, so reading back needs no recipe.
    """
    import cv2

    from ..progress import progress
    from .bag import depth_m_to_u16

    out_dir.mkdir(parents=True, exist_ok=True)
    k = intrinsics
    np.savetxt(out_dir / "camera-intrinsics.txt", k.K, fmt="%.18e")
    (out_dir / WRITTEN_MARKER).write_text(
        "# lowlight_mapper: depth.png is in the colour camera of camera-intrinsics.txt and pose.txt are that\n"
        "# camera's poses; readers must not register depth into the colour camera again\n")
    times, n, last_t = [], 0, None
    for f in progress(frames, total=n_frames, desc=progress_desc):
        t = float(f.timestamp)
        if last_t is not None and t <= last_t:
            raise InputError(out_dir, f"frame {f.index}: timestamp {t:.9f} not after the previous one")
        last_t = t
        img = f.color_u8 if f.color_u8 is not None else f.grey_u8
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        stem = out_dir / f"frame-{n:06d}"
        if not cv2.imwrite(str(stem) + ".color.png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
            raise OSError(f"could not write {stem}.color.png")
        if f.depth_m is not None:  # monocular input: no depth files (the reader then says "mono")
            cv2.imwrite(str(stem) + ".depth.png", depth_m_to_u16(f.depth_m, DEPTH_SCALE),
                        [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if f.world_from_cam_gt is not None:
            np.savetxt(str(stem) + ".pose.txt", np.asarray(f.world_from_cam_gt, dtype=np.float64), fmt="%.18e")
        times.append(t)
        n += 1
    (out_dir / "timestamps.txt").write_text("# frame times, seconds (lowlight_mapper)\n"
                                            + "".join(f"{t:.9f}\n" for t in times))
    return n
