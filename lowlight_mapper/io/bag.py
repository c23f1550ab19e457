"""RealSense ``.bag`` recordings: a ROS1 bag in the librealsense layout (file format version 4).

Reading goes through pyrealsense2 playback (not real time, so no frame is dropped), with depth
aligned to colour by ``rs.align`` when the streams differ. Writing uses the ``rosbags`` package
and produces the same topic layout the RealSense SDK records, so the files open in
pyrealsense2, the RealSense Viewer and Open3D's ``RSBagReader``:

=========================================================  =============================
topic                                                      message
=========================================================  =============================
``/file_version``                                          std_msgs/UInt32 (4)
``/device_0/info``                                         diagnostic_msgs/KeyValue (Name, Serial Number, ...)
``/device_0/sensor_0/info``                                KeyValue ``Name = Stereo Module``
``/device_0/sensor_0/option/Depth_Units/{value,description}``  std_msgs/Float32, std_msgs/String
``/device_0/sensor_0/Depth_0/info``                        realsense_msgs/StreamInfo (fps, encoding)
``/device_0/sensor_0/Depth_0/info/camera_info``            sensor_msgs/CameraInfo (K, D)
``/device_0/sensor_0/Depth_0/tf/0``                        geometry_msgs/Transform (extrinsics to group 0)
``/device_0/sensor_0/Depth_0/image/data``                  sensor_msgs/Image ``mono16`` (Z16)
``/device_0/sensor_0/Depth_0/image/metadata``              KeyValue per frame
``/device_0/sensor_1/Color_0/...``                         the same for the ``RGB Camera`` (``rgb8``; sensor_0 without depth)
``/lowlight_mapper/info``                                  std_msgs/String, JSON: time origin, frame count
=========================================================  =============================

Static messages are stamped at 1 ns (the SDK's ``TIME_MIN``), frames at
``timestamp - t0 + 1 ms`` in bag time; ``header.stamp`` holds the exact frame timestamp and
``header.seq`` the frame index, so reading back gives bit-exact images and exact timestamps.
Depth written by the project is already registered to the colour image, so both streams carry
the same intrinsics and an identity transform (``rs.align`` is then skipped: it would resample).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import Intrinsics, matrix_to_quat_xyzw
from .base import Frame, Sequence

log = logging.getLogger(__name__)

FILE_VERSION = 4
STATIC_NS = 1  # librealsense TIME_MIN: static file info
FRAME_OFFSET_NS = 1_000_000  # first frame 1 ms after the static info
DEPTH_PREFIX = "/device_0/sensor_0/Depth_0"
COLOR_PREFIX = "/device_0/sensor_1/Color_0"
INFO_TOPIC = "/lowlight_mapper/info"

_STREAM_INFO_MSG = "uint32 fps\nstring encoding\nbool is_recommended\n"


def _typestore():
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    ts.register(get_types_from_msg(_STREAM_INFO_MSG, "realsense_msgs/msg/StreamInfo"))
    return ts


def _ns_to_stamp(ns: int):
    return int(ns // 1_000_000_000), int(ns % 1_000_000_000)


class BagWriter:
    """Stream frames into a RealSense-layout ROS1 bag (use :func:`write_bag` or as a context manager).

    The file is written to ``path`` directly; :func:`lowlight_mapper.io.write.write_sequence`
    gives it a temporary name and renames it when complete.
    """

    def __init__(self, path: str | Path, intrinsics: Intrinsics, rate_hz: float = 30.0,
                 depth_scale: float = 0.001, with_depth: bool = True, with_color: bool = True,
                 extra_info: dict | None = None, depth_intrinsics: Intrinsics | None = None,
                 color_from_depth: np.ndarray | None = None):
        from rosbags.rosbag1 import Writer

        self.path = Path(path)
        self.intrinsics = intrinsics
        self.rate_hz = float(rate_hz)
        self.depth_scale = float(depth_scale)
        self.with_depth = with_depth
        self.with_color = with_color
        self.extra_info = dict(extra_info or {})
        # raw (unregistered) depth like a real camera: its own intrinsics and pose to colour
        self.depth_intrinsics = depth_intrinsics or intrinsics
        self.color_from_depth = np.eye(4) if color_from_depth is None else np.asarray(color_from_depth, np.float64)
        # sensors are numbered from 0 (playback needs contiguous indices): colour is sensor_1 beside depth
        self.color_prefix = COLOR_PREFIX if with_depth else "/device_0/sensor_0/Color_0"
        self.ts = _typestore()
        self._writer = Writer(self.path)
        # chunks stay uncompressed: pyrealsense2 2.59 rejects rosbags' LZ4 chunks
        # ("ROSLZ4_DATA_ERROR: malformed data") and crashes on its BZ2 chunks (tested)
        self._writer.open()
        self._conns: dict[str, object] = {}
        self._t0_ns: int | None = None
        self._last_ns: int | None = None
        self.n_written = 0
        self._write_static()

    # ---- low level ---------------------------------------------------------------------
    def _conn(self, topic: str, msgtype: str):
        c = self._conns.get(topic)
        if c is None:
            c = self._writer.add_connection(topic, msgtype, typestore=self.ts)
            self._conns[topic] = c
        return c

    def _put(self, topic: str, msgtype: str, msg, t_ns: int) -> None:
        self._writer.write(self._conn(topic, msgtype), int(t_ns), self.ts.serialize_ros1(msg, msgtype))

    def _keyvalue(self, topic: str, key: str, value: str, t_ns: int = STATIC_NS) -> None:
        KV = self.ts.types["diagnostic_msgs/msg/KeyValue"]
        self._put(topic, "diagnostic_msgs/msg/KeyValue", KV(key=key, value=value), t_ns)

    def _header(self, stamp_ns: int, seq: int, frame_id: str = ""):
        T = self.ts.types
        sec, nsec = _ns_to_stamp(stamp_ns)
        return T["std_msgs/msg/Header"](seq=seq, stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                        frame_id=frame_id)

    def _write_static(self) -> None:
        T = self.ts.types
        self._put("/file_version", "std_msgs/msg/UInt32", T["std_msgs/msg/UInt32"](data=FILE_VERSION), STATIC_NS)
        for k, v in (("Name", "lowlight_mapper virtual camera"), ("Serial Number", "00000000"),
                     ("Firmware Version", "0.0.0.0"), ("Physical Port", "file"), ("Debug Op Code", "0"),
                     ("Advanced Mode", "NO"), ("Product Id", "0000"), ("Product Line", "D400")):
            self._keyvalue("/device_0/info", k, v)
        fps = max(1, int(round(self.rate_hz)))
        streams = []
        if self.with_depth:
            streams.append(("/device_0/sensor_0", DEPTH_PREFIX, "Stereo Module", "mono16"))
        if self.with_color:
            streams.append((self.color_prefix.rsplit("/", 1)[0], self.color_prefix, "RGB Camera", "rgb8"))
        for sensor, prefix, name, enc in streams:
            self._keyvalue(f"{sensor}/info", "Name", name)
            if enc == "mono16":
                self._put(f"{sensor}/option/Depth_Units/value", "std_msgs/msg/Float32",
                          T["std_msgs/msg/Float32"](data=self.depth_scale), STATIC_NS)
                self._put(f"{sensor}/option/Depth_Units/description", "std_msgs/msg/String",
                          T["std_msgs/msg/String"](data="Number of meters represented by a single depth unit"),
                          STATIC_NS)
            self._put(f"{prefix}/info", "realsense_msgs/msg/StreamInfo",
                      T["realsense_msgs/msg/StreamInfo"](fps=fps, encoding=enc, is_recommended=True), STATIC_NS)
            k = self.depth_intrinsics if enc == "mono16" else self.intrinsics
            dist = list(k.dist) + [0.0] * (5 - len(k.dist)) if k.dist else [0.0] * 5
            ci = T["sensor_msgs/msg/CameraInfo"](
                header=self._header(0, 0),
                height=k.height, width=k.width,
                distortion_model="Brown Conrady" if k.has_distortion else "None",
                D=np.asarray(dist[:5], dtype=np.float64),
                K=np.array([k.fx, 0, k.cx, 0, k.fy, k.cy, 0, 0, 1], dtype=np.float64),
                R=np.array([1, 0, 0, 0, 1, 0, 0, 0, 1], dtype=np.float64),
                P=np.array([k.fx, 0, k.cx, 0, 0, k.fy, k.cy, 0, 0, 0, 1, 0], dtype=np.float64),
                binning_x=0, binning_y=0,
                roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
            )
            self._put(f"{prefix}/info/camera_info", "sensor_msgs/msg/CameraInfo", ci, STATIC_NS)
            # extrinsics from the reference (depth) stream to this stream, as librealsense reads them
            # (checked with get_extrinsics_to): identity for depth, color_from_depth for colour
            E = np.eye(4) if enc == "mono16" else self.color_from_depth
            q = matrix_to_quat_xyzw(E[:3, :3])
            tf = T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=float(E[0, 3]), y=float(E[1, 3]), z=float(E[2, 3])),
                rotation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))
            self._put(f"{prefix}/tf/0", "geometry_msgs/msg/Transform", tf, STATIC_NS)

    # ---- frames -------------------------------------------------------------------------
    def add(self, frame: Frame) -> None:
        """Append one frame (colour or grey, plus depth when the bag has a depth stream)."""
        T = self.ts.types
        k = self.intrinsics
        t_ns = int(round(float(frame.timestamp) * 1e9))
        if t_ns < 0:
            raise InputError(self.path, f"frame {frame.index}: negative timestamp {frame.timestamp} (ROS time is unsigned)")
        if self._t0_ns is None:
            self._t0_ns = t_ns
        if self._last_ns is not None and t_ns <= self._last_ns:
            raise InputError(self.path, f"frame {frame.index}: timestamp {frame.timestamp:.9f} not after the previous one")
        self._last_ns = t_ns
        bag_ns = t_ns - self._t0_ns + FRAME_OFFSET_NS
        seq = self.n_written
        if self.with_color:
            img = frame.color_u8
            if img is None:
                img = np.repeat(frame.grey_u8[:, :, None], 3, axis=2)
            img = np.ascontiguousarray(img, dtype=np.uint8)
            if img.shape[:2] != (k.height, k.width):
                raise InputError(self.path, f"frame {frame.index}: image {img.shape[1]}x{img.shape[0]} but intrinsics say {k.width}x{k.height}")
            msg = T["sensor_msgs/msg/Image"](header=self._header(t_ns, seq, "Color"), height=k.height, width=k.width,
                                            encoding="rgb8", is_bigendian=0, step=3 * k.width,
                                            data=img.reshape(-1).view(np.uint8))
            self._put(f"{self.color_prefix}/image/data", "sensor_msgs/msg/Image", msg, bag_ns)
            self._frame_meta(self.color_prefix, seq, t_ns, bag_ns)
        if self.with_depth:
            kd = self.depth_intrinsics
            if frame.depth_m is None:
                d16 = np.zeros((kd.height, kd.width), np.uint16)
            else:
                d16 = depth_m_to_u16(frame.depth_m, self.depth_scale)
            if d16.shape != (kd.height, kd.width):
                raise InputError(self.path, f"frame {frame.index}: depth {d16.shape[1]}x{d16.shape[0]} but intrinsics say {kd.width}x{kd.height}")
            msg = T["sensor_msgs/msg/Image"](header=self._header(t_ns, seq, "Depth"), height=kd.height, width=kd.width,
                                            encoding="mono16", is_bigendian=0, step=2 * kd.width,
                                            data=np.ascontiguousarray(d16.astype("<u2")).reshape(-1).view(np.uint8))
            self._put(f"{DEPTH_PREFIX}/image/data", "sensor_msgs/msg/Image", msg, bag_ns)
            self._frame_meta(DEPTH_PREFIX, seq, t_ns, bag_ns)
        self.n_written += 1

    def _frame_meta(self, prefix: str, seq: int, t_ns: int, bag_ns: int) -> None:
        topic = f"{prefix}/image/metadata"
        self._keyvalue(topic, "timestamp_domain", "System Time", bag_ns)
        self._keyvalue(topic, "system_time", f"{t_ns / 1e6:.6f}", bag_ns)

    def close(self) -> None:
        if self._writer is None:
            return
        T = self.ts.types
        info = {"writer": "lowlight_mapper", "t0_ns": self._t0_ns or 0, "frame_offset_ns": FRAME_OFFSET_NS,
                "frames": self.n_written, "depth_scale": self.depth_scale, "rate_hz": self.rate_hz,
                "intrinsics": self.intrinsics.to_dict(), **self.extra_info}
        self._put(INFO_TOPIC, "std_msgs/msg/String", T["std_msgs/msg/String"](data=json.dumps(info)), STATIC_NS)
        self._writer.close()
        self._writer = None

    def abort(self) -> None:
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception:  # noqa: BLE001 - best effort on an already failing write
                pass
            self._writer = None

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def depth_m_to_u16(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """Metres (float) -> depth units (uint16), 0 stays 0, values beyond the range are dropped (0)."""
    d = np.asarray(depth_m, dtype=np.float64) / depth_scale
    d = np.where(np.isfinite(d) & (d > 0), np.rint(d), 0)
    d[d > 65535] = 0
    return d.astype(np.uint16)


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------

_STREAM_RE = r"^/device_(\d+)/sensor_(\d+)/{kind}_(\d+)/image/data$"


def _camera_info_to_intrinsics(ci) -> Intrinsics:
    K = np.asarray(ci.K, dtype=np.float64).reshape(-1)
    dist = tuple(float(x) for x in np.asarray(ci.D, dtype=np.float64).reshape(-1))
    if not any(abs(x) > 0 for x in dist):
        dist = ()
    elif ci.distortion_model not in ("Brown Conrady", "plumb_bob", "rational_polynomial"):
        log.warning("distortion model %r read as OpenCV k1 k2 p1 p2 k3", ci.distortion_model)
    return Intrinsics(int(ci.width), int(ci.height), float(K[0]), float(K[4]), float(K[2]), float(K[5]), dist)


class BagIndex:
    """What a RealSense bag holds, read from its ROS index with ``rosbags`` (no image is decoded)."""

    def __init__(self, path: Path):
        import re

        from rosbags.rosbag1 import Reader

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(self.path, "file not found")
        ts = _typestore()
        try:
            rd = Reader(self.path)
            rd.open()
        except Exception as e:  # rosbags raises ReaderError and others on truncated/corrupt files
            raise InputError(self.path, f"not a readable ROS1 bag (truncated or corrupt?): {e}") from None
        try:
            by_topic = {c.topic: c for c in rd.connections}
            if "/file_version" not in by_topic and "/FILE_VERSION" not in by_topic:
                raise InputError(self.path, "not a RealSense bag (no /file_version topic)")

            def find(kind):
                for t, c in sorted(by_topic.items()):
                    m = re.match(_STREAM_RE.format(kind=kind), t)
                    if m:
                        return c
                return None

            def read_one(topic):
                c = by_topic.get(topic)
                if c is None:
                    return None
                for conn, _t, raw in rd.messages(connections=[c]):
                    return ts.deserialize_ros1(raw, conn.msgtype)
                return None

            self.color = find("Color")
            self.depth = find("Depth")
            if self.color is None:
                raise InputError(self.path, "the bag has no colour stream (.../Color_0/image/data)")
            info = read_one(INFO_TOPIC)
            self.ours = None
            if info is not None:
                try:
                    self.ours = json.loads(info.data)
                except ValueError:
                    self.ours = None
            cprefix = self.color.topic.rsplit("/image/data", 1)[0]
            ci = read_one(cprefix + "/info/camera_info")
            if ci is None:
                raise InputError(self.path, f"no {cprefix}/info/camera_info message (colour intrinsics)")
            self.color_intrinsics = _camera_info_to_intrinsics(ci)
            self.color_tf = read_one(cprefix + "/tf/0")
            self.depth_intrinsics = None
            self.depth_tf = None
            self.file_depth_scale = None
            if self.depth is not None:
                dprefix = self.depth.topic.rsplit("/image/data", 1)[0]
                dci = read_one(dprefix + "/info/camera_info")
                if dci is not None:
                    self.depth_intrinsics = _camera_info_to_intrinsics(dci)
                self.depth_tf = read_one(dprefix + "/tf/0")
                sensor = dprefix.rsplit("/", 1)[0]
                du = read_one(sensor + "/option/Depth_Units/value")
                if du is not None:
                    self.file_depth_scale = float(du.data)
                elif sensor + "/property" in by_topic:  # file format version 2: KeyValue properties
                    for conn, _t, raw in rd.messages(connections=[by_topic[sensor + "/property"]]):
                        kv = ts.deserialize_ros1(raw, conn.msgtype)
                        if kv.key == "Depth Units":
                            self.file_depth_scale = float(kv.value)
                elif self.ours:
                    self.file_depth_scale = float(self.ours.get("depth_scale", 0.001))
            if self.ours and "depth_scale" in self.ours:
                self.file_depth_scale = float(self.ours["depth_scale"]) if self.depth is not None else None
            self.color_times_ns = np.array(sorted(ix.time for ix in rd.indexes.get(self.color.id, [])), dtype=np.int64)
            self.depth_times_ns = (np.array(sorted(ix.time for ix in rd.indexes.get(self.depth.id, [])), dtype=np.int64)
                                   if self.depth is not None else None)
            self._fps = None
        finally:
            rd.close()
        if len(self.color_times_ns) == 0:
            raise InputError(self.path, "the colour stream has no frames")
        if self.ours:
            t_ns = self.color_times_ns - int(self.ours.get("frame_offset_ns", FRAME_OFFSET_NS)) + int(self.ours.get("t0_ns", 0))
            self.timestamps = t_ns / 1e9
            self.timestamps_ns = t_ns
        else:
            self.timestamps = self.color_times_ns / 1e9
            self.timestamps_ns = self.color_times_ns

    @property
    def streams_identical(self) -> bool:
        """Depth and colour share intrinsics and pose (depth already registered): no alignment needed."""
        if self.depth is None:
            return True
        if self.depth_intrinsics is None or self.depth_intrinsics != self.color_intrinsics:
            return False

        def tf_tuple(tf):
            if tf is None:
                return (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)
            t, r = tf.translation, tf.rotation
            return (t.x, t.y, t.z, r.x, r.y, r.z, r.w)

        a, b = np.array(tf_tuple(self.color_tf)), np.array(tf_tuple(self.depth_tf))
        return bool(np.allclose(a, b, atol=1e-9) or np.allclose(a, b * [1, 1, 1, -1, -1, -1, -1], atol=1e-9))


class BagSequence(Sequence):
    """A RealSense bag: streams through pyrealsense2 playback (not real time: no dropped frames).

    ``seq[i]`` (random access) reads the image straight from the bag index with ``rosbags`` when
    depth needs no alignment (always so for bags this project writes); otherwise iterate.
    """

    format = "bag"

    def __init__(self, path: str | Path, recipe=None):
        from ..geometry import Trajectory
        from .common import camera_intrinsics, gt_nearest, select_indices, sidecar_groundtruth

        path = Path(path)
        reader = recipe.reader if recipe is not None else None
        camera = recipe.camera if recipe is not None else None
        self.index = idx = BagIndex(path)
        sel = select_indices(len(idx.timestamps), reader)
        if len(sel) == 0:
            raise InputError(path, "no frames selected (check reader.start/stop/stride)")
        self._sel = sel
        self.grey_only = bool(idx.ours and idx.ours.get("grey_only"))
        has_depth = idx.depth is not None and not (idx.ours and idx.ours.get("no_depth"))
        self.align = bool(has_depth and (reader.align_depth if reader is not None else True) and not idx.streams_identical)
        self.unaligned_depth = bool(has_depth and not self.align and not idx.streams_identical)
        intr = camera_intrinsics(idx.color_intrinsics, camera, idx.color_intrinsics.width,
                                 idx.color_intrinsics.height, path, "bag")
        streams = ("grey",) if self.grey_only else ("color",)
        super().__init__(path, intr, idx.timestamps[sel], streams + (("depth",) if has_depth else ()))
        self.sensor = "rgbd" if has_depth else "mono"
        self.random_access = not self.align
        if has_depth:
            self.depth_scale = float(reader.depth_scale) if reader is not None and reader.depth_scale else idx.file_depth_scale
            if self.depth_scale is None:
                self.depth_scale = 0.001
        self._has_depth = has_depth
        self._gt_per_frame = [None] * len(self)
        gt_path, self.gt_mesh_path = sidecar_groundtruth(path)
        if gt_path is not None:
            gt = Trajectory.read_tum(gt_path)
            self.groundtruth, self._gt_per_frame = gt_nearest(self.timestamps, gt, reader.tum_max_dt if reader else 0.02)
        self.extra = {"written_by_lowlight_mapper": bool(idx.ours), "depth_aligned_by_rs_align": self.align}
        if idx.depth_intrinsics is not None and not idx.streams_identical:
            self.extra["depth_intrinsics"] = idx.depth_intrinsics.to_dict()
        if self.unaligned_depth:
            log.warning("%s: depth is not registered to colour and reader.align_depth is false: "
                        "depth stays in the depth camera", path)
        self._source_pos = {int(s): i for i, s in enumerate(sel)}

    # ---- frames from raw arrays -----------------------------------------------------------
    def _make_frame(self, i: int, color: np.ndarray | None, depth_u16: np.ndarray | None,
                    depth_as_u16: bool = False) -> Frame:
        k = self.intrinsics
        if color is not None and color.shape[:2] != (k.height, k.width):
            raise InputError(self.path, f"frame {i}: colour is {color.shape[1]}x{color.shape[0]}, expected {k.width}x{k.height}")
        depth_m = None
        meta = {"source_index": int(self._sel[i])}
        if depth_u16 is not None:
            if depth_u16.shape != (k.height, k.width) and not self.unaligned_depth:
                raise InputError(self.path, f"frame {i}: depth is {depth_u16.shape[1]}x{depth_u16.shape[0]}, "
                                            f"colour is {k.width}x{k.height}")
            if depth_as_u16:
                meta["depth_u16"] = depth_u16
                meta["depth_scale"] = float(self.depth_scale)
            else:
                depth_m = depth_u16.astype(np.float32) * np.float32(self.depth_scale)
        if color is None:  # a partial frame (iter_frames without colour): depth only
            return Frame(i, float(self.timestamps[i]), k, depth_m=depth_m, world_from_cam_gt=self._gt_per_frame[i],
                         meta=meta)
        if self.grey_only:
            return Frame(i, float(self.timestamps[i]), k, grey_u8=np.ascontiguousarray(color[:, :, 0]), depth_m=depth_m,
                         world_from_cam_gt=self._gt_per_frame[i], meta=meta)
        return Frame(i, float(self.timestamps[i]), k, color_u8=color, depth_m=depth_m,
                     world_from_cam_gt=self._gt_per_frame[i], meta=meta)

    # ---- fast streaming straight from the bag file (rosbags) ---------------------------------
    def iter_frames(self, indices=None, color: bool = True, depth: bool = True, depth_as_u16: bool = False):
        """Frames ``indices`` (default: all; ascending) with only the streams asked for.

        Reads the image messages with ``rosbags`` in one pass over the file, without pyrealsense2
        playback (~5x faster: ~0.5 ms per 640x480 colour frame and 0.3 ms per depth frame here),
        bit-identical to it for bags that need no alignment. ``color=False`` yields partial frames
        (``grey_u8`` None, depth only). ``depth_as_u16``: depth stays the file's uint16 in
        ``frame.meta["depth_u16"]`` (metres = value x ``frame.meta["depth_scale"]``) and ``depth_m``
        is None, for consumers that take depth units (TSDF integration). Bags whose depth needs
        ``rs.align`` go through playback.
        """
        n = len(self)
        pos = list(range(n)) if indices is None else sorted({int(i) for i in indices})
        if pos and not 0 <= pos[0] <= pos[-1] < n:
            raise IndexError(f"frame indices out of range (0..{n - 1})")
        depth = bool(depth and self._has_depth)
        if self.align:  # rs.align needs the playback pipeline
            wanted = set(pos)
            for f in self:
                if f.index > pos[-1]:
                    break
                if f.index in wanted:
                    if depth_as_u16 and f.depth_m is not None:
                        f.meta["depth_u16"] = np.rint(f.depth_m / self.depth_scale).astype(np.uint16)
                        f.meta["depth_scale"] = float(self.depth_scale)
                        f.depth_m = None
                    yield f
            return
        if not pos:
            return
        from rosbags.rosbag1 import Reader

        times = self.index.color_times_ns
        want = {int(times[int(self._sel[p])]): p for p in pos}
        conns_topics = ({self.index.color.topic} if color else set()) | ({self.index.depth.topic} if depth else set())
        if not conns_topics:
            for p in pos:
                yield Frame(p, float(self.timestamps[p]), self.intrinsics, world_from_cam_gt=self._gt_per_frame[p],
                            meta={"source_index": int(self._sel[p])})
            return
        ts = _typestore()
        rd = Reader(self.path)
        try:
            rd.open()
            conns = [c for c in rd.connections if c.topic in conns_topics]
            t_first, t_last = min(want), max(want)
            span = int(np.searchsorted(times, t_last, "right") - np.searchsorted(times, t_first, "left"))
            # a sparse selection (e.g. every 3rd frame) seeks per frame; a dense one reads in one pass
            windows = ([(t, t + 1) for t in sorted(want)] if len(want) * 2 < span else [(t_first, t_last + 1)])
            cur_t, got = None, {}
            for start, stop in windows:
                for conn, t, raw in rd.messages(connections=conns, start=start, stop=stop):
                    if t not in want:
                        continue
                    if t != cur_t:
                        if cur_t is not None:
                            yield self._assemble(want[cur_t], got, color, depth, depth_as_u16)
                        cur_t, got = t, {}
                    arr = _image_to_array(ts.deserialize_ros1(raw, conn.msgtype), self.path)
                    got["color" if conn.topic == self.index.color.topic else "depth"] = arr
            if cur_t is not None:
                yield self._assemble(want[cur_t], got, color, depth, depth_as_u16)
        except InputError:
            raise
        except Exception as e:  # noqa: BLE001 - corrupt chunk
            raise InputError(self.path, f"cannot read frames from the bag ({type(e).__name__}: {e})") from None
        finally:
            rd.close()

    def _assemble(self, i: int, got: dict, color: bool, depth: bool, depth_as_u16: bool) -> Frame:
        c = got.get("color")
        if color and c is None:
            raise InputError(self.path, f"frame {i}: colour message missing")
        d = got.get("depth")
        if depth and d is None:
            k = self.intrinsics
            d = np.zeros((k.height, k.width), np.uint16)  # this frame has no depth at the same time
        return self._make_frame(i, c, d if depth else None, depth_as_u16)

    # ---- random access through the bag index (rosbags) -----------------------------------
    def _reader(self):
        from rosbags.rosbag1 import Reader

        if getattr(self, "_rd", None) is None:
            rd = Reader(self.path)
            rd.open()
            self._rd = rd
            self._ts = _typestore()
            want = {self.index.color.topic} | ({self.index.depth.topic} if self._has_depth else set())
            self._rd_conns = [c for c in rd.connections if c.topic in want]
        return self._rd

    def _load(self, index: int) -> Frame:
        src = int(self._sel[index])
        t_bag = int(self.index.color_times_ns[src])
        color = depth = None
        try:
            rd = self._reader()
            for conn, t, raw in rd.messages(connections=self._rd_conns, start=t_bag, stop=t_bag + 1):
                arr = _image_to_array(self._ts.deserialize_ros1(raw, conn.msgtype), self.path)
                if conn.topic == self.index.color.topic:
                    color = arr
                else:
                    depth = arr
        except InputError:
            raise
        except Exception as e:  # noqa: BLE001 - corrupt chunk
            raise InputError(self.path, f"frame {index}: cannot read from the bag ({e})") from None
        if color is None:
            raise InputError(self.path, f"frame {index}: colour message missing")
        if self._has_depth and depth is None:
            depth = np.zeros(color.shape[:2], np.uint16)  # this frame has no depth at the same time
        return self._make_frame(index, color, depth)

    def close(self) -> None:
        rd = getattr(self, "_rd", None)
        if rd is not None:
            rd.close()
            self._rd = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    # ---- streaming ------------------------------------------------------------------------
    def __iter__(self):
        """All frames in order: straight from the file (:meth:`iter_frames`), or through
        pyrealsense2 playback when depth must be aligned to colour by ``rs.align``."""
        if not self.align:
            yield from self.iter_frames()
            return
        yield from self._iter_playback()

    def _iter_playback(self):
        import pyrealsense2 as rs

        pipe = rs.pipeline()
        cfg = rs.config()
        try:
            cfg.enable_device_from_file(str(self.path), repeat_playback=False)
            cfg.enable_stream(rs.stream.color)
            if self._has_depth:
                cfg.enable_stream(rs.stream.depth)
            profile = pipe.start(cfg)
        except RuntimeError as e:
            raise InputError(self.path, f"pyrealsense2 cannot play this bag: {e}") from None
        try:
            playback = profile.get_device().as_playback()
            playback.set_real_time(False)
            align = rs.align(rs.stream.color) if self.align else None
            ours = bool(self.index.ours)
            last = int(self._sel[-1])
            counter = -1
            idle = 0
            given = 0
            while True:
                ok, fs = pipe.try_wait_for_frames(1000)
                if not ok:
                    if playback.current_status() == rs.playback_status.stopped or idle >= 10:
                        break
                    idle += 1
                    continue
                idle = 0
                if align is not None:
                    fs = align.process(fs)
                cf = fs.get_color_frame()
                if not cf:
                    continue
                counter += 1
                src = int(cf.get_frame_number()) if ours else counter
                if src > last:
                    break
                pos = self._source_pos.get(src)
                if pos is None:
                    continue
                color = np.asanyarray(cf.get_data()).copy()
                fmt = cf.get_profile().format()
                if fmt == rs.format.bgr8:
                    color = color[:, :, ::-1].copy()
                elif fmt in (rs.format.rgba8, rs.format.bgra8):
                    color = color[:, :, [0, 1, 2] if fmt == rs.format.rgba8 else [2, 1, 0]].copy()
                elif fmt != rs.format.rgb8:
                    raise InputError(self.path, f"colour format {fmt} not supported (rgb8/bgr8/rgba8/bgra8)")
                depth = None
                if self._has_depth:
                    df = fs.get_depth_frame()
                    depth = np.asanyarray(df.get_data()).copy() if df else np.zeros(color.shape[:2], np.uint16)
                given += 1
                yield self._make_frame(pos, color, depth)
            if given < len(self._sel):
                # seen under heavy CPU load: librealsense's playback pipeline drops a frame even when not real time
                log.warning("%s: pyrealsense2 playback delivered %d of %d frames", self.path, given, len(self._sel))
        except RuntimeError as e:
            raise InputError(self.path, f"playback failed: {e}") from None
        finally:
            try:
                pipe.stop()
            except RuntimeError:
                pass


def _image_to_array(msg, where: Path) -> np.ndarray:
    h, w, enc = int(msg.height), int(msg.width), str(msg.encoding)
    data = np.asarray(msg.data, dtype=np.uint8)
    if enc in ("rgb8", "bgr8"):
        if data.size != h * w * 3:
            raise InputError(where, f"image message has {data.size} bytes, expected {h * w * 3}")
        a = data.reshape(h, w, 3)
        return a[:, :, ::-1].copy() if enc == "bgr8" else a.copy()
    if enc in ("mono16", "16UC1"):
        if data.size != h * w * 2:
            raise InputError(where, f"depth message has {data.size} bytes, expected {h * w * 2}")
        return data.view(">u2" if msg.is_bigendian else "<u2").reshape(h, w).astype(np.uint16)
    if enc in ("mono8", "8UC1"):
        return np.repeat(data.reshape(h, w, 1), 3, axis=2)
    if enc in ("rgba8", "bgra8"):
        a = data.reshape(h, w, 4)[:, :, :3]
        return a[:, :, ::-1].copy() if enc == "bgra8" else a.copy()
    raise InputError(where, f"image encoding {enc!r} not supported")


def write_bag(frames, out_path: str | Path, intrinsics: Intrinsics, rate_hz: float = 30.0,
              depth_scale: float = 0.001, with_depth: bool = True, grey_only: bool = False,
              n_frames: int | None = None, progress_desc: str = "write bag") -> int:
    """Write frames into a RealSense-layout ROS1 bag at ``out_path`` (which must not exist). Returns the count."""
    from ..progress import progress

    extra = {"grey_only": bool(grey_only), "no_depth": not with_depth}
    with BagWriter(out_path, intrinsics, rate_hz, depth_scale, with_depth=with_depth, extra_info=extra) as w:
        for f in progress(frames, total=n_frames, desc=progress_desc):
            w.add(f)
    return w.n_written
