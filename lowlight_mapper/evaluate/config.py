"""Config of the evaluate stage (owned by the evaluate package)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class EvaluateConfig:
    """Evaluation against ground truth when the recording has it."""

    align: str = "sim3"  # se3 | sim3 | none
    max_dt: float = 0.02  # timestamp association, s
    rpe_delta: int = 1  # RPE frame offset
    fscore_threshold: float = 0.02  # mesh F-score threshold, m
    mesh_samples: int = 200000  # points sampled per mesh
    mesh_crop: str = "observed"  # none | bbox | observed (GT surface some ground-truth camera saw)
    mesh_min_views: int = 3  # observed crop: GT surface seen by at least this many GT cameras (fusion keeps
    #   a surface only where fuse.weight_threshold = 3 observations agree; 1 = any surface seen once)
    mesh_icp: bool = False  # ICP-align the mesh to GT after the trajectory alignment
