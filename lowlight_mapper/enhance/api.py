"""One entry point for every enhancer: :func:`get_enhancer` (UVLE-Net, classic peers, Zero-DCE).

Methods (``EnhanceConfig.method``):

``uvle`` / ``uvle-fast``
    UVLE-Net with the reflectance maps estimated at ``1/downscale`` (default 0 = auto: 1/16 for
    480-row frames, 1/8 for 240; :func:`auto_downscale`). With the default
    ``update: illumination`` the ``iterations`` updates run on the frame at that resolution and the
    resulting gain is upsampled bilinearly onto the full-resolution frame (Retinex: the frame is
    divided by a smooth illumination); with ``update: bounded``/``log`` the maps are upsampled and
    the updates run per pixel at full resolution (the paper-literal reading). ``max_gain`` (default
    3, 0 = off = the paper) limits the output to ``max_gain`` x the input: a documented deviation.
    This is the pipeline default, because full-resolution inference of the net costs ~0.9 s per
    640x480 frame on a 2-core CPU while the fast path runs at > 100 frames/s and tracks at least as
    well (see ``docs/notes/enhance.md``). ``uvle-fast`` is the same path under the name the issue
    uses; ``--set enhance.downscale=1`` (or ``uvle-full``) gives full-resolution inference.
``uvle-full``
    UVLE-Net maps at full resolution (the reference the fast path is measured against).
``msrcr``, ``lime``, ``clahe``, ``gamma``, ``auto-gamma``, ``none``
    :mod:`.classic`.
``zero-dce``, ``zero-dce-pp``
    :mod:`.peers` with the published weights (from ``weights`` or the shared data).

``denoise: auto`` (UVLE-Net paths only; the default since session 5, ``none`` = off) runs
:func:`denoise_frame` on each frame before the net: a Gaussian blur of ``denoise_sigma`` px
blended in by how noisy the frame is relative to its brightness (:func:`noise_sigma`,
:func:`denoise_weight`); frames with little relative noise are returned unchanged, bit for bit.

Every method maps grey to grey; colour frames get the grey gain ``(enhanced + eps) / (grey +
eps)`` (eps = 2/255, so the gain stays finite near black) applied to their RGB channels, so the
TSDF mesh is coloured with enhanced colour and every method is treated alike.
"""

from __future__ import annotations

import logging
import os
import time

import numpy as np

from .config import METHODS, EnhanceConfig  # noqa: F401  (METHODS re-exported)

log = logging.getLogger(__name__)

GAIN_EPS = 2.0 / 255.0


def _to_u8(x: np.ndarray) -> np.ndarray:
    return np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)


def apply_gain(color_u8: np.ndarray, grey_u8: np.ndarray, enhanced_f32: np.ndarray) -> np.ndarray:
    """RGB ``(H, W, 3) uint8`` scaled by the grey gain ``(enhanced + eps) / (grey + eps)``."""
    g = grey_u8.astype(np.float32) / 255.0
    gain = (enhanced_f32 + GAIN_EPS) / (g + GAIN_EPS)
    return _to_u8(color_u8.astype(np.float32) / 255.0 * gain[..., None])


def set_threads_from_env() -> None:
    """Apply ``$LOWLIGHT_MAPPER_THREADS`` (set by ``lowlight-mapper --threads N``) to torch."""
    n = os.environ.get("LOWLIGHT_MAPPER_THREADS")
    if n:
        import torch

        if torch.get_num_threads() != int(n):
            torch.set_num_threads(int(n))


def _flush_denormals() -> None:
    """Denormal floats make CPU convolutions up to 30x slower (seen with the Zero-DCE weights)."""
    import torch

    torch.set_flush_denormal(True)


# Immerkaer's noise-estimation kernel, separable: [1, -2, 1] x [1, -2, 1] (the difference of two Laplacians),
# blind to constant, linear and quadratic intensity (so to smooth shading); Var = 36 sigma^2 for i.i.d. noise
_NOISE_KERNEL_1D = np.array([1.0, -2.0, 1.0], np.float32)


