"""TUM RGB-D folders: ``rgb.txt``, ``depth.txt`` (optional), ``groundtruth.txt`` (optional).

Colour and depth are associated by nearest timestamp within ``reader.tum_max_dt`` (TUM's
``associate.py``: greedy, one-to-one); only associated pairs become frames when a depth list is
present. Depth PNGs are 16-bit with 5000 units per metre unless ``reader.depth_scale`` says
otherwise. TUM folders carry no intrinsics: they come from the recipe's ``camera`` section.
Ground truth is associated to frame times the same way.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import Trajectory
from .base import Frame, Sequence
from .common import (Undistorter, camera_intrinsics, check_increasing, gt_nearest, image_size, read_image,
                     select_indices, sidecar_groundtruth)

log = logging.getLogger(__name__)

TUM_DEPTH_SCALE = 1.0 / 5000.0


def read_file_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """``timestamp filename`` lines ('#' comments) -> (timestamps, names); order is checked."""
    if not path.is_file():
        raise InputError(path, "file not found")
    ts, names = [], []
    with open(path, "r", encoding="utf-8", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.replace(",", " ").split()
            if len(parts) < 2:
                raise InputError(path, f"line {lineno}: expected 'timestamp filename', got {s[:60]!r}")
            try:
                ts.append(float(parts[0]))
            except ValueError:
                raise InputError(path, f"line {lineno}: timestamp is not a number: {parts[0][:30]!r}") from None
            names.append(parts[1])
    if not ts:
        raise InputError(path, "no entries")
    t = np.asarray(ts)
    check_increasing(t, path)
    return t, names


class TumSequence(Sequence):
    format = "tum"

    def __init__(self, path: str | Path, recipe=None):
        from ..geometry import associate_timestamps

        root = Path(path)
        reader = recipe.reader if recipe is not None else None
        camera = recipe.camera if recipe is not None else None
        max_dt = reader.tum_max_dt if reader is not None else 0.02
        t_rgb, rgb = read_file_list(root / "rgb.txt")
        have_depth = (root / "depth.txt").is_file()
        if have_depth:
            t_d, dep = read_file_list(root / "depth.txt")
            ia, ib = associate_timestamps(t_rgb, t_d, max_dt)
            if len(ia) == 0:
                raise InputError(root / "depth.txt", f"no depth image within {max_dt} s of any colour image")
            items = [(float(t_rgb[i]), rgb[i], dep[j]) for i, j in zip(ia, ib)]
        else:
            items = [(float(t), n, None) for t, n in zip(t_rgb, rgb)]
        sel = select_indices(len(items), reader)
        if len(sel) == 0:
            raise InputError(root, "no frames selected (check reader.start/stop/stride)")
        self._items = [items[i] for i in sel]
        self._source_index = sel
        w, h = image_size(root / self._items[0][1])
        file_depth_scale = None
        if (camera is None or camera.fx is None) and (root / "camera.yaml").is_file():
            from ..config import load_recipe

            log.info("%s: intrinsics from camera.yaml in the folder", root)
            frag = load_recipe(root / "camera.yaml")
            camera, file_depth_scale = frag.camera, frag.reader.depth_scale
        elif (root / "camera.yaml").is_file():
            _warn_camera_yaml_overridden(root, camera, reader)
        intr = camera_intrinsics(None, camera, w, h, root, "TUM RGB-D")
        self._undistorter = None
        if intr.has_distortion and (reader.undistort if reader is not None else True):
            self._undistorter = Undistorter(intr)
            intr = intr.undistorted()
        super().__init__(root, intr, np.array([it[0] for it in self._items]), ("color", "depth") if have_depth else ("color",))
        self.sensor = "rgbd" if have_depth else "mono"
        self.depth_scale = (float(reader.depth_scale) if reader is not None and reader.depth_scale
                            else (file_depth_scale or TUM_DEPTH_SCALE))
        self._gt_per_frame = [None] * len(self)
        gt_path, mesh = sidecar_groundtruth(root)
        if gt_path is not None:
            gt = Trajectory.read_tum(gt_path)
            self.groundtruth, self._gt_per_frame = gt_nearest(self.timestamps, gt, max_dt)
        self.gt_mesh_path = mesh
        self.extra = {"associated_pairs": len(items)} if have_depth else {}
        if self._undistorter is not None:
            self.extra["undistorted"] = True

    def _load(self, index: int) -> Frame:
        t, rgb_name, depth_name = self._items[index]
        color = read_image(self.path / rgb_name, "color")
        k = self.intrinsics
        if color.shape[:2] != (k.height, k.width):
            raise InputError(self.path / rgb_name, f"image is {color.shape[1]}x{color.shape[0]}, expected {k.width}x{k.height}")
        depth_m = None
        if depth_name is not None:
            d = read_image(self.path / depth_name, "depth")
            if d.shape != color.shape[:2]:
                raise InputError(self.path / depth_name,
                                 f"depth image is {d.shape[1]}x{d.shape[0]} but the colour image is {color.shape[1]}x{color.shape[0]}")
            if self._undistorter is not None:
                d = self._undistorter.depth(d)
            depth_m = d.astype(np.float32) * np.float32(self.depth_scale)
        if self._undistorter is not None:
            color = self._undistorter.image(color)
        return Frame(index, t, k, color_u8=color, depth_m=depth_m, world_from_cam_gt=self._gt_per_frame[index],
                     meta={"source_index": int(self._source_index[index])})


def _warn_camera_yaml_overridden(root: Path, camera, reader) -> None:
    """The recipe's camera section wins over the folder's ``camera.yaml``: say so when they differ.

    ``lowlight-mapper run`` picks the ``tum_rgbd`` recipe (Freiburg 1 intrinsics and distortion) for
    every TUM folder, so a folder written by ``convert --format tum`` from another camera used to be
    read with the wrong focal length and undistorted with the wrong coefficients, silently.
    """
    from ..config import load_recipe
    from ..errors import ConfigError

    try:
        frag = load_recipe(root / "camera.yaml")
    except ConfigError as e:
        log.warning("%s: camera.yaml ignored (%s)", root, e)
        return
    fc = frag.camera
    diffs = []
    for key in ("fx", "fy", "cx", "cy"):
        a, b = getattr(fc, key), getattr(camera, key, None)
        if a is not None and b is not None and abs(float(a) - float(b)) > 1e-6:
            diffs.append(f"{key} {b:g} (camera.yaml: {a:g})")
    a_d, b_d = tuple(fc.dist or ()), tuple(getattr(camera, "dist", None) or ())
    if getattr(camera, "dist", None) is not None and a_d != b_d:
        diffs.append(f"dist {list(b_d)} (camera.yaml: {list(a_d) or 'none'})")
    file_scale = frag.reader.depth_scale or TUM_DEPTH_SCALE
    if reader is not None and reader.depth_scale and abs(reader.depth_scale - file_scale) > 1e-12:
        diffs.append(f"depth_scale {reader.depth_scale:g} (camera.yaml: {file_scale:g})")
    if diffs:
        log.warning("%s: the recipe's camera/reader settings override the folder's camera.yaml: %s; "
                    "to read the folder with its own calibration use --recipe %s", root, ", ".join(diffs),
                    root / "camera.yaml")


def write_tum_folder(frames, out_dir: Path, intrinsics, depth_scale: float = TUM_DEPTH_SCALE,
                     progress_desc: str = "write tum", n_frames: int | None = None) -> int:
    """Write frames into a TUM RGB-D folder (``rgb/``, ``depth/``, lists). Returns the frame count.

    Depth is written as 16-bit PNG with ``1 / depth_scale`` units per metre (TUM: 5000).
    Also writes ``intrinsics.json`` (not part of TUM; informative) and ``camera.yaml``, a recipe
    fragment with the ``camera`` section needed to read the folder back.
    """
    import cv2

    from ..progress import progress
    from .bag import depth_m_to_u16

    (out_dir / "rgb").mkdir(parents=True, exist_ok=True)
    rgb_lines = ["# color images", "# file: written by lowlight_mapper", "# timestamp filename"]
    depth_lines = ["# depth maps", "# file: written by lowlight_mapper", "# timestamp filename"]
    n, have_depth, last_t = 0, False, None
    for f in progress(frames, total=n_frames, desc=progress_desc):
        t = float(f.timestamp)
        if last_t is not None and t <= last_t:
            raise InputError(out_dir, f"frame {f.index}: timestamp {t:.9f} not after the previous one")
        last_t = t
        name = f"{t:.6f}"
        img = f.color_u8 if f.color_u8 is not None else f.grey_u8
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        if not cv2.imwrite(str(out_dir / "rgb" / f"{name}.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
            raise OSError(f"could not write {out_dir / 'rgb' / (name + '.png')}")
        rgb_lines.append(f"{t:.9f} rgb/{name}.png")
        if f.depth_m is not None:
            if not have_depth:
                (out_dir / "depth").mkdir(exist_ok=True)
                have_depth = True
            d = depth_m_to_u16(f.depth_m, depth_scale)
            cv2.imwrite(str(out_dir / "depth" / f"{name}.png"), d, [cv2.IMWRITE_PNG_COMPRESSION, 3])
            depth_lines.append(f"{t:.9f} depth/{name}.png")
        n += 1
    (out_dir / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    if have_depth:
        (out_dir / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    k = intrinsics
    (out_dir / "camera.yaml").write_text(
        "# recipe fragment: lowlight-mapper ... --recipe this-file (TUM folders carry no intrinsics)\n"
        f"camera:\n  fx: {k.fx!r}\n  fy: {k.fy!r}\n  cx: {k.cx!r}\n  cy: {k.cy!r}\n"
        + (f"  dist: {list(k.dist)!r}\n" if k.dist else "")
        + (f"reader:\n  depth_scale: {depth_scale!r}\n" if abs(depth_scale - TUM_DEPTH_SCALE) > 1e-15 else ""))
    return n
