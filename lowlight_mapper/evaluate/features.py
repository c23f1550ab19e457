"""Enhancement metrics that matter for SLAM: corners, coverage, repeatability, KLT tracks confirmed by truth.

All functions take grey images as ``(H, W) float32 in [0, 1]`` (or uint8, converted) and are
deterministic.

* :func:`corners_abs` Shi-Tomasi corners whose minimum-eigenvalue response
  (``cv2.cornerMinEigenVal``, 3x3 block, 3x3 Sobel, on the [0, 1] image) is above an ABSOLUTE
  threshold ``CORNER_THRESHOLD``, after 7 px non-maximum suppression. OpenCV's relative
  ``qualityLevel`` rescales the threshold with the strongest corner and so hides how much
  contrast an enhancer really gives; an absolute threshold does not. ``CORNER_THRESHOLD = 1e-4``
  is reached by an ideal checkerboard crossing of about 4.5 grey levels (of 255) contrast (the
  response grows with the square of the contrast: 0.12 for a 0.2/0.8 checkerboard); it is about
  the median response of a well-lit 7-Scenes kitchen frame, which holds ~2000 corners above it.
* :func:`coverage` share of grid cells (``cell`` px square) holding at least one corner.
* :func:`repeatability` share of corners found again (within ``eps`` px) after a known homography:
  the raw frame is warped, both views are enhanced independently, corners are detected in both
  and matched through H (Schmid et al.: matches / min(count in the common area)).
* :func:`gradient_mean`, :func:`exposure_error` (mean over 16x16 patches of ``|Y - 0.5|``,
  mid-grey, deliberately not the training target E = 0.6).
* :func:`klt_confirmed` KLT tracks from frame t to t+k (pyramidal LK, 21x21, 3 levels,
  forward-backward check 1 px) whose end lands within ``tol_px`` of where the depth of frame t and
  the true poses put the corner: the tracking metric closest to what visual odometry needs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CORNER_THRESHOLD = 1e-4
NMS_PX = 7


def _f32(img: np.ndarray) -> np.ndarray:
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    return np.asarray(img, dtype=np.float32)


def corner_response(img: np.ndarray) -> np.ndarray:
    """Minimum eigenvalue of the structure tensor (``cv2.cornerMinEigenVal``, block 3, Sobel 3)."""
    import cv2

    return cv2.cornerMinEigenVal(_f32(img), blockSize=3, ksize=3)


def corners_abs(img: np.ndarray, threshold: float = CORNER_THRESHOLD, nms_px: int = NMS_PX,
                max_corners: int | None = None, mask: np.ndarray | None = None) -> np.ndarray:
    """``(N, 2) float32`` (x, y) of corners above an absolute response threshold, strongest first."""
    import cv2

    r = corner_response(img)
    if mask is not None:
        r = np.where(mask, r, 0.0).astype(np.float32)
    dil = cv2.dilate(r, cv2.getStructuringElement(cv2.MORPH_RECT, (nms_px, nms_px)))
    b = 3  # the border rows of the response are unreliable
    keep = (r >= threshold) & (r >= dil)
    keep[:b], keep[-b:], keep[:, :b], keep[:, -b:] = False, False, False, False
    ys, xs = np.nonzero(keep)
    order = np.argsort(-r[ys, xs], kind="stable")
    ys, xs = ys[order], xs[order]
    # plateaus (equal responses, e.g. a crossing of a perfect checkerboard) survive the dilation
    # test with several pixels: greedy suppression, strongest first, within nms_px // 2
    rad = nms_px // 2
    taken = np.zeros(r.shape, bool)
    sel = []
    for y, x in zip(ys.tolist(), xs.tolist()):
        if taken[y, x]:
            continue
        sel.append((x, y))
        taken[max(0, y - rad) : y + rad + 1, max(0, x - rad) : x + rad + 1] = True
        if max_corners and len(sel) >= max_corners:
            break
    return np.array(sel, np.float32).reshape(-1, 2)


def coverage(pts: np.ndarray, shape: tuple[int, int], cell: int = 40) -> float:
    """Share of ``cell`` x ``cell`` grid cells holding at least one point."""
    h, w = shape[:2]
    gw, gh = max(1, int(np.ceil(w / cell))), max(1, int(np.ceil(h / cell)))
    if len(pts) == 0:
        return 0.0
    cx = np.clip((pts[:, 0] // cell).astype(int), 0, gw - 1)
    cy = np.clip((pts[:, 1] // cell).astype(int), 0, gh - 1)
    return float(len(set(zip(cx.tolist(), cy.tolist())))) / (gw * gh)


def gradient_mean(img: np.ndarray) -> float:
    """Mean Sobel gradient magnitude of the [0, 1] image (per pixel, Sobel normalised by 1/8)."""
    import cv2

    x = _f32(img)
    gx = cv2.Sobel(x, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(x, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return float(np.sqrt(gx * gx + gy * gy).mean())


def exposure_error(img: np.ndarray, level: float = 0.5, patch: int = 16) -> float:
    """Mean over non-overlapping ``patch`` x ``patch`` patches of ``|patch mean - level|``."""
    x = _f32(img)
    h, w = (x.shape[0] // patch) * patch, (x.shape[1] // patch) * patch
    if h == 0 or w == 0:
        return float(abs(x.mean() - level))
    p = x[:h, :w].reshape(h // patch, patch, w // patch, patch).mean(axis=(1, 3))
    return float(np.abs(p - level).mean())


def random_homography(shape: tuple[int, int], rng: np.random.Generator, strength: float = 0.12) -> np.ndarray:
    """A random plausible homography (rotation <= 15 deg, scale 0.85-1.15, perspective corner jitter)."""
    h, w = shape[:2]
    src = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    jitter = rng.uniform(-strength, strength, (4, 2)) * np.float32([w, h])
    ang = np.deg2rad(rng.uniform(-15, 15))
    s = rng.uniform(0.85, 1.15)
    c = np.float32([w / 2, h / 2])
    R = s * np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]], np.float32)
    dst = ((src - c) @ R.T + c + jitter).astype(np.float32)
    import cv2

    return cv2.getPerspectiveTransform(src, dst).astype(np.float64)


def warp(img: np.ndarray, H: np.ndarray) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    return cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _apply_h(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    p = np.c_[pts.astype(np.float64), np.ones(len(pts))] @ H.T
    return (p[:, :2] / p[:, 2:3]).astype(np.float32)


def repeatability(pts_a: np.ndarray, pts_b: np.ndarray, H: np.ndarray, shape: tuple[int, int], eps: float = 2.0,
                  margin: int = 8) -> float:
    """Corners of view A found again in view B = warp(A, H), within ``eps`` px, in the common area."""
    from scipy.spatial import cKDTree

    h, w = shape[:2]
    if len(pts_a) == 0 or len(pts_b) == 0:
        return 0.0
    a_in_b = _apply_h(H, pts_a)
    inside_a = (a_in_b[:, 0] >= margin) & (a_in_b[:, 0] < w - margin) & (a_in_b[:, 1] >= margin) & (a_in_b[:, 1] < h - margin)
    b_in_a = _apply_h(np.linalg.inv(H), pts_b)
    inside_b = (b_in_a[:, 0] >= margin) & (b_in_a[:, 0] < w - margin) & (b_in_a[:, 1] >= margin) & (b_in_a[:, 1] < h - margin)
    na, nb = int(inside_a.sum()), int(inside_b.sum())
    if min(na, nb) == 0:
        return 0.0
    tree = cKDTree(pts_b[inside_b])
    d, _ = tree.query(a_in_b[inside_a], k=1)
    return float((d <= eps).sum()) / min(na, nb)


@dataclass
class KLTPairResult:
    """Outcome of :func:`klt_confirmed` for one frame pair."""

    corners: int  # corners detected in frame t that have depth
    tracked: int  # of those, tracked to t+k (LK status and forward-backward check)
    confirmed: int  # of those, landing within tol_px of the ground-truth reprojection

    @property
    def share(self) -> float:
        return self.confirmed / self.tracked if self.tracked else 0.0


def gt_flow(uv: np.ndarray, depth_m: np.ndarray, K: np.ndarray, world_from_cam_a: np.ndarray,
            world_from_cam_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where pixels ``uv`` of view a land in view b (depth of a + true poses); ``(uv_b (N, 2), valid (N,))``."""
    h, w = depth_m.shape
    ui = np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)
    vi = np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1)
    z = depth_m[vi, ui].astype(np.float64)
    valid = z > 0
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    p = np.stack([(uv[:, 0] - cx) / fx * z, (uv[:, 1] - cy) / fy * z, z], 1)
    b_from_a = np.linalg.inv(world_from_cam_b) @ world_from_cam_a
    q = p @ b_from_a[:3, :3].T + b_from_a[:3, 3]
    valid &= q[:, 2] > 1e-6
    zq = np.where(valid, q[:, 2], 1.0)
    uv_b = np.stack([fx * q[:, 0] / zq + cx, fy * q[:, 1] / zq + cy], 1)
    return uv_b.astype(np.float32), valid


