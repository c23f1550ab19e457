"""Config of the track stage (owned by the track package)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TrackConfig:
    """KLT visual odometry."""

    mode: str = "auto"  # auto (rgbd when depth exists) | rgbd | mono
    frontend: str = "klt"  # klt | klt-lowq | orb (peers)
    max_corners: int = 200  # replenish live tracks to this count
    quality_level: float = 0.01  # Shi-Tomasi relative quality
    min_distance: int = 12  # pixels between corners
    grid_cols: int = 8  # uniform spread: buckets across
    grid_rows: int = 6  # uniform spread: buckets down
    lk_window: int = 21  # Lucas-Kanade window, pixels
    lk_levels: int = 3  # pyramid levels
    fb_threshold_px: float = 1.0  # forward-backward check
    ransac_threshold_px: float = 2.0  # PnP / essential RANSAC inlier threshold
    keyframe_parallax_px: float = 20.0  # new keyframe when median parallax since last exceeds it
    keyframe_min_tracked: float = 0.6  # ... or the share of keyframe tracks still alive drops below it
    min_inliers: int = 15  # below: weak tracking (depth ICP carries the pose in RGB-D)
    icp_fallback: bool = True  # RGB-D: point-to-plane ICP against the keyframe when colour is weak
    depth_min_m: float = 0.1
    depth_max_m: float = 6.0
    seed: int = 0  # RANSAC seed
