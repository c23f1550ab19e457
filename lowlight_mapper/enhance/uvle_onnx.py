"""UVLE-Net as an ONNX file, and its torch-free CPU runtime (OpenCV's DNN module).

Why: on the CPU the fast path's network runs on 40x30 maps (~3 ms per 640x480 frame), while
importing torch costs 2-3 s per process on these cores, as much as enhancing 500 frames. OpenCV's
DNN module (``cv2.dnn``, already a dependency) runs the same eight convolutions at torch's speed
(measured: 22-34 ms against 22-28 ms per batch of eight 40x30 maps) and its maps agree with
torch's to ~1e-7. So the shipped weights come with an ONNX copy and ``enhance.backend: auto`` uses it
on the CPU; torch stays the reference, the training code and the CUDA path.

The ONNX file is written by :func:`onnx_bytes` (a small protobuf encoder for the one graph this
project needs; no ``onnx`` package required): ``image (N, 1, H, W) -> maps (N, 8, H, W)``, opset 13,
Conv/Relu/Concat/Tanh exactly as :class:`~lowlight_mapper.enhance.uvle.UVLENet.maps`. A sidecar
``X.onnx`` belongs to the weights ``X.pt`` whose SHA-256 it carries in its metadata
(``weights_sha256``): :func:`sidecar_for` returns it only when that matches, so a retrained ``X.pt``
never runs with a stale ONNX copy. :func:`~lowlight_mapper.enhance.uvle.save_weights` writes both.
"""

from __future__ import annotations

import hashlib
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

#: the layers of UVLE-Net: (name, inputs) where ``"cat:a,b"`` concatenates outputs a and b (channels)
LAYERS = (("conv1", "image"), ("conv2", "x1"), ("conv3", "x2"), ("conv4", "x3"),
          ("conv5", "cat:x1,x4"), ("conv6", "cat:x2,x5"), ("conv7", "cat:x3,x6"), ("conv8", "cat:x4,x7"))
OPSET = 13
IR_VERSION = 7
PRODUCER = "lowlight_mapper"
HASH_KEY = "weights_sha256"


# ---- protobuf wire format (the subset ONNX's messages need) ---------------------------------------
def _varint(n: int) -> bytes:
    if n < 0:
        n += 1 << 64  # int64 two's complement, as protobuf encodes negative int64
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _int(field: int, v: int) -> bytes:
    return _varint(field << 3) + _varint(int(v))


def _len(field: int, payload: bytes) -> bytes:
    return _varint(field << 3 | 2) + _varint(len(payload)) + payload


def _str(field: int, s: str) -> bytes:
    return _len(field, s.encode("utf-8"))


# ONNX message field numbers (onnx/onnx.proto3)
_FLOAT, _ATTR_INT, _ATTR_INTS = 1, 2, 7


def _attr_ints(name: str, values) -> bytes:
    return _str(1, name) + _int(20, _ATTR_INTS) + b"".join(_int(8, v) for v in values)


def _attr_int(name: str, v: int) -> bytes:
    return _str(1, name) + _int(20, _ATTR_INT) + _int(3, v)


def _node(op: str, inputs: list[str], outputs: list[str], name: str, attrs: list[bytes] = ()) -> bytes:
    body = b"".join(_str(1, i) for i in inputs) + b"".join(_str(2, o) for o in outputs)
    body += _str(3, name) + _str(4, op) + b"".join(_len(5, a) for a in attrs)
    return body


def _tensor(name: str, a: np.ndarray) -> bytes:
    a = np.ascontiguousarray(a, dtype="<f4")
    return b"".join(_int(1, d) for d in a.shape) + _int(2, _FLOAT) + _str(8, name) + _len(9, a.tobytes())


def _value_info(name: str, dims: list) -> bytes:
    shape = b"".join(_len(1, _int(1, d) if isinstance(d, int) else _str(2, d)) for d in dims)
    tensor_type = _int(1, _FLOAT) + _len(2, shape)
    return _str(1, name) + _len(2, _len(1, tensor_type))