def klt_confirmed(img_a: np.ndarray, img_b: np.ndarray, depth_a_m: np.ndarray, K: np.ndarray,
                  world_from_cam_a: np.ndarray, world_from_cam_b: np.ndarray, tol_px: float = 3.0,
                  max_corners: int = 1000, threshold: float = CORNER_THRESHOLD, fb_px: float = 1.0) -> KLTPairResult:
    """KLT tracks a -> b confirmed by ground truth (see the module docstring)."""
    import cv2

    a8 = np.clip(_f32(img_a) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    b8 = np.clip(_f32(img_b) * 255.0 + 0.5, 0, 255).astype(np.uint8)
    pts = corners_abs(img_a, threshold, NMS_PX, max_corners=None)
    if len(pts):
        uv_gt, valid = gt_flow(pts, depth_a_m, K, world_from_cam_a, world_from_cam_b)
        h, w = a8.shape
        valid &= (uv_gt[:, 0] >= 0) & (uv_gt[:, 0] < w) & (uv_gt[:, 1] >= 0) & (uv_gt[:, 1] < h)
        pts, uv_gt = pts[valid][:max_corners], uv_gt[valid][:max_corners]
    if len(pts) == 0:
        return KLTPairResult(0, 0, 0)
    lk = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    p0 = pts.reshape(-1, 1, 2)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(a8, b8, p0, None, **lk)
    p0r, st2, _ = cv2.calcOpticalFlowPyrLK(b8, a8, p1, None, **lk)
    fb = np.linalg.norm((p0r - p0).reshape(-1, 2), axis=1)
    ok = (st.ravel() == 1) & (st2.ravel() == 1) & (fb <= fb_px)
    err = np.linalg.norm(p1.reshape(-1, 2) - uv_gt, axis=1)
    conf = ok & (err <= tol_px)
    return KLTPairResult(int(len(pts)), int(ok.sum()), int(conf.sum()))


def photo_metrics(enhanced: np.ndarray, threshold: float = CORNER_THRESHOLD, cell: int = 40) -> dict:
    """Corners (absolute threshold), coverage, corners x coverage, gradient, brightness, exposure error."""
    x = _f32(enhanced)
    pts = corners_abs(x, threshold)
    cov = coverage(pts, x.shape, cell)
    return {"corners": len(pts), "coverage": cov, "corners_x_coverage": len(pts) * cov,
            "gradient": gradient_mean(x), "brightness": float(x.mean()), "exposure_error": exposure_error(x)}


def flicker(frames: list[np.ndarray], blur_sigma: float = 4.0) -> dict:
    """Frame-to-frame change of a static scene under constant light.

    ``mean_change``: mean |difference of mean brightness| of consecutive frames (grey levels);
    ``lowpass_change``: mean |difference| of consecutive frames blurred with ``blur_sigma`` (grey
    levels; sensor noise averaged out, illumination/brightness changes kept); ``relative_change``:
    ``lowpass_change`` divided by the mean brightness (a pure gain leaves it unchanged, so an
    enhancer adds flicker only if it raises this above the raw frames' value).
    """
    import cv2

    if len(frames) < 2:
        return {"mean_change": 0.0, "lowpass_change": 0.0, "relative_change": 0.0}
    x = [_f32(f) * 255.0 for f in frames]
    means = np.array([f.mean() for f in x])
    lp = [cv2.GaussianBlur(f, (0, 0), blur_sigma) for f in x]
    lpc = np.mean([np.abs(lp[i] - lp[i - 1]).mean() for i in range(1, len(lp))])
    level = float(means.mean())
    return {"mean_change": float(np.abs(np.diff(means)).mean()), "lowpass_change": float(lpc),
            "relative_change": float(lpc / level) if level > 0 else 0.0}