def noise_sigma(grey_f32: np.ndarray, step: int = 3) -> float:
    """Robust sensor-noise std of a grey ``[0, 1]`` frame, in grey levels (of 255).

    The finest-scale residual (Immerkaer's 3x3 kernel), sampled on every ``step``-th pixel of every
    ``step``-th row; sigma = 1.4826 x median |residual| / 6 (Gaussian noise). The median, not the
    mean, so that edges and texture (a minority of pixels) do not count as noise; it is the grouped
    (interpolated) median of the residual in whole grey levels, so it stays continuous for 8-bit
    frames, whose residuals are integers.
    """
    import cv2

    r = cv2.sepFilter2D(grey_f32, cv2.CV_32F, _NOISE_KERNEL_1D, _NOISE_KERNEL_1D,
                        borderType=cv2.BORDER_REFLECT)[1:-1:step, 1:-1:step]
    q = np.abs(r)
    q *= np.float32(255.0)
    q += np.float32(0.5)
    q = q.astype(np.int32).ravel()
    if q.size == 0:
        return 0.0
    hist = np.bincount(np.minimum(q, 4095))
    cum = np.cumsum(hist)
    half = q.size / 2.0
    m = int(np.searchsorted(cum, half))
    below = float(cum[m - 1]) if m > 0 else 0.0
    med = m - 0.5 + (half - below) / max(float(hist[m]), 1.0)
    return max(med, 0.0) * 1.4826 / 6.0


def denoise_weight(sigma_gl: float, mean_gl: float, start: float, full: float) -> float:
    """Blend weight of the blur: relative noise ``r = sigma / mean`` (both in grey levels; mean
    floored at 0.5) mapped linearly from 0 at ``start`` to 1 at ``full``."""
    r = sigma_gl / max(mean_gl, 0.5)
    return float(np.clip((r - start) / (full - start), 0.0, 1.0))


def denoise_frame(grey_f32: np.ndarray, cfg: EnhanceConfig) -> tuple[np.ndarray, float]:
    """``(frame, weight)``: the frame with ``denoise: auto`` applied, and the blur's blend weight.

    Weight 0 (``denoise: none``, or a frame with little noise for its brightness) returns the input
    array itself. Deterministic per frame (no state), so temporally stable.
    """
    if cfg.denoise == "none":
        return grey_f32, 0.0
    import cv2

    mean_gl = float(cv2.mean(grey_f32)[0]) * 255.0
    w = denoise_weight(noise_sigma(grey_f32), mean_gl, cfg.denoise_start, cfg.denoise_full)
    if w <= 0.0:
        return grey_f32, 0.0
    k = 2 * int(np.ceil(2.0 * cfg.denoise_sigma)) + 1  # taps to +-2 sigma (3 for 0.5 px: the 5-tap tails are 3e-4)
    b = cv2.GaussianBlur(grey_f32, (k, k), cfg.denoise_sigma, borderType=cv2.BORDER_REFLECT_101)
    if w < 1.0:
        b -= grey_f32
        b *= np.float32(w)
        b += grey_f32
    return b, w


