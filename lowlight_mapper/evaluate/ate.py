"""Trajectory accuracy: absolute trajectory error (ATE) and relative pose error (RPE).

Both take ``world_from_cam`` trajectories (:class:`~lowlight_mapper.geometry.Trajectory`),
associate them by nearest timestamp (``max_dt``, one-to-one, as TUM's tools), optionally align
the estimate to the ground truth with Umeyama (``sim3``: rotation, translation and scale,
for monocular estimates; ``se3``: rigid; ``none``), and report statistics in metres / degrees.

The definitions follow the TUM RGB-D benchmark and evo (Grupp, 2017), and the numbers agree with
``evo_ape tum GT EST -a [-s]`` and ``evo_rpe`` to better than 1e-4 m (tested):

* ATE: ``|| t_gt_i - (s R t_est_i + t) ||`` over associated poses.
* RPE over index pairs ``(i, j)`` (``delta`` frames apart, or ``delta`` metres of ground-truth
  path): ``E = (gt_i^-1 gt_j)^-1 (est_i^-1 est_j)``; translational error ``||trans(E)||`` (m),
  rotational error ``angle(E)`` (degrees). The estimate is aligned first (the scale matters for
  the translational part).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry import Sim3, Trajectory, associate_timestamps, invert_pose, rotation_angle_deg, umeyama

ALIGNS = ("sim3", "se3", "none")


def _stats(e: np.ndarray) -> dict[str, float]:
    e = np.asarray(e, dtype=np.float64)
    if len(e) == 0:
        return {k: float("nan") for k in ("rmse", "mean", "median", "std", "min", "max")}
    return {
        "rmse": float(np.sqrt(np.mean(e**2))),
        "mean": float(np.mean(e)),
        "median": float(np.median(e)),
        "std": float(np.std(e)),
        "min": float(np.min(e)),
        "max": float(np.max(e)),
    }


class _DictLike:
    """Results read as attributes or as a mapping (``r.rmse`` or ``r["rmse"]``)."""

    def __getitem__(self, key: str) -> Any:
        return getattr(self, key)

    def keys(self):
        return self.to_dict().keys()

    def to_dict(self) -> dict:  # pragma: no cover - overridden
        raise NotImplementedError


@dataclass
class AteResult(_DictLike):
    """Absolute trajectory error. Numbers in metres; ``scale`` is the Sim(3) scale (1 for se3/none)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    n_matched: int
    n_est: int
    n_gt: int
    scale: float
    align: str
    alignment: Sim3
    timestamps: np.ndarray = field(repr=False)  # (N,) of the associated estimate poses
    errors: np.ndarray = field(repr=False)  # (N,) metres
    est_aligned_xyz: np.ndarray = field(repr=False)  # (N, 3) the estimate in the ground truth's frame
    gt_xyz: np.ndarray = field(repr=False)  # (N, 3)

    def to_dict(self) -> dict:
        return {
            "rmse": self.rmse, "mean": self.mean, "median": self.median, "std": self.std,
            "min": self.min, "max": self.max, "n_matched": self.n_matched, "n_est": self.n_est,
            "n_gt": self.n_gt, "scale": self.scale, "align": self.align,
            "alignment": self.alignment.matrix().tolist(),
        }


@dataclass
class RpeResult(_DictLike):
    """Relative pose error: translational (m) and rotational (degrees) statistics over pairs."""

    trans: dict
    rot: dict
    n_pairs: int
    delta: float
    unit: str
    align: str
    scale: float
    pairs: np.ndarray = field(repr=False)  # (P, 2) indices into the associated poses
    trans_errors: np.ndarray = field(repr=False)
    rot_errors_deg: np.ndarray = field(repr=False)

    @property
    def trans_rmse(self) -> float:
        return self.trans["rmse"]

    @property
    def rot_rmse_deg(self) -> float:
        return self.rot["rmse"]

    def to_dict(self) -> dict:
        return {"trans_m": dict(self.trans), "rot_deg": dict(self.rot), "n_pairs": self.n_pairs,
                "delta": self.delta, "unit": self.unit, "align": self.align, "scale": self.scale}


