"""Config of the refine stage (owned by the refine package)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RefineConfig:
    """pycolmap refinement."""

    enabled: bool = True
    min_track_length: int = 2  # keyframe observations needed to triangulate a track
    min_tri_angle_deg: float = 1.5
    max_reproj_error_px: float = 4.0
    loss: str = "cauchy"  # robust loss of bundle adjustment: trivial | soft_l1 | cauchy | huber
    loss_scale_px: float = 1.0
    prior_position_sigma_m: float = 0.02  # RGB-D: VO position prior std (keeps metric scale)
    loop_closure: bool = True
    loop_min_gap_keyframes: int = 15  # candidates at least this many keyframes apart
    loop_min_inliers: int = 40
    incremental: str = "auto"  # auto (when VO has several segments) | always | never
    max_iterations: int = 100
