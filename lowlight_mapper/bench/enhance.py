"""``lowlight-mapper bench enhance``: every enhancer on the metrics that matter for SLAM.

1. Darkened 7-Scenes redkitchen frames (real frames with depth and poses, darkened with the
   project's low-light camera model :mod:`lowlight_mapper.synth.darken` at ``dim``, ``dark`` and
   ``very_dark``): KLT tracks from frame t to t+4 confirmed by ground truth (within 3 px of the
   reprojection of frame t's registered depth with the true poses), per pair and as a share.
2. Real low-light photographs without truth (``lowlight_photos``, resized to at most 640 px):
   corners above an absolute Shi-Tomasi threshold, their coverage, corners x coverage,
   repeatability under a known random homography per photo, gradient, brightness, exposure error.
3. Speed (ms/frame, batches of 8) at 640x480 and 752x480; temporal stability on a static scene.

Frames are enhanced as grey (the SLAM input). Every random draw is seeded.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from .common import Table

log = logging.getLogger(__name__)

LEVELS = ("dim", "dark", "very_dark")
K_GAP = 4  # frame pair t, t + K_GAP
TOL_PX = 3.0
COLOR_K = np.array([[525.0, 0, 320.0], [0, 525.0, 240.0], [0, 0, 1.0]])


def method_list(peers: bool) -> list[str]:
    m = ["none", "gamma", "auto-gamma", "clahe", "msrcr", "lime"]
    if peers:
        m += ["zero-dce", "zero-dce-pp"]
    return m + ["uvle", "uvle-full"]


def make_enhancer(method: str, weights: str | None = None, **kw):
    from ..enhance.api import get_enhancer
    from ..enhance.config import EnhanceConfig

    w = weights if method.startswith("uvle") else None
    return get_enhancer(EnhanceConfig(method=method, weights=w, **kw))


def enhance_all(enh, greys: list[np.ndarray]) -> list[np.ndarray]:
    """Float32 [0, 1] enhanced images (not quantised), one frame at a time, in order."""
    enh.reset()
    return [enh.enhance_f32(g) for g in greys]


def kitchen_frames(data, n_pairs: int, seed: int = 0):
    """``{level: [(grey_a, grey_b)]}``, depth and poses of the pairs (colour camera, registered depth)."""
    from ..config import load_recipe
    from ..io.base import rgb_to_grey
    from ..io.sevenscenes import SevenScenesSequence
    from ..synth.darken import LEVELS as EXPOSURES
    from ..synth.darken import darken_frame, falloff_map, params_for_level

    root = data / "redkitchen_0000_0499"
    seq = SevenScenesSequence(root, load_recipe("sevenscenes"))
    starts = np.linspace(10, len(seq) - K_GAP - 1, n_pairs).astype(int)
    pairs_geo, dark = [], {lv: [] for lv in LEVELS}
    fall = None
    for t in starts:
        fa, fb = seq[int(t)], seq[int(t) + K_GAP]
        pairs_geo.append((fa.depth_m, fa.world_from_cam_gt, fb.world_from_cam_gt, fa.grey_u8, fb.grey_u8))
        for lv in LEVELS:
            p = params_for_level(lv, seed=seed)
            if fall is None:
                fall = falloff_map(fa.color_u8.shape[0], fa.color_u8.shape[1], p, 525.0)
            ga = rgb_to_grey(darken_frame(fa.color_u8, EXPOSURES[lv], np.random.default_rng([seed, fa.index]), p, fall))
            gb = rgb_to_grey(darken_frame(fb.color_u8, EXPOSURES[lv], np.random.default_rng([seed, fb.index]), p, fall))
            dark[lv].append((ga, gb))
    return pairs_geo, dark


def kitchen_eval(enh, pairs_geo, dark_pairs) -> dict:
    """Mean confirmed tracks per pair, tracked per pair and share confirmed, for one level."""
    from ..evaluate.features import klt_confirmed, photo_metrics

    greys = [g for pair in dark_pairs for g in pair]
    outs = enhance_all(enh, greys)
    res = []
    photo = []
    for i, (depth, pa, pb, _, _) in enumerate(pairs_geo):
        a, b = outs[2 * i], outs[2 * i + 1]
        res.append(klt_confirmed(a, b, depth, COLOR_K, pa, pb, tol_px=TOL_PX))
        photo.append(photo_metrics(a))
    conf = np.array([r.confirmed for r in res], float)
    tracked = np.array([r.tracked for r in res], float)
    return {"confirmed": float(conf.mean()), "tracked": float(tracked.mean()),
            "share": float(conf.sum() / max(1.0, tracked.sum())),
            "corners_x_coverage": float(np.mean([p["corners_x_coverage"] for p in photo])),
            "brightness": float(np.mean([p["brightness"] for p in photo]))}


def load_photos(data, limit: int | None, max_side: int = 640) -> list[tuple[str, np.ndarray]]:
    import cv2

    root = data / "lowlight_photos"
    files = sorted(p for p in root.rglob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png", ".bmp"))
    if limit and limit < len(files):
        idx = np.linspace(0, len(files) - 1, limit).astype(int)
        files = [files[i] for i in idx]
    out = []
    for p in files:
        im = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if im is None:
            continue
        s = max_side / max(im.shape)
        if s < 1:
            im = cv2.resize(im, (round(im.shape[1] * s), round(im.shape[0] * s)), interpolation=cv2.INTER_AREA)
        out.append((f"{p.parent.name}/{p.name}", im))
    return out


def photos_eval(enh, photos, seed: int = 0) -> dict:
    from ..evaluate.features import corners_abs, photo_metrics, random_homography, repeatability, warp

    rows = []
    for k, (name, im) in enumerate(photos):
        rng = np.random.default_rng([seed, k])
        H = random_homography(im.shape, rng)
        enh.reset()
        a = enh.enhance_f32(im)
        enh.reset()
        b = enh.enhance_f32(warp(im, H))
        m = photo_metrics(a)
        m["repeatability"] = repeatability(corners_abs(a), corners_abs(b), H, im.shape)
        rows.append(m)
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]} if rows else {}


def speed(enh, shape: tuple[int, int], batch: int = 8, repeats: int = 2, seed: int = 0) -> tuple[float, float]:
    """Best-of-``repeats`` (wall ms, CPU ms) per frame for a batch of ``batch`` dark noisy frames of ``shape``.

    CPU ms is this process's CPU time (all its threads): on a shared machine it is a far steadier
    measure of the cost than wall time, and ``2000 / cpu_ms`` bounds the frame rate on 2 idle cores.
    """
    rng = np.random.default_rng(seed)
    frames = [np.clip(rng.normal(20, 6, shape), 0, 255).astype(np.uint8) for _ in range(batch)]
    enh.enhance_batch(frames[:1])
    best, best_cpu = float("inf"), float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        enh.enhance_batch(frames)
        best = min(best, (time.perf_counter() - t0) * 1000.0 / batch)
        best_cpu = min(best_cpu, (time.process_time() - c0) * 1000.0 / batch)
    return best, best_cpu


def static_sequence(data, n: int = 10, index: int = 200, level: str = "dark", seed: int = 0) -> list[np.ndarray]:
    """A static scene under constant light: one kitchen frame darkened with ``n`` noise draws."""
    import cv2

    from ..io.base import rgb_to_grey
    from ..synth.darken import LEVELS as EXPOSURES
    from ..synth.darken import darken_frame, params_for_level

    img = cv2.cvtColor(cv2.imread(str(data / "redkitchen_0000_0499" / f"frame-{index:06d}.color.jpg")), cv2.COLOR_BGR2RGB)
    p = params_for_level(level, seed=seed)
    return [rgb_to_grey(darken_frame(img, EXPOSURES[level], np.random.default_rng([seed, 10_000 + i]), p, focal_px=525.0))
            for i in range(n)]


class LinearGain:
    """Reference enhancer for the tables: ``clip(gain * x)`` (what UVLE-Net becomes where its gain limit binds)."""

    def __init__(self, gain: float):
        self.gain = float(gain)

    def reset(self) -> None:
        pass

    def enhance_f32(self, grey_u8: np.ndarray) -> np.ndarray:
        return np.clip(grey_u8.astype(np.float32) / 255.0 * self.gain, 0.0, 1.0)


CACHE_VERSION = 1  # bump when a metric or the data selection changes


class _Cache:
    """Per-method results in ``OUT/.enhance-cache/`` keyed by method, quick flag, code and weights digest.

    The classic and published peers do not change between runs, so re-running the suite after new
    UVLE-Net weights only measures UVLE-Net again. Delete the folder to measure everything afresh.
    """

    def __init__(self, out, quick: bool, weights):
        import hashlib
        from pathlib import Path

        from ..enhance.uvle_onnx import shipped_weights_path

        self.dir = Path(out) / ".enhance-cache" if out else None
        wp = Path(weights) if weights else shipped_weights_path()
        self.wdigest = hashlib.sha256(wp.read_bytes()).hexdigest()[:12] if wp.is_file() else "none"
        self.quick = quick

    def _path(self, method: str):
        w = self.wdigest if method.startswith("uvle") else "-"
        if method.startswith("uvle"):  # the Eq. 2 reading is part of the key (weights v2 changed the default)
            from ..enhance.config import EnhanceConfig

            c = EnhanceConfig()
            from ..enhance.api import uses_torch

            w += f"-{c.update}-g{c.max_gain:g}" + ("" if c.denoise == "none" else f"-dn{c.denoise}{c.denoise_sigma:g}")
            w += "-torch" if uses_torch(c) else "-opencv"  # the runtime: same frames to a grey level, other speed
        return self.dir / f"{method}-{'quick' if self.quick else 'full'}-v{CACHE_VERSION}-{w}.json"

    def get(self, method: str):
        import json

        if self.dir is None or not self._path(method).is_file():
            return None
        log.info("bench enhance: %s from cache %s", method, self._path(method))
        return json.loads(self._path(method).read_text())

    def put(self, method: str, r: dict) -> None:
        import json

        if self.dir is None:
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self._path(method).with_suffix(".tmp")
        tmp.write_text(json.dumps(r))
        tmp.replace(self._path(method))


def run(args) -> list[Table]:
    from ..data import shared_data_dir
    from ..enhance.peers import peer_weights_dir
    from ..evaluate.features import flicker

    quick = bool(getattr(args, "quick", False))
    data = shared_data_dir(getattr(args, "data", None))
    if data is None:
        t = Table("Enhancement benchmark", ["note"])
        t.add("shared data not found: nothing measured")
        return [t]
    weights = getattr(args, "weights", None)
    peers = peer_weights_dir(data) is not None
    methods = method_list(peers)
    only = getattr(args, "methods", None)
    if only:
        methods = [m for m in methods if m in only]
    n_pairs = 10 if quick else 40
    n_photos = 24 if quick else None
    log.info("bench enhance: %s methods, %d kitchen pairs x %d levels, %s photos", len(methods), n_pairs, len(LEVELS),
             n_photos or "all")
    pairs_geo, dark = kitchen_frames(data, n_pairs)
    photos = load_photos(data, n_photos)
    static = static_sequence(data)

    kt = Table(f"KLT tracks confirmed by ground truth, darkened 7-Scenes redkitchen ({n_pairs} pairs t, t+{K_GAP} "
               f"per level; tol {TOL_PX:g} px)",
               ["method"] + [f"{lv} conf/pair" for lv in LEVELS] + [f"{lv} share" for lv in LEVELS]
               + ["dark corners x cov", "dark brightness"])
    pt = Table(f"Real low-light photos ({len(photos)} of lowlight_photos, max side 640 px), corners above an absolute "
               "Shi-Tomasi threshold",
               ["method", "corners", "coverage", "corners x cov", "repeatability", "gradient", "brightness",
                "exposure err"])
    st = Table("Speed (ms/frame, batch 8, best of 2) and temporal stability (static dark scene, 10 noise draws)",
               ["method", "ms 640x480", "CPU ms 640x480", "ms 752x480", "CPU ms 752x480",
                "fps 2 idle cores (2000/CPU ms)", "mean change (grey lv)", "low-pass change (grey lv)",
                "relative low-pass change"])
    results = {}
    cache = _Cache(getattr(args, "out", None), quick, weights)
    for m in methods:
        t0 = time.time()
        r = cache.get(m)
        if r is None:
            enh = make_enhancer(m, weights)
            slow = m in ("uvle-full", "zero-dce")
            r = {"levels": {lv: kitchen_eval(enh, pairs_geo, dark[lv]) for lv in LEVELS},
                 "photos": photos_eval(enh, photos),
                 "ms640": speed(enh, (480, 640), repeats=1 if slow else 2),
                 "ms752": speed(enh, (480, 752), repeats=1 if slow else 2),
                 "flicker": flicker(enhance_all(enh, static))}
            cache.put(m, r)
        lvl, ph, ms640, ms752, fl = r["levels"], r["photos"], r["ms640"], r["ms752"], r["flicker"]
        results[m] = (lvl, ph)
        kt.add(m, *[lvl[lv]["confirmed"] for lv in LEVELS], *[lvl[lv]["share"] for lv in LEVELS],
               lvl["dark"]["corners_x_coverage"], lvl["dark"]["brightness"])
        pt.add(m, ph["corners"], ph["coverage"], ph["corners_x_coverage"], ph["repeatability"], ph["gradient"],
               ph["brightness"], ph["exposure_error"])
        st.add(m, ms640[0], ms640[1], ms752[0], ms752[1], 2000.0 / max(ms640[1], 1e-3), fl["mean_change"],
               fl["lowpass_change"], fl["relative_change"])
        log.info("bench enhance: %s done in %.0f s", m, time.time() - t0)
    if "uvle" in methods:  # reference row: a plain linear gain equal to UVLE-Net's gain limit (not a peer)
        from ..enhance.config import EnhanceConfig

        g = EnhanceConfig().max_gain
        if g > 0:
            ref = LinearGain(g)
            lvl = {lv: kitchen_eval(ref, pairs_geo, dark[lv]) for lv in LEVELS}
            ph = photos_eval(ref, photos)
            name = f"linear x{g:g} (reference, not a peer)"
            kt.add(name, *[lvl[lv]["confirmed"] for lv in LEVELS], *[lvl[lv]["share"] for lv in LEVELS],
                   lvl["dark"]["corners_x_coverage"], lvl["dark"]["brightness"])
            pt.add(name, ph["corners"], ph["coverage"], ph["corners_x_coverage"], ph["repeatability"], ph["gradient"],
                   ph["brightness"], ph["exposure_error"])
            kt.notes.append(f"linear x{g:g}: the input times {g:g}, clipped; UVLE-Net's gain limit (enhance.max_gain) is "
                            f"{g:g}, so where the limit binds over the whole frame UVLE-Net equals this row.")
    if "uvle" in methods:  # temporal smoothing variant
        enh = make_enhancer("uvle", weights, temporal_smoothing=0.5)
        fl = flicker(enhance_all(enh, static))
        st.add("uvle (temporal_smoothing 0.5)", None, None, None, None, None, fl["mean_change"],
               fl["lowpass_change"], fl["relative_change"])

    if "uvle" in results and "uvle-full" in results:
        (fl_, fp_), (ul, up) = results["uvle"], results["uvle-full"]
        rel = lambda a, b: 100.0 * (a - b) / b if b else float("nan")  # noqa: E731
        kt.notes.append("uvle (maps at 1/8, upsampled) vs uvle-full (maps at full resolution), confirmed tracks: "
                        + ", ".join(f"{lv} {rel(fl_[lv]['confirmed'], ul[lv]['confirmed']):+.1f} %" for lv in LEVELS)
                        + f"; photos corners x cov {rel(fp_['corners_x_coverage'], up['corners_x_coverage']):+.1f} %, "
                        f"repeatability {rel(fp_['repeatability'], up['repeatability']):+.1f} %.")
    for lv in LEVELS if "uvle" in results and len(results) > 2 else ():
        best_peer = max((m for m in results if not m.startswith("uvle")), key=lambda m: results[m][0][lv]["confirmed"])
        kt.notes.append(f"{lv}: best peer {best_peer} {results[best_peer][0][lv]['confirmed']:.1f} confirmed/pair; "
                        f"uvle {results['uvle'][0][lv]['confirmed']:.1f}.")
    kt.notes.append("Darkening: lowlight_mapper.synth.darken levels (linear exposure dim 0.12, dark 0.035, "
                    "very_dark 0.012; Poisson-Gaussian sensor noise, cos^4 vignetting), seeded per frame. "
                    "Colour camera fx = 525, depth registered from the 585 px depth camera (recipe sevenscenes).")
    st.notes.append("Speed measured on the shared 2-core development machine while other jobs ran: wall ms are "
                    "upper bounds of the unloaded cost; CPU ms (process CPU time per frame) is the steadier figure. "
                    "Zero-DCE++ estimates its map at 1/8 (like uvle). Temporal stability: mean change = mean |difference "
                    "of mean brightness| of consecutive frames; low-pass change = mean |difference| of consecutive "
                    "frames blurred with sigma 4 px (noise averaged out, brightness/illumination changes kept), grey levels; "
                    "relative = low-pass change / mean brightness (a pure gain keeps it; above the raw value = added flicker).")
    return [kt, pt, st]