def onnx_bytes(state_dict: dict[str, np.ndarray], metadata: dict[str, str] | None = None) -> bytes:
    """The ONNX model of UVLE-Net's maps for ``state_dict`` (``convK.weight`` (out, in, 3, 3) and
    ``convK.bias`` arrays, K = 1..8). Deterministic: the same weights give the same bytes."""
    nodes, inits = [], []
    n_maps = None
    for k, (name, src) in enumerate(LAYERS, start=1):
        w = np.asarray(state_dict[f"{name}.weight"], np.float32)
        b = np.asarray(state_dict[f"{name}.bias"], np.float32)
        if w.ndim != 4 or w.shape[2:] != (3, 3) or b.shape != (w.shape[0],):
            raise ValueError(f"{name}: expected (out, in, 3, 3) weights and (out,) bias, got {w.shape} {b.shape}")
        if src.startswith("cat:"):
            parts = src[4:].split(",")
            src = f"cat{k}"
            nodes.append(_node("Concat", parts, [src], f"concat{k}", [_attr_int("axis", 1)]))
        inits += [_tensor(f"{name}.weight", w), _tensor(f"{name}.bias", b)]
        conv_out = f"{name}_out"
        nodes.append(_node("Conv", [src, f"{name}.weight", f"{name}.bias"], [conv_out], name,
                           [_attr_ints("dilations", (1, 1)), _attr_int("group", 1), _attr_ints("kernel_shape", (3, 3)),
                            _attr_ints("pads", (1, 1, 1, 1)), _attr_ints("strides", (1, 1))]))
        if k < len(LAYERS):
            nodes.append(_node("Relu", [conv_out], [f"x{k}"], f"relu{k}"))
        else:
            nodes.append(_node("Tanh", [conv_out], ["maps"], "tanh"))
            n_maps = int(w.shape[0])
    graph = b"".join(_len(1, n) for n in nodes) + _str(2, "uvle_net_maps")
    graph += b"".join(_len(5, t) for t in inits)
    graph += _len(11, _value_info("image", ["batch", 1, "height", "width"]))
    graph += _len(12, _value_info("maps", ["batch", n_maps, "height", "width"]))
    model = _int(1, IR_VERSION) + _str(2, PRODUCER) + _str(6, "UVLE-Net reflectance maps (lowlight_mapper)")
    model += _len(7, graph) + _len(8, _str(1, "") + _int(2, OPSET))
    for key, value in sorted((metadata or {}).items()):
        model += _meta_entry(key, value)
    return model


def _meta_entry(key: str, value: str) -> bytes:
    return _len(14, _str(1, key) + _str(2, value))


def shipped_weights_path() -> Path:
    """Path of the weights shipped in the package (``lowlight_mapper/weights/uvle_net.pt``)."""
    try:
        from importlib.resources import files

        return Path(str(files("lowlight_mapper") / "weights" / "uvle_net.pt"))
    except (ImportError, ModuleNotFoundError, TypeError):  # pragma: no cover
        return Path(__file__).resolve().parent.parent / "weights" / "uvle_net.pt"


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def sidecar_path(weights: str | Path) -> Path:
    return Path(weights).with_suffix(".onnx")


def write_sidecar(state_dict: dict[str, np.ndarray], weights: str | Path) -> Path:
    """Write ``weights.onnx`` for the (already written) weights file ``weights``, atomically."""
    weights = Path(weights)
    out = sidecar_path(weights)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(onnx_bytes(state_dict, {HASH_KEY: file_sha256(weights)}))
    tmp.replace(out)
    return out


def sidecar_for(weights: str | Path) -> Path | None:
    """The ONNX copy of ``weights`` if one exists and was made from exactly this file, else None."""
    weights = Path(weights)
    side = sidecar_path(weights)
    if not side.is_file() or not weights.is_file():
        return None
    want = _meta_entry(HASH_KEY, file_sha256(weights))
    data = side.read_bytes()
    if want not in data:
        log.info("%s does not belong to %s (weights changed since it was written): not used", side, weights)
        return None
    return side


class OpenCVMaps:
    """UVLE-Net's maps through ``cv2.dnn`` from an ONNX file: :meth:`maps` ``(B, 1, h, w)`` float32
    -> ``(B, 8, h, w)`` float32 (numpy in, numpy out)."""

    def __init__(self, onnx_path: str | Path):
        import cv2

        from ..errors import InputError

        self.path = Path(onnx_path)
        try:
            self.net = cv2.dnn.readNetFromONNX(str(self.path))
        except cv2.error as e:
            raise InputError(self.path, f"not a loadable ONNX model ({str(e).strip().splitlines()[-1]})") from None

    def maps(self, x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(x, np.float32)
        if x.ndim != 4 or x.shape[1] != 1:
            raise ValueError(f"expected (B, 1, h, w) input, got {x.shape}")
        self.net.setInput(x)
        out = self.net.forward()
        return np.asarray(out, np.float32).reshape(x.shape[0], -1, x.shape[2], x.shape[3])

