"""Front ends: Shi-Tomasi + pyramidal Lucas-Kanade (KLT) with persistent track ids, and an ORB peer.

Both front ends have the same interface: :meth:`track(grey_u8) -> Tracks` returns the live tracks
of the new frame (persistent ids and pixel positions), :meth:`drop(ids)` removes tracks a back end
found wrong, :meth:`reset` forgets everything, :meth:`set_tracks` replaces the live set (after a
relocalisation).

KLT (the paper's Section 3.2): corners are detected with Shi-Tomasi (``cv2.goodFeaturesToTrack``)
under a mask that keeps ``min_distance`` pixels away from live tracks, then spread uniformly: a
grid of ``grid_cols x grid_rows`` buckets gets at most its share of the ``max_corners`` target
first, the strongest remaining candidates fill up the rest. Tracks are followed with pyramidal LK
and kept only when the
backward flow returns within ``fb_threshold_px`` of where they started.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from .config import TrackConfig

log = logging.getLogger(__name__)


@dataclass
class Tracks:
    """Live tracks of one frame.

    ids (N,) int64 persistent track ids; uv (N, 2) float32 pixels; n_tracked: how many of them
    came from the previous frame (the rest were detected in this frame); n_detected.
    """

    ids: np.ndarray
    uv: np.ndarray
    n_tracked: int
    n_detected: int

    def __len__(self) -> int:
        return len(self.ids)


def _empty() -> tuple[np.ndarray, np.ndarray]:
    return np.zeros(0, np.int64), np.zeros((0, 2), np.float32)


def uniform_select(cand: np.ndarray, live_uv: np.ndarray, need: int, width: int, height: int,
                   cols: int, rows: int, quota_total: int) -> np.ndarray:
    """Pick ``need`` of the candidates (N, 2), ordered strongest first, spread over a grid.

    Each of the ``cols x rows`` buckets may hold ``ceil(quota_total / buckets)`` points counting
    the live ones; buckets below their share are served first, then the strongest leftovers.
    Returns indices into ``cand``.
    """
    if need <= 0 or len(cand) == 0:
        return np.zeros(0, np.int64)
    nb = cols * rows
    quota = int(np.ceil(quota_total / nb))

    def cell(uv: np.ndarray) -> np.ndarray:
        cx = np.clip((uv[:, 0] * cols / width).astype(np.int64), 0, cols - 1)
        cy = np.clip((uv[:, 1] * rows / height).astype(np.int64), 0, rows - 1)
        return cy * cols + cx

    counts = np.bincount(cell(live_uv), minlength=nb) if len(live_uv) else np.zeros(nb, np.int64)
    cc = cell(cand)
    chosen = []
    taken = np.zeros(len(cand), bool)
    for i in range(len(cand)):
        if len(chosen) >= need:
            break
        c = cc[i]
        if counts[c] < quota:
            counts[c] += 1
            chosen.append(i)
            taken[i] = True
    if len(chosen) < need:
        rest = np.flatnonzero(~taken)[: need - len(chosen)]
        chosen.extend(rest.tolist())
    return np.asarray(chosen, np.int64)


_POOL = None
_POOL_PID = None


def _detect_pool():
    """One worker thread per process for deferred detections (trackers come and go; the thread stays)."""
    global _POOL, _POOL_PID
    import os

    if _POOL is None or _POOL_PID != os.getpid():  # a forked child has none of the parent's threads
        from concurrent.futures import ThreadPoolExecutor

        _POOL, _POOL_PID = ThreadPoolExecutor(max_workers=1, thread_name_prefix="klt-detect"), os.getpid()
    return _POOL


_STAMPER: list = []


def _disc_stamper():
    """``(clear_discs, disc_runs)`` of :mod:`.kernels`, or None: without numba, and while this process has not
    loaded numba (importing it, ~0.3 s, costs more than a few hundred frames of cv2.circle calls; the pipeline's
    warm thread loads the kernel while enhance runs, and the tracker takes it up from the next frame on: both
    give the same mask)."""
    if not _STAMPER:
        import sys

        if "numba" not in sys.modules and __package__ + ".kernels" not in sys.modules:
            return None
        try:
            from .kernels import clear_discs, disc_runs
        except ImportError:
            _STAMPER.append(None)
        else:
            _STAMPER.append((clear_discs, disc_runs))
    return _STAMPER[0]


def ratio_image(grey: np.ndarray, box_px: int, eps: float) -> np.ndarray:
    """uint8 ``grey * (128 + eps) / (box mean of grey + eps)``: invariant to a gain that varies slowly over the image.

    A corner's patch scaled by a gain that changes along the track (vignetting towards the border, a lamp's
    falloff, exposure) pulls LK off the corner; on the ratio the patch keeps its values. ~0.5 ms at 640x480.
    """
    import cv2

    f = grey.astype(np.float32)
    mean = cv2.boxFilter(f, -1, (box_px, box_px), borderType=cv2.BORDER_REFLECT)
    mean += np.float32(eps)
    return cv2.convertScaleAbs(cv2.divide(f, mean, scale=128.0 + float(eps)))


class KLTFrontEnd:
    """Shi-Tomasi corners tracked by pyramidal LK with a forward-backward check."""

    name = "klt"

    def __init__(self, cfg: TrackConfig):
        self.cfg = cfg
        self.quality = cfg.effective_quality
        self.next_id = 0
        self.ids, self.uv = _empty()
        self.prev_pyr = None
        self.prev_grey = None
        self.lk_criteria = None
        self._pending = None  # (future of the detection, shape, live corners, need) while it runs

    def reset(self) -> None:
        self.complete()
        self.ids, self.uv = _empty()
        self.prev_pyr = None
        self.prev_grey = None

    def drop(self, ids: np.ndarray) -> None:
        if len(ids) == 0 or len(self.ids) == 0:
            return
        keep = ~np.isin(self.ids, ids)
        self.ids, self.uv = self.ids[keep], self.uv[keep]

    def set_tracks(self, ids: np.ndarray, uv: np.ndarray) -> None:
        """Replace the live tracks (relocalisation); the image of the last :meth:`track` stays the reference."""
        self.complete()
        self.ids = np.asarray(ids, np.int64).copy()
        self.uv = np.asarray(uv, np.float32).reshape(-1, 2).copy()

    def new_ids(self, n: int) -> np.ndarray:
        out = np.arange(self.next_id, self.next_id + n, dtype=np.int64)
        self.next_id += n
        return out

    # ---- building blocks ---------------------------------------------------------------------
    def _pyramid(self, grey: np.ndarray):
        # OpenCV's Python binding (5.x) does not take prebuilt pyramids in calcOpticalFlowPyrLK,
        # so the image itself (or its photometric normalisation) is the "pyramid" handed around.
        if self.cfg.lk_photometric == "ratio":
            return ratio_image(grey, self.cfg.lk_photometric_box_px, self.cfg.lk_photometric_eps)
        return grey

    def flow(self, pyr_a, pyr_b, uv_a: np.ndarray, levels: int | None = None,
             uv_guess: np.ndarray | None = None, fb_levels: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Track ``uv_a`` from image A to B with the FB check; returns (uv_b, ok mask).

        ``fb_levels``: pyramid levels of the backward LK (default: those of the forward one). The
        backward flow starts at ``uv_a`` itself (where a good track returns to), so a good track
        comes back without the coarse levels; fewer levels are cheaper (LK's cost is per point and
        level, the pyramids are ~12 % of it) but let more wrong tracks pass (see ``TrackConfig``).
        """
        import cv2

        cfg = self.cfg
        if len(uv_a) == 0:
            return np.zeros((0, 2), np.float32), np.zeros(0, bool)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, cfg.lk_iterations, 0.03)
        win = (cfg.lk_window, cfg.lk_window)
        lv = cfg.lk_levels if levels is None else levels
        p0 = np.ascontiguousarray(uv_a, np.float32).reshape(-1, 1, 2)
        flags = 0
        guess = None
        if uv_guess is not None:
            guess = np.ascontiguousarray(uv_guess, np.float32).reshape(-1, 1, 2).copy()
            flags = cv2.OPTFLOW_USE_INITIAL_FLOW
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(pyr_a, pyr_b, p0, guess, winSize=win, maxLevel=lv,
                                              criteria=crit, flags=flags)
        blv = lv if fb_levels is None or fb_levels < 0 else min(lv, fb_levels)
        p0r, st2, _ = cv2.calcOpticalFlowPyrLK(pyr_b, pyr_a, p1, p0.copy(), winSize=win, maxLevel=blv,
                                               criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        p1 = p1.reshape(-1, 2)
        fb = np.linalg.norm(p0r.reshape(-1, 2) - p0.reshape(-1, 2), axis=1)
        ok = (st1.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb < cfg.fb_threshold_px)
        ok &= np.isfinite(p1).all(axis=1)
        return p1, ok

    def _inside(self, uv: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        b = self.cfg.border_px
        h, w = shape
        return (uv[:, 0] >= b) & (uv[:, 1] >= b) & (uv[:, 0] < w - 1 - b) & (uv[:, 1] < h - 1 - b)

    def detection_mask(self, shape: tuple[int, int], live_uv: np.ndarray) -> np.ndarray:
        """255 where a new corner may go: inside the border, at least ``min_distance`` from live tracks."""
        import cv2

        h, w = shape
        b = self.cfg.border_px
        mask = np.zeros((h, w), np.uint8)
        mask[b:h - b, b:w - b] = 255
        r = int(self.cfg.min_distance)
        # the disc cv2.circle draws around each track (int(x): towards zero), stamped by one compiled call
        # (track/kernels.py: the same pixels, ~20 us for 200 tracks); without numba one cv2.circle per
        # track (~0.5 ms; numpy fancy indexing was 1.5 ms, session 5)
        c = np.asarray(live_uv, np.float64).reshape(-1, 2)
        c = c[np.isfinite(c).all(axis=1)].astype(np.int64)
        # centres far outside draw nothing either way: clipped there, they stay within cv2's int range
        c = np.clip(c, -r - 1, [w + r, h + r])
        stamp = _disc_stamper()
        if stamp is not None:
            clear, runs = stamp
            clear(mask, np.ascontiguousarray(c), runs(r))
            return mask
        for x, y in c.tolist():
            cv2.circle(mask, (x, y), r, 0, -1)
        return mask

    def _candidates(self, grey: np.ndarray, mask: np.ndarray, need: int):
        import cv2

        cfg = self.cfg
        return cv2.goodFeaturesToTrack(grey, maxCorners=max(3 * need, 2 * cfg.grid_cols * cfg.grid_rows),
                                       qualityLevel=self.quality, minDistance=cfg.min_distance, mask=mask,
                                       blockSize=3, useHarrisDetector=False)

    def _select(self, cand, shape: tuple[int, int], live_uv: np.ndarray, need: int) -> np.ndarray:
        cfg = self.cfg
        if cand is None:
            return np.zeros((0, 2), np.float32)
        cand = cand.reshape(-1, 2)
        h, w = shape
        sel = uniform_select(cand, live_uv, need, w, h, cfg.grid_cols, cfg.grid_rows, cfg.max_corners)
        return cand[sel].astype(np.float32)

    def detect(self, grey: np.ndarray, live_uv: np.ndarray, need: int) -> np.ndarray:
        """New corners (M, 2) float32, at most ``need``, away from ``live_uv``, spread uniformly."""
        if need <= 0:
            return np.zeros((0, 2), np.float32)
        mask = self.detection_mask(grey.shape, live_uv)
        return self._select(self._candidates(grey, mask, need), grey.shape, live_uv, need)

    # ---- per frame ---------------------------------------------------------------------------
    def track(self, grey: np.ndarray, defer_detection: bool = False) -> Tracks:
        """Track the live corners into ``grey`` and replenish them to ``max_corners``.

        ``defer_detection``: the Shi-Tomasi detection of the new corners (~5 ms at 640x480) runs in
        a worker thread (OpenCV releases the GIL) and the returned :class:`Tracks` hold only the
        tracked corners; :meth:`complete` appends the new ones (same corners, ids and order as
        without deferring). A back end does its pose estimation on the tracked corners meanwhile
        (new corners have no 3-D point yet) and calls :meth:`complete` before it needs the full
        set; :meth:`drop` of tracked ids before that is fine.
        """
        self.complete()
        grey = np.ascontiguousarray(grey)
        if self.prev_grey is not None and self.prev_grey.shape != grey.shape:
            log.warning("image size changed from %s to %s: tracks restart", self.prev_grey.shape, grey.shape)
            self.reset()
        pyr = self._pyramid(grey)
        n_tracked = 0
        if self.prev_pyr is not None and len(self.ids):
            uv, ok = self.flow(self.prev_pyr, pyr, self.uv, fb_levels=self.cfg.fb_levels)
            ok &= self._inside(uv, grey.shape)
            self.ids, self.uv = self.ids[ok], uv[ok].astype(np.float32)
            n_tracked = len(self.ids)
        else:
            self.ids, self.uv = _empty()
        need = self.cfg.max_corners - len(self.ids)
        if len(self.ids) >= self.cfg.detect_below * self.cfg.max_corners:
            need = 0  # enough live tracks: no detection on this frame (detect_below < 1)
        self.prev_pyr = pyr
        self.prev_grey = grey
        if defer_detection and need > 0:
            # only the one OpenCV call goes to the worker (it holds the GIL for microseconds): mask
            # and selection stay here, so the worker never queues for the GIL behind Python work
            live = self.uv.copy()
            fut = _detect_pool().submit(self._candidates, grey, self.detection_mask(grey.shape, live), need)
            self._pending = (fut, grey.shape, live, need)
            return Tracks(self.ids.copy(), self.uv.copy(), n_tracked, 0)
        new = self.detect(grey, self.uv, need)
        self._append(new)
        return Tracks(self.ids.copy(), self.uv.copy(), n_tracked, len(new))

    def _append(self, new: np.ndarray) -> None:
        if len(new):
            self.ids = np.concatenate([self.ids, self.new_ids(len(new))])
            self.uv = np.concatenate([self.uv, new]).astype(np.float32)

    def complete(self) -> int:
        """Finish a deferred detection (see :meth:`track`): append its corners; returns how many."""
        pending, self._pending = self._pending, None
        if pending is None:
            return 0
        fut, shape, live, need = pending
        new = self._select(fut.result(), shape, live, need)
        self._append(new)
        return len(new)

    def flow_from(self, grey_a: np.ndarray, uv_a: np.ndarray, levels: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Track points of an older image (a keyframe) into the last tracked image: relocalisation."""
        if self.prev_grey is None:
            return np.zeros((0, 2), np.float32), np.zeros(0, bool)
        lv = self.cfg.lk_levels + 1 if levels is None else levels
        uv, ok = self.flow(self._pyramid(np.ascontiguousarray(grey_a)), self.prev_pyr, uv_a, levels=lv)
        ok &= self._inside(uv, self.prev_grey.shape)
        return uv, ok


class ORBFrontEnd(KLTFrontEnd):
    """ORB-SLAM2-like front end: ORB keypoints, descriptor matching to the previous frame.

    Matched keypoints keep their track id; unmatched ones start new tracks. Keypoints are spread
    over the same grid as the KLT corners (strongest per bucket first).
    """

    name = "orb"

    def __init__(self, cfg: TrackConfig):
        super().__init__(cfg)
        import cv2

        self.orb = cv2.ORB_create(nfeatures=4 * cfg.max_corners, scaleFactor=1.2, nlevels=8, edgeThreshold=19,
                                  fastThreshold=7)
        self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self.desc = None

    def reset(self) -> None:
        super().reset()
        self.desc = None

    def drop(self, ids: np.ndarray) -> None:
        if len(ids) == 0 or len(self.ids) == 0:
            return
        keep = ~np.isin(self.ids, ids)
        self.ids, self.uv = self.ids[keep], self.uv[keep]
        if self.desc is not None:
            self.desc = self.desc[keep]

    def set_tracks(self, ids: np.ndarray, uv: np.ndarray) -> None:
        # descriptors at relocalised positions are not known: keep the ids, describe on next frame
        super().set_tracks(ids, uv)
        self.desc = None

    def track(self, grey: np.ndarray, defer_detection: bool = False) -> Tracks:
        """Detect, describe and match in one pass (``defer_detection`` is accepted and ignored: the
        matching needs this frame's keypoints)."""
        import cv2

        cfg = self.cfg
        h, w = grey.shape
        kps = self.orb.detect(grey, None)
        if kps:
            resp = np.array([k.response for k in kps])
            order = np.argsort(-resp)
            kps = [kps[i] for i in order]
            uvk = np.array([k.pt for k in kps], np.float32)
            sel = uniform_select(uvk, np.zeros((0, 2)), min(2 * cfg.max_corners, len(kps)), w, h,
                                 cfg.grid_cols, cfg.grid_rows, 2 * cfg.max_corners)
            kps = [kps[i] for i in sel]
            kps, desc = self.orb.compute(grey, kps)
        if not kps or desc is None:
            self.ids, self.uv, self.desc = *_empty(), None
            self.prev_grey = grey
            return Tracks(self.ids.copy(), self.uv.copy(), 0, 0)
        uv = np.array([k.pt for k in kps], np.float32)
        ids = np.full(len(kps), -1, np.int64)
        n_tracked = 0
        if self.desc is not None and len(self.desc) and len(desc) >= 2:
            matches = self.matcher.knnMatch(desc, self.desc, k=2)
            used = set()
            for m in matches:
                if len(m) < 2:
                    continue
                a, b2 = m
                if a.distance < 0.8 * b2.distance and a.distance < 64 and a.trainIdx not in used:
                    if np.linalg.norm(uv[a.queryIdx] - self.uv[a.trainIdx]) < 0.25 * w:
                        ids[a.queryIdx] = self.ids[a.trainIdx]
                        used.add(a.trainIdx)
            n_tracked = int((ids >= 0).sum())
        elif len(self.ids) and self.desc is None and self.prev_grey is not None:
            # after set_tracks: adopt ids of keypoints near the relocalised positions
            d = np.linalg.norm(uv[:, None, :] - self.uv[None, :, :], axis=2)
            j = np.argmin(d, axis=1)
            close = d[np.arange(len(uv)), j] < 3.0
            _, first = np.unique(j[close], return_index=True)
            idx = np.flatnonzero(close)[first]
            ids[idx] = self.ids[j[idx]]
            n_tracked = len(idx)
        # keep matched first, then new ones up to max_corners (strongest)
        matched = np.flatnonzero(ids >= 0)
        fresh = np.flatnonzero(ids < 0)[: max(0, cfg.max_corners - len(matched))]
        ids[fresh] = self.new_ids(len(fresh))
        keep = np.concatenate([matched, fresh])
        self.ids, self.uv, self.desc = ids[keep], uv[keep], desc[keep]
        self.prev_grey = grey
        self.prev_pyr = None
        return Tracks(self.ids.copy(), self.uv.copy(), n_tracked, len(fresh))

    def flow_from(self, grey_a: np.ndarray, uv_a: np.ndarray, levels: int | None = None):
        if self.prev_grey is None:
            return np.zeros((0, 2), np.float32), np.zeros(0, bool)
        self.prev_pyr = self._pyramid(self.prev_grey)
        return super().flow_from(grey_a, uv_a, levels)


def make_frontend(cfg: TrackConfig, mode: str | None = None) -> KLTFrontEnd:
    """The front end the config names (``klt``, ``klt-lowq`` or ``orb``) for a back end of ``mode``
    (``lk_photometric: auto`` is ``ratio`` for ``rgbd``, else ``none``)."""
    if cfg.lk_photometric == "auto":
        cfg = replace(cfg, lk_photometric="ratio" if mode == "rgbd" else "none")
    if cfg.frontend == "orb":
        return ORBFrontEnd(cfg)
    return KLTFrontEnd(cfg)