def associate(est: Trajectory, gt: Trajectory, max_dt: float = 0.02, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Indices ``(i_est, i_gt)`` of poses associated by nearest timestamp within ``max_dt`` seconds."""
    if len(est) == 0 or len(gt) == 0:
        return np.zeros(0, int), np.zeros(0, int)
    return associate_timestamps(est.timestamps, gt.timestamps, max_dt, offset=offset)


def align_trajectories(est_xyz: np.ndarray, gt_xyz: np.ndarray, align: str = "sim3") -> Sim3:
    """Umeyama alignment of estimate positions onto ground truth (``gt ~ s R est + t``)."""
    if align not in ALIGNS:
        raise ValueError(f"align must be one of {ALIGNS}, got {align!r}")
    if align == "none":
        return Sim3()
    if len(est_xyz) < 3:
        raise InputError(None, f"only {len(est_xyz)} associated poses: at least 3 are needed to align ({align})")
    return umeyama(est_xyz, gt_xyz, with_scale=(align == "sim3"))


def ate(est: Trajectory, gt: Trajectory, align: str = "sim3", max_dt: float = 0.02, offset: float = 0.0) -> AteResult:
    """Absolute trajectory error of ``est`` against ``gt`` (both ``world_from_cam``).

    Args:
        align: ``sim3`` (scale too: monocular), ``se3`` (rigid) or ``none``.
        max_dt: association window in seconds (TUM tools: 0.02; evo's default: 0.01).
        offset: added to the ground-truth timestamps before association.

    Raises:
        InputError: when fewer than 3 poses (1 with ``align="none"``) associate.
    """
    if align not in ALIGNS:
        raise ValueError(f"align must be one of {ALIGNS}, got {align!r}")
    ie, ig = associate(est, gt, max_dt, offset)
    need = 1 if align == "none" else 3
    if len(est) < need:
        raise InputError(None, f"the estimate has only {len(est)} pose(s) (need {need} to align)")
    if len(ie) < need:
        raise InputError(None, f"only {len(ie)} of {len(est)} estimated poses have ground truth within "
                               f"{max_dt} s (need {need}); are the timestamps in the same clock?")
    p_est = est.positions_xyz[ie]
    p_gt = gt.positions_xyz[ig]
    sim = align_trajectories(p_est, p_gt, align)
    aligned = sim.apply_points(p_est)
    err = np.linalg.norm(aligned - p_gt, axis=1)
    return AteResult(**_stats(err), n_matched=int(len(ie)), n_est=len(est), n_gt=len(gt), scale=float(sim.s),
                     align=align, alignment=sim, timestamps=est.timestamps[ie], errors=err,
                     est_aligned_xyz=aligned, gt_xyz=p_gt)


def _pairs(gt_poses: np.ndarray, delta: float, unit: str, all_pairs: bool, rel_tol: float = 0.1) -> np.ndarray:
    n = len(gt_poses)
    if unit == "frames":
        d = int(delta)
        if d < 1:
            raise ValueError("RPE delta in frames must be >= 1")
        if all_pairs:
            return np.array([(i, i + d) for i in range(n - d)], dtype=int).reshape(-1, 2)
        ids = np.arange(0, n, d)
        return np.stack([ids[:-1], ids[1:]], 1).astype(int) if len(ids) > 1 else np.zeros((0, 2), int)
    if unit == "m":
        if delta <= 0:
            raise ValueError("RPE delta in metres must be > 0")
        p = gt_poses[:, :3, 3]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        out = []
        i = 0
        while i < n - 1:
            j = int(np.searchsorted(s, s[i] + delta - 1e-9 * max(delta, 1.0), side="left"))  # float slack
            if j >= n:
                break
            if abs((s[j] - s[i]) - delta) <= rel_tol * delta:
                out.append((i, j))
            i = i + 1 if all_pairs else j
        return np.array(out, dtype=int).reshape(-1, 2)
    raise ValueError(f"RPE unit must be 'frames' or 'm', got {unit!r}")


def rpe(est: Trajectory, gt: Trajectory, delta: float = 1, unit: str = "frames", align: str = "se3",
        max_dt: float = 0.02, all_pairs: bool = False, offset: float = 0.0) -> RpeResult:
    """Relative pose error over pairs ``delta`` frames (or metres of ground-truth path) apart.

    ``all_pairs=False`` (evo's default) uses consecutive non-overlapping pairs; True, every start.
    ``align="sim3"`` rescales the estimate first (the rigid part cancels in relative motion).
    """
    if align not in ALIGNS:
        raise ValueError(f"align must be one of {ALIGNS}, got {align!r}")
    ie, ig = associate(est, gt, max_dt, offset)
    if len(ie) < 2:
        raise InputError(None, f"only {len(ie)} estimated poses have ground truth within {max_dt} s: RPE needs 2")
    E = est.world_from_cam[ie]
    G = gt.world_from_cam[ig]
    sim = Sim3()
    if align != "none" and len(ie) >= 3:
        sim = align_trajectories(E[:, :3, 3], G[:, :3, 3], align)
        E = sim.apply_poses(E)
    pairs = _pairs(G, delta, unit, all_pairs)
    if len(pairs) == 0:
        raise InputError(None, f"no pose pairs {delta} {unit} apart among {len(ie)} associated poses")
    i, j = pairs[:, 0], pairs[:, 1]
    rel_gt = invert_pose(G[i]) @ G[j]
    rel_est = invert_pose(E[i]) @ E[j]
    err = invert_pose(rel_gt) @ rel_est
    te = np.linalg.norm(err[:, :3, 3], axis=1)
    re = rotation_angle_deg(err[:, :3, :3])
    return RpeResult(trans=_stats(te), rot=_stats(re), n_pairs=int(len(pairs)), delta=float(delta), unit=unit,
                     align=align, scale=float(sim.s), pairs=pairs, trans_errors=te, rot_errors_deg=re)


def plot_ate(result: AteResult, out_path, title: str = "") -> "Path":
    """Save a PNG: top view (the ground truth's two widest axes) of truth and aligned estimate
    with the error as colour, and the ATE over time. Written atomically."""
    from pathlib import Path

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(out_path)
    g, e, err = result.gt_xyz, result.est_aligned_xyz, result.errors
    ax_ids = np.argsort(-np.ptp(g, axis=0))[:2]
    a, b = sorted(int(i) for i in ax_ids)
    names = "xyz"
    fig = Figure(figsize=(11, 4.8), dpi=110)
    FigureCanvasAgg(fig)
    ax1 = fig.add_subplot(1, 2, 1)
    ax1.plot(g[:, a], g[:, b], "-", color="0.3", lw=1.2, label="ground truth")
    sc = ax1.scatter(e[:, a], e[:, b], c=err, s=4, cmap="viridis", label=f"estimate ({result.align})")
    fig.colorbar(sc, ax=ax1, label="ATE [m]")
    ax1.set_xlabel(f"{names[a]} [m]")
    ax1.set_ylabel(f"{names[b]} [m]")
    ax1.set_aspect("equal", adjustable="datalim")
    ax1.legend(loc="best", fontsize=8)
    ax1.set_title(title or f"ATE rmse {result.rmse:.4f} m, {result.n_matched} poses")
    ax2 = fig.add_subplot(1, 2, 2)
    t = result.timestamps - result.timestamps[0]
    ax2.plot(t, err, lw=1.0)
    ax2.axhline(result.rmse, color="C3", ls="--", lw=1.0, label=f"rmse {result.rmse:.4f} m")
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("ATE [m]")
    ax2.legend(loc="best", fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp.png")
    fig.savefig(tmp)
    tmp.replace(out)
    return out