class Enhancer:
    """Enhances frames; stateful only for temporal smoothing (:meth:`reset` between recordings).

    Attributes: ``name`` (method), ``cfg``; ``last_ms`` time of the last call per frame.
    """

    #: whether the method reads the frame's colour (LIME: max over RGB); others get no colour copy
    uses_color = False

    def __init__(self, cfg: EnhanceConfig):
        self.cfg = cfg
        self.name = cfg.method
        self.last_ms = 0.0

    # subclasses implement this: list of (H, W) float32 grey in [0, 1] -> list of same
    def _enhance_grey(self, greys: list[np.ndarray], colors: list[np.ndarray | None]) -> list[np.ndarray]:
        raise NotImplementedError

    def reset(self) -> None:
        """Forget temporal state (call at the start of every recording)."""

    def enhance_f32(self, grey_u8: np.ndarray, color_u8: np.ndarray | None = None) -> np.ndarray:
        """Enhanced grey as float32 in [0, 1] (no quantisation; for metrics)."""
        return self._run([grey_u8], [color_u8])[0]

    def _run(self, greys_u8, colors_u8) -> list[np.ndarray]:
        for g in greys_u8:
            if g.ndim != 2 or g.dtype != np.uint8:
                raise ValueError(f"grey frames must be (H, W) uint8, got {g.shape} {g.dtype}")
        greys = [g.astype(np.float32) / 255.0 for g in greys_u8]
        colors = [None if c is None or not self.uses_color else c.astype(np.float32) / 255.0 for c in colors_u8]
        return self._enhance_grey(greys, colors)

    def enhance_grey_batch(self, greys_u8: list[np.ndarray], colors_u8: list[np.ndarray | None] | None = None
                           ) -> list[np.ndarray]:
        """Enhanced grey ``(H, W) uint8`` of each frame, in order, and no colour output (the
        pipeline's FrameStore derives colour on read, see :func:`lowlight_mapper.io.framestore.derived_color`).
        ``colors_u8`` is only read by methods that use colour (:attr:`uses_color`)."""
        if colors_u8 is None:
            colors_u8 = [None] * len(greys_u8)
        t0 = time.perf_counter()
        outs = [_to_u8(e) for e in self._run(greys_u8, colors_u8)]
        self.last_ms = (time.perf_counter() - t0) * 1000.0 / max(1, len(greys_u8))
        return outs

    def enhance(self, grey_u8: np.ndarray, color_u8: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """Enhance one frame.

        Args:
            grey_u8: ``(H, W) uint8``. color_u8: ``(H, W, 3) uint8`` RGB of the same frame, or None.

        Returns:
            ``(grey_u8, color_u8 or None)`` enhanced, same shapes.
        """
        return self.enhance_batch([grey_u8], None if color_u8 is None else [color_u8])[0]

    def enhance_batch(self, greys_u8: list[np.ndarray], colors_u8: list[np.ndarray | None] | None = None
                      ) -> list[tuple[np.ndarray, np.ndarray | None]]:
        """Enhance frames in order (one inference batch for the networks)."""
        if colors_u8 is None:
            colors_u8 = [None] * len(greys_u8)
        t0 = time.perf_counter()
        outs = self._run(greys_u8, colors_u8)
        res = []
        for g, c, e in zip(greys_u8, colors_u8, outs):
            res.append((_to_u8(e), None if c is None else apply_gain(c, g, e)))
        self.last_ms = (time.perf_counter() - t0) * 1000.0 / max(1, len(greys_u8))
        return res


class ClassicEnhancer(Enhancer):
    def __init__(self, cfg: EnhanceConfig):
        super().__init__(cfg)
        from . import classic

        m = cfg.method
        self.uses_color = m == "lime"
        if m == "gamma":
            self.fn = lambda g, c: classic.gamma(g, cfg.gamma)
        elif m == "clahe":
            self.fn = lambda g, c: classic.clahe(g, cfg.clahe_clip, cfg.clahe_tiles)
        else:
            f = classic.CLASSIC[m]
            self.fn = lambda g, c: f(g, color=c)

    def _enhance_grey(self, greys, colors):
        return [self.fn(g, c) for g, c in zip(greys, colors)]


def _use_bf16(precision: str, dev) -> bool:
    """bfloat16 inference on CPU: ``bf16`` asked for, or ``auto`` where oneDNN has fast bf16 kernels."""
    if dev.type != "cpu" or precision == "fp32":
        return False
    import torch

    try:
        supported = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        supported = False
    if precision == "bf16" and not supported:
        log.warning("enhance.precision = bf16 but this CPU has no fast bfloat16 kernels; it will be slow")
        return True
    return supported


def _torch_device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        from ..errors import ConfigError

        raise ConfigError("enhance.device: cuda requested but no CUDA device is available")
    return torch.device(name)


def _stack(greys: list[np.ndarray], dev):
    import torch

    return torch.from_numpy(np.stack(greys)[:, None]).to(dev)


AUTO_MAP_ROWS = 30  # ``downscale: 0``: the maps keep at least this many rows (training: 32-64 px maps)
AUTO_MAX_DOWNSCALE = 16


def auto_downscale(height: int) -> int:
    """The fast path's factor for frames of ``height`` rows: the largest power of two that leaves the
    maps at least :data:`AUTO_MAP_ROWS` rows, at most :data:`AUTO_MAX_DOWNSCALE` (480 rows: 16 = 40x30
    maps for VGA; 240 rows: 8; 120: 4). The network was trained with maps of 32-64 px (crops of
    128-256 px at 1/4 and 1/8), so smaller maps leave its training regime."""
    f = 1
    while f * 2 <= AUTO_MAX_DOWNSCALE and height // (f * 2) >= AUTO_MAP_ROWS:
        f *= 2
    return f


UVLE_METHODS = ("uvle", "uvle-fast", "uvle-full")  # UVLEEnhancer
PEER_METHODS = ("zero-dce", "zero-dce-pp")  # PeerEnhancer (torch); every other method: ClassicEnhancer


def _cuda_possible() -> bool:
    """Whether this machine may have a CUDA device, without importing torch (its import costs seconds)."""
    return any(os.path.exists(p) for p in ("/dev/nvidiactl", "/dev/nvidia0", "/dev/dxg"))


def _uvle_backend(cfg: EnhanceConfig, net=None) -> tuple[str, object]:
    """``("opencv", onnx path)`` or ``("torch", None)``: which runtime runs UVLE-Net (``enhance.backend``)."""
    from ..errors import ConfigError
    from .uvle_onnx import shipped_weights_path, sidecar_for, sidecar_path

    if net is not None or cfg.backend == "torch":
        return "torch", None
    weights = shipped_weights_path() if cfg.weights is None else cfg.weights
    if not os.path.isfile(weights):
        from ..errors import InputError

        raise InputError(weights, "UVLE-Net weights not found")
    if cfg.backend == "opencv":
        if cfg.device == "cuda" or cfg.precision == "bf16":
            raise ConfigError(f"enhance.backend: opencv runs fp32 on the CPU, not device={cfg.device} "
                              f"precision={cfg.precision}")
        side = sidecar_for(weights)
        if side is None:
            raise ConfigError(f"enhance.backend: opencv needs {sidecar_path(weights)}, the ONNX copy written with "
                              f"these weights (lowlight-mapper train writes one); none matches {weights}")
        return "opencv", side
    # auto: opencv where it is the same computation (fp32 on the CPU) and the weights have their copy
    if cfg.device == "cuda" or cfg.precision != "fp32" or (cfg.device == "auto" and _cuda_possible()):
        return "torch", None
    side = sidecar_for(weights)
    if side is None:
        log.info("UVLE-Net: %s has no matching ONNX copy; running it with torch", weights)
        return "torch", None
    return "opencv", side


def uses_torch(cfg: EnhanceConfig) -> bool:
    """Whether :func:`get_enhancer` ``(cfg)`` runs on torch (the pipeline then imports it ahead)."""
    if cfg.method in PEER_METHODS:
        return True
    if cfg.method not in UVLE_METHODS:
        return False
    try:
        return _uvle_backend(cfg)[0] == "torch"
    except Exception:  # noqa: BLE001 - a bad config is reported by the stage itself
        return False


def area_downscale(x: np.ndarray, hs: int, ws: int) -> np.ndarray:
    """``(B, 1, H, W)`` -> ``(B, 1, hs, ws)`` box means, as ``torch.nn.functional.interpolate(mode="area")``
    (adaptive average pooling: output cell i averages rows ``floor(i H / hs)`` to ``ceil((i + 1) H / hs)``)."""
    import cv2

    b, _, h, w = x.shape
    if (h, w) == (hs, ws):
        return x
    out = np.empty((b, 1, hs, ws), np.float32)
    if h % hs == 0 and w % ws == 0:  # whole cells: OpenCV's area resize is exactly the box mean
        for k in range(b):
            out[k, 0] = cv2.resize(x[k, 0], (ws, hs), interpolation=cv2.INTER_AREA)
        return out
    r0 = (np.arange(hs) * h) // hs
    r1 = -((-(np.arange(hs) + 1) * h) // hs)
    c0 = (np.arange(ws) * w) // ws
    c1 = -((-(np.arange(ws) + 1) * w) // ws)
    area = ((r1 - r0)[:, None] * (c1 - c0)[None, :]).astype(np.float64)
    for k in range(b):
        ii = np.zeros((h + 1, w + 1), np.float64)
        ii[1:, 1:] = x[k, 0].astype(np.float64).cumsum(0).cumsum(1)
        sums = ii[r1][:, c1] - ii[r0][:, c1] - ii[r1][:, c0] + ii[r0][:, c0]
        out[k, 0] = sums / area
    return out


class UVLEEnhancer(Enhancer):
    """UVLE-Net; ``downscale`` > 1 = fast path. Temporal smoothing = EMA of the (low-res) maps.

    The network runs on OpenCV's DNN module (``backend`` ``"opencv"``: no torch import) or on torch
    (``"torch"``: CUDA, bf16, weights given as a module or without an ONNX copy); see ``EnhanceConfig.backend``.
    """

    def __init__(self, cfg: EnhanceConfig, downscale: int | None = None, net=None):
        super().__init__(cfg)
        self.backend, onnx_path = _uvle_backend(cfg, net)
        self.meta = {}
        if self.backend == "opencv":
            from .uvle_onnx import OpenCVMaps

            self.cv_net = OpenCVMaps(onnx_path)
            self.dev = None
            self.bf16 = False
        else:
            from .uvle import load_weights

            set_threads_from_env()
            _flush_denormals()
            self.dev = _torch_device(cfg.device)
            if net is None:
                net, self.meta = load_weights(cfg.weights)
            self.net = net.to(self.dev).eval()
            if self.dev.type == "cpu":
                import torch

                # NHWC convolutions are ~30 % cheaper on CPU here, and the maps come out in the
                # (h, w, n) order the OpenCV resize wants
                self.net = self.net.to(memory_format=torch.channels_last)
            self.bf16 = _use_bf16(getattr(cfg, "precision", "fp32"), self.dev)
        self.downscale = cfg.downscale if downscale is None else downscale
        self._prev = None  # smoothed maps of the previous frame
        self.last_denoise: list[float] = []  # blur weight of each frame of the last call (denoise: auto)

    @property
    def on_cpu(self) -> bool:
        return self.backend == "opencv" or self.dev.type == "cpu"

    def reset(self) -> None:
        self._prev = None

    def factor(self, height: int) -> int:
        """The downscale factor for frames of ``height`` rows (``downscale: 0`` = :func:`auto_downscale`)."""
        return auto_downscale(height) if self.downscale == 0 else self.downscale

    def _small_size(self, h: int, w: int) -> tuple[int, int]:
        f = self.factor(h)
        if f <= 1:
            return h, w
        return max(1, round(h / f)), max(1, round(w / f))

    def small_frame(self, x):
        """``(B, 1, h, w)``: the frame at the maps' resolution (area-downscaled by :meth:`factor`);
        a torch tensor for the torch backend, a numpy array for OpenCV's."""
        h, w = x.shape[-2:]
        hs, ws = self._small_size(h, w)
        if (hs, ws) == (h, w):
            return x
        if isinstance(x, np.ndarray):
            return area_downscale(x, hs, ws)
        import torch.nn.functional as F

        return F.interpolate(x, size=(hs, ws), mode="area")

    def maps_lowres(self, x, small=None):
        """``(B, n, h, w)`` maps at the estimation resolution for ``(B, 1, H, W)`` input."""
        n = self.cfg.iterations
        x = self.small_frame(x) if small is None else small
        if self.backend == "opencv":
            return self.cv_net.maps(x)[:, :n]
        if self.dev.type == "cpu":
            import torch

            x = x.contiguous(memory_format=torch.channels_last)
            if self.bf16:
                with torch.autocast("cpu", dtype=torch.bfloat16):
                    return self.net.maps(x)[:, :n].float()
        return self.net.maps(x)[:, :n]

    def _smooth(self, maps):
        """Exponential smoothing of the maps over frames (in order), ``temporal_smoothing`` = weight of the past."""
        a = self.cfg.temporal_smoothing
        if a <= 0:
            return maps
        sm = []
        for b in range(maps.shape[0]):
            m = maps[b : b + 1]
            if self._prev is not None and self._prev.shape == m.shape:
                m = a * self._prev + (1.0 - a) * m
            self._prev = m
            sm.append(m)
        if isinstance(maps, np.ndarray):
            return np.concatenate(sm, 0)
        import torch

        return torch.cat(sm, 0)

    def _lowres(self, batch: list[np.ndarray]):
        """(frames ``(B, 1, H, W)``, small frames ``(B, 1, h, w)``, smoothed maps ``(B, n, h, w)`` or None for
        n = 0) of a same-size batch, as the backend's arrays (numpy for OpenCV's, tensors for torch: call it
        under ``torch.inference_mode``)."""
        x = np.stack(batch)[:, None] if self.backend == "opencv" else _stack(batch, self.dev)
        small = self.small_frame(x)
        return x, small, (self._smooth(self.maps_lowres(x, small)) if self.cfg.iterations > 0 else None)

    def _lowres_cpu(self, greys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray | None]:
        """(small frames, smoothed maps or None) of :meth:`_lowres`, as numpy arrays."""
        if self.backend == "opencv":
            return self._lowres(greys)[1:]
        import torch

        with torch.inference_mode():
            _, small, maps = self._lowres(greys)
            return small.numpy(), (None if maps is None else maps.numpy())

    def _enhance_grey(self, greys, colors):
        out: list[np.ndarray] = []
        n = self.cfg.iterations
        if self.cfg.denoise != "none":
            dn = [denoise_frame(g, self.cfg) for g in greys]
            greys = [d[0] for d in dn]
            self.last_denoise = [d[1] for d in dn]
        i = 0
        while i < len(greys):  # frames of one size form one batch
            j = i + 1
            while j < len(greys) and greys[j].shape == greys[i].shape:
                j += 1
            batch = greys[i:j]
            if self.on_cpu:
                small, maps = self._lowres_cpu(batch)
                if maps is None:
                    out += [g.copy() for g in batch]
                elif self.cfg.update == "illumination":
                    out += [_apply_gain_cpu(g, sm[0], m, n, self.cfg.max_gain) for g, sm, m in zip(batch, small, maps)]
                else:
                    # CPU: OpenCV's bilinear resize (same half-pixel convention as F.interpolate with
                    # align_corners=False) and in-place numpy updates are ~3x faster than torch here
                    out += [_apply_cpu(g, m, n, self.cfg.update, self.cfg.max_gain) for g, m in zip(batch, maps)]
            else:
                out += self._enhance_torch(batch)
            i = j
        return out

    def _enhance_torch(self, batch: list[np.ndarray]) -> list[np.ndarray]:
        """One same-size batch on a torch device other than the CPU (CUDA)."""
        import torch
        import torch.nn.functional as F

        from .uvle import apply_maps, apply_maps_illumination

        n = self.cfg.iterations
        with torch.inference_mode():
            x, small, maps = self._lowres(batch)
            if maps is None:
                return [g.copy() for g in batch]
            if self.cfg.update == "illumination":
                y = apply_maps_illumination(x, small, maps, n, self.cfg.max_gain)
                return list(y[:, 0].float().cpu().numpy())
            if maps.shape[-2:] != x.shape[-2:]:
                maps = F.interpolate(maps, size=x.shape[-2:], mode="bilinear", align_corners=False)
            y = apply_maps(x, maps, n, self.cfg.update)
            if self.cfg.max_gain > 0:
                y = torch.minimum(y, (x + GAIN_EPS) * self.cfg.max_gain - GAIN_EPS)
            return list(y[:, 0].float().cpu().numpy())


def _apply_gain_cpu(grey: np.ndarray, small: np.ndarray, maps_small: np.ndarray, n: int,
                    max_gain: float = 0.0) -> np.ndarray:
    """``illumination`` reading on CPU: bounded updates on the ``(h, w)`` small frame, gain upsampled."""
    import cv2

    y = small.astype(np.float32, copy=True)
    t = np.empty_like(y)
    for k in range(n):
        np.subtract(1.0, y, out=t)
        t *= y
        t *= maps_small[k]
        y += t
    gain = (y + GAIN_EPS) / (small + GAIN_EPS)
    if max_gain > 0:
        np.minimum(gain, np.float32(max_gain), out=gain)
    h, w = grey.shape
    if gain.shape != (h, w):
        gain = cv2.resize(gain, (w, h), interpolation=cv2.INTER_LINEAR)
    out = grey * gain
    np.clip(out, 0.0, 1.0, out=out)
    return out


def _apply_cpu(grey: np.ndarray, maps_small: np.ndarray, n: int, update: str, max_gain: float = 0.0) -> np.ndarray:
    """Upsample ``(n, h, w)`` maps to the grey image's size and apply the ``n`` updates in place."""
    import cv2

    h, w = grey.shape
    m = np.ascontiguousarray(maps_small.transpose(1, 2, 0))
    if m.shape[:2] != (h, w):
        m = cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR)
    if m.ndim == 2:
        m = m[..., None]
    y = grey.astype(np.float32, copy=True)
    t = np.empty_like(y)
    for k in range(n):
        r = m[..., k]
        if update == "bounded":
            np.subtract(1.0, y, out=t)
            t *= y
            t *= r
            y += t
        else:
            np.exp(r, out=t)
            y *= t
            np.clip(y, 0.0, 1.0, out=y)
    if max_gain > 0:
        np.minimum(y, (grey + GAIN_EPS) * np.float32(max_gain) - GAIN_EPS, out=y)
    return y


ZERO_DCE_PP_SCALE = 8


class PeerEnhancer(Enhancer):
    """Zero-DCE / Zero-DCE++ (grey fed as three equal channels; the output's channel mean is used)."""

    def __init__(self, cfg: EnhanceConfig):
        super().__init__(cfg)
        from .peers import load_peer

        set_threads_from_env()
        _flush_denormals()
        self.dev = _torch_device(cfg.device)
        # Zero-DCE++ estimates its map on a downscaled frame: 1/8 (authors' default 12; what every bench
        # here measured it at, independent of UVLE-Net's ``downscale``)
        scale = ZERO_DCE_PP_SCALE if cfg.method == "zero-dce-pp" else 1
        self.net = load_peer(cfg.method, cfg.weights, scale_factor=scale).to(self.dev)

    def _enhance_grey(self, greys, colors):
        import torch

        out = []
        with torch.inference_mode():
            for g in greys:  # full-resolution nets: one frame at a time bounds the memory
                x = torch.from_numpy(g)[None, None].to(self.dev).expand(1, 3, -1, -1).contiguous()
                y = self.net(x).clamp(0.0, 1.0).mean(1)[0]
                out.append(y.float().cpu().numpy())
        return out


def get_enhancer(cfg: EnhanceConfig) -> Enhancer:
    """The enhancer for ``cfg.method`` (raises ConfigError for an unknown method)."""
    from ..errors import ConfigError

    try:
        cfg.validate()
    except ValueError as e:
        raise ConfigError(f"enhance: {e}") from None
    m = cfg.method
    if m in UVLE_METHODS:
        return UVLEEnhancer(cfg, downscale=1 if m == "uvle-full" else None)
    if m in PEER_METHODS:
        return PeerEnhancer(cfg)
    return ClassicEnhancer(cfg)
