"""The evaluate stage: trajectory and mesh accuracy of a run against the recording's ground truth.

``evaluate_stage(cfg, seq, run, out_dir)`` with ``run`` a dict of stage folders
(``{"20_track": Path, "30_refine": Path, "40_fuse": Path, "50_export": Path, ...}``) writes:

- ``metrics.json``: flat headline numbers (``ate_rmse_m``, ``ate_se3_rmse_m``, ``vo_ate_rmse_m``,
  ``rpe_trans_rmse_m``, ``rpe_rot_rmse_deg``, ``fscore``, ``precision``, ``recall``,
  ``accuracy_m``, ``completeness_m``, ``chamfer_m``, tracking and enhancement summaries) and the
  full results under ``ate``, ``vo_ate``, ``rpe``, ``mesh``;
- ``groundtruth.tum``: the ground truth used (the report draws it);
- ``ate_errors.csv``: per-pose ATE of the refined trajectory (``timestamp,error_m``).

The refined trajectory (``30_refine/trajectory.tum``) is aligned to the ground truth as
``cfg.align`` says (``sim3`` also reports the rigid ``se3`` ATE beside it: an RGB-D run should
show both close). The mesh (``50_export/mesh.ply``, else ``40_fuse/mesh.ply``) is moved into the
ground-truth frame by the rigid transform that best maps the estimated poses onto the true ones
(:func:`pose_alignment`; depth meshes are metric; without depth the ATE alignment) (and the inverse of a site-frame transform
the fuse stage applied), optionally refined by ICP, then compared with ``seq.gt_mesh_path``
(accuracy / completeness / F-score at ``cfg.fscore_threshold``; ``cfg.mesh_crop="observed"`` keeps
the ground-truth surface some camera of the ground-truth path saw, so unvisited rooms do not count).
"""

from __future__ import annotations

import csv
import json
import logging
from pathlib import Path

import numpy as np

from ..errors import InputError, StageError
from ..geometry import Trajectory
from .config import EvaluateConfig

log = logging.getLogger(__name__)

STAGE_VERSION = 3


def _num(x):
    return None if x is None or (isinstance(x, float) and not np.isfinite(x)) else x


def _trajectory_metrics(cfg: EvaluateConfig, est: Trajectory, gt: Trajectory) -> dict:
    from .ate import ate, rpe

    a = ate(est, gt, align=cfg.align, max_dt=cfg.max_dt)
    out = {"ate": a.to_dict(), "_ate": a}
    if cfg.align == "sim3":
        out["ate_se3"] = ate(est, gt, align="se3", max_dt=cfg.max_dt).to_dict()
    try:
        r = rpe(est, gt, delta=cfg.rpe_delta, unit="frames", align="se3" if cfg.align != "none" else "none",
                max_dt=cfg.max_dt)
        out["rpe"] = r.to_dict()
    except InputError as e:
        log.warning("RPE not computed: %s", e)
    return out


def pose_alignment(est: Trajectory, gt: Trajectory, max_dt: float = 0.02) -> np.ndarray:
    """Rigid ``gt_from_est`` (4x4) fitted to whole poses: chordal mean rotation, then mean translation.

    Umeyama on positions alone leaves the rotation about a nearly straight path undetermined (a robot
    driving down a corridor): the mesh would be rolled about the path and its walls miss the truth
    by decimetres. Orientations pin that down: ``R = argmin sum ||R E_i - G_i||_F``, ``t = mean(g_i - R e_i)``.
    """
    from ..geometry import associate_timestamps

    ia, ib = associate_timestamps(est.timestamps, gt.timestamps, max_dt)
    if len(ia) == 0:
        raise InputError(None, "no estimated pose has ground truth within max_dt")
    E, G = est.world_from_cam[ia], gt.world_from_cam[ib]
    M = np.einsum("nij,nkj->ik", G[:, :3, :3], E[:, :3, :3])  # sum G_R E_R^T
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = (G[:, :3, 3] - E[:, :3, 3] @ R.T).mean(0)
    return T


def tracking_summary(track_dir: Path | None) -> dict:
    """Share of frames per status and mean corners / tracked / inliers from ``20_track/frames.csv``."""
    if track_dir is None or not (track_dir / "frames.csv").is_file():
        return {}
    with open(track_dir / "frames.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    out: dict = {"frames": len(rows)}
    for s in ("tracked", "relocalised", "lost", "new_segment"):
        out[f"{s}_share"] = round(sum(1 for r in rows if r.get("status") == s) / len(rows), 4)
    for k in ("corners", "tracked", "inliers"):
        vals = [float(r[k]) for r in rows if r.get(k) not in (None, "", "nan")]
        if vals:
            out[f"mean_{k}"] = round(float(np.mean(vals)), 2)
    out["keyframes"] = sum(1 for r in rows if r.get("keyframe") in ("1", "True", "true"))
    return out


def enhance_summary(enhance_dir: Path | None) -> dict:
    if enhance_dir is None or not (enhance_dir / "brightness.csv").is_file():
        return {}
    with open(enhance_dir / "brightness.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}

    def col(k):
        return np.array([float(r[k]) for r in rows if r.get(k) not in (None, "")])

    raw, enh, ms = col("raw_mean"), col("enhanced_mean"), col("ms")
    return {"raw_mean": round(float(raw.mean()), 2) if len(raw) else None,
            "enhanced_mean": round(float(enh.mean()), 2) if len(enh) else None,
            "darkest_raw_mean": round(float(raw.min()), 2) if len(raw) else None,
            "ms_per_frame": round(float(np.median(ms)), 2) if len(ms) else None}


def _mesh_path(run: dict) -> Path | None:
    for stage in ("50_export", "40_fuse"):
        d = run.get(stage)
        if d is not None and (Path(d) / "mesh.ply").is_file():
            return Path(d) / "mesh.ply"
    return None


def mesh_metrics(cfg: EvaluateConfig, seq, mesh_path: Path, gt_mesh: Path, world_from_est: np.ndarray,
                 gt_traj: Trajectory | None) -> dict:
    """Accuracy / completeness / F-score of ``mesh_path`` moved by ``world_from_est`` (4x4) into GT's frame."""
    from .mesh import CROPS, icp_align, load_surface, observed_mask, surface_metrics

    if cfg.mesh_crop not in CROPS:
        raise StageError(f"evaluate.mesh_crop must be one of {', '.join(CROPS)}, got {cfg.mesh_crop!r}")
    rec_pts, rec_mesh = load_surface(mesh_path, cfg.mesh_samples, 0)
    gt_pts, gt_mesh_o3d = load_surface(gt_mesh, cfg.mesh_samples, 1)
    T = np.asarray(world_from_est, dtype=np.float64)
    site = mesh_path.parent / "site_from_world.txt"
    if not site.is_file() and mesh_path.parent.name == "50_export":
        site = mesh_path.parent.parent / "40_fuse" / "site_from_world.txt"
    if site.is_file():  # the fuse stage moved the mesh into a site frame: undo it first
        T = T @ np.linalg.inv(np.loadtxt(site).reshape(4, 4))
    pts = rec_pts @ T[:3, :3].T + T[:3, 3]
    out: dict = {"mesh": str(mesh_path), "gt_mesh": str(gt_mesh), "crop": cfg.mesh_crop, "icp": None}
    if cfg.mesh_icp:
        T_icp, info = icp_align(pts, gt_pts, cfg.fscore_threshold)
        pts = pts @ T_icp[:3, :3].T + T_icp[:3, 3]
        T = T_icp @ T
        out["icp"] = info
    n_gt = len(gt_pts)
    if cfg.mesh_crop == "bbox":
        m = 2 * cfg.fscore_threshold
        lo, hi = pts.min(0) - m, pts.max(0) + m
        gt_pts = gt_pts[np.all((gt_pts >= lo) & (gt_pts <= hi), axis=1)]
    elif cfg.mesh_crop == "observed" and gt_mesh_o3d is not None and gt_traj is not None:
        gt_pts = gt_pts[observed_mask(gt_mesh_o3d, gt_pts, gt_traj.world_from_cam, seq.intrinsics,
                                      tol=max(cfg.fscore_threshold, 0.02), min_views=cfg.mesh_min_views)]
        out["min_views"] = cfg.mesh_min_views
    if len(gt_pts) == 0:
        raise StageError(f"{mesh_path}: no ground-truth surface left after crop={cfg.mesh_crop!r}")
    out["gt_kept_fraction"] = round(len(gt_pts) / n_gt, 4)
    out["world_from_mesh"] = T.round(6).tolist()
    out.update(surface_metrics(pts, gt_pts, cfg.fscore_threshold, rec_mesh, gt_mesh_o3d, rec_transform=T))
    return out


def _has_poses(path: Path) -> bool:
    try:
        return any(ln.strip() and not ln.lstrip().startswith("#") for ln in path.read_text().splitlines())
    except OSError:
        return False


def evaluate_stage(cfg: EvaluateConfig, seq, run: dict, out_dir: str | Path) -> dict:
    """Evaluate a run against ``seq.groundtruth`` / ``seq.gt_mesh_path``; writes ``metrics.json``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = {k: Path(v) for k, v in run.items() if v is not None}
    gt = seq.groundtruth
    metrics: dict = {"align": cfg.align, "max_dt": cfg.max_dt}
    metrics["tracking"] = tracking_summary(run.get("20_track"))
    metrics["enhancement"] = enhance_summary(run.get("10_enhance"))
    n_frames = len(seq)
    world_from_est = np.eye(4)
    tm = None
    if gt is not None and len(gt):
        gt.write_tum(out_dir / "groundtruth.tum", header="ground truth of the recording (world_from_cam)")
        est_file = None
        for stage in ("30_refine", "20_track"):
            if stage in run and (run[stage] / "trajectory.tum").is_file():
                est_file = run[stage] / "trajectory.tum"
                break
        if est_file is None:
            raise StageError("evaluate: the run has no trajectory.tum (20_track / 30_refine)")
        est = Trajectory.read_tum(est_file) if _has_poses(est_file) else None
        try:
            if est is None:
                raise InputError(est_file, "no poses (tracking never initialised)")
            tm = _trajectory_metrics(cfg, est, gt)
        except InputError as e:
            # too few poses to align (e.g. a monocular run that never initialised): say so, go on
            log.warning("trajectory not evaluated: %s", e)
            metrics["trajectory"] = str(est_file)
            metrics["trajectory_not_evaluated"] = str(e)
            metrics["pose_coverage"] = round((0 if est is None else len(est)) / n_frames, 4) if n_frames else None
            tm = None
    if gt is not None and len(gt) and tm is not None:
        a = tm.pop("_ate")
        world_from_est = a.alignment.matrix()
        if getattr(seq, "has_depth", False):
            # a depth camera's mesh is metric: move it rigidly, by the whole poses (see pose_alignment)
            world_from_est = pose_alignment(est, gt, cfg.max_dt)
            metrics["mesh_alignment"] = "rigid, from poses"
        metrics.update({
            "trajectory": str(est_file),
            "ate_rmse_m": a.rmse, "ate_mean_m": a.mean, "ate_median_m": a.median, "ate_max_m": a.max,
            "ate_scale": a.scale, "poses_matched": a.n_matched,
            "pose_coverage": round(len(est) / n_frames, 4) if n_frames else None,
            "ate": tm["ate"],
        })
        if "ate_se3" in tm:
            metrics["ate_se3_rmse_m"] = tm["ate_se3"]["rmse"]
            metrics["ate_se3"] = tm["ate_se3"]
        if "rpe" in tm:
            metrics["rpe_trans_rmse_m"] = tm["rpe"]["trans_m"]["rmse"]
            metrics["rpe_rot_rmse_deg"] = tm["rpe"]["rot_deg"]["rmse"]
            metrics["rpe"] = tm["rpe"]
        with open(out_dir / "ate_errors.csv", "w") as f:
            f.write("timestamp,error_m\n")
            for t, e in zip(a.timestamps, a.errors):
                f.write(f"{t:.9f},{e:.6f}\n")
        # the VO trajectory too: what refinement bought
        vo_file = run.get("20_track", Path("/nonexistent")) / "trajectory.tum"
        if vo_file.is_file() and vo_file != est_file:
            try:
                vo = _trajectory_metrics(cfg, Trajectory.read_tum(vo_file), gt)
                metrics["vo_ate_rmse_m"] = vo["ate"]["rmse"]
                metrics["vo_ate"] = vo["ate"]
            except InputError as e:
                log.warning("VO trajectory not evaluated: %s", e)
        log.info("evaluate: ATE RMSE %.4f m (%s, %d poses)%s", a.rmse, cfg.align, a.n_matched,
                 f", VO {metrics['vo_ate_rmse_m']:.4f} m" if "vo_ate_rmse_m" in metrics else "")
    mesh = _mesh_path(run)
    gt_mesh = getattr(seq, "gt_mesh_path", None)
    if mesh is not None and gt_mesh is not None and Path(gt_mesh).is_file():
        if gt is None and cfg.align != "none":
            log.warning("no ground-truth trajectory: the mesh is compared in its own frame")
        m = mesh_metrics(cfg, seq, mesh, Path(gt_mesh), world_from_est, gt)
        metrics["mesh"] = m
        for k in ("fscore", "precision", "recall", "accuracy_m", "completeness_m", "chamfer_m"):
            metrics[k] = m[k]
        metrics["fscore_threshold_m"] = m["threshold_m"]
        log.info("evaluate: mesh F-score@%.0fcm %.3f (precision %.3f, recall %.3f, crop %s)", m["threshold_m"] * 100,
                 m["fscore"], m["precision"], m["recall"], cfg.mesh_crop)
    metrics = json.loads(json.dumps(metrics, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    headline = {k: _num(metrics.get(k)) for k in ("ate_rmse_m", "ate_se3_rmse_m", "vo_ate_rmse_m", "rpe_trans_rmse_m",
                                                   "fscore", "accuracy_m", "completeness_m") if k in metrics}
    return {**headline, "files": sorted(p.name for p in out_dir.iterdir())}
