"""Config of the track stage (owned by the track package)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

FRONTENDS = ("klt", "klt-lowq", "orb")
MODES = ("auto", "rgbd", "mono")


@dataclass(frozen=True)
class TrackConfig:
    """KLT visual odometry."""

    mode: str = "auto"  # auto (rgbd when depth exists) | rgbd | mono
    frontend: str = "klt"  # klt | klt-lowq (quality_level / 10) | orb (peers)
    max_corners: int = 200  # replenish live tracks to this count
    quality_level: float = 0.01  # Shi-Tomasi relative quality
    lowq_factor: float = 0.1  # klt-lowq: quality_level is multiplied by this
    min_distance: int = 12  # pixels between corners
    grid_cols: int = 8  # uniform spread: buckets across
    grid_rows: int = 6  # uniform spread: buckets down
    lk_window: int = 21  # Lucas-Kanade window, pixels
    lk_levels: int = 3  # pyramid levels
    lk_iterations: int = 20  # Lucas-Kanade iterations per level
    fb_threshold_px: float = 1.0  # forward-backward check
    # Speed knobs (session 5, docs/notes/track.md); the defaults keep the tracker exactly:
    # backward LK of the FB check on this many pyramid levels (-1 = lk_levels). It starts at the corner's
    # own position, so it needs no coarse level to come back; 2 levels save ~1.1 ms CPU per frame
    # (640x480, 200 corners), 1 level ~2.3 ms, but the check then passes more wrong tracks on gross
    # mismatches (unrelated image: 35 / 45 of 200 survive against 23; tests/test_track_frontend.py
    # requires < 30) and 1 level cost demo VO accuracy (mean over 10 seeds 0.94 -> 1.08 cm).
    fb_levels: int = -1
    # LK on a photometrically normalised image (each pixel divided by its local mean): vignetting, lamp falloff and
    # exposure changes scale a corner's patch as it crosses the image, which biases LK along its texture and makes
    # tracks slide (session 11, docs/notes/track.md). none: LK on the image itself | ratio: on image / box mean |
    # auto: ratio for RGB-D (refined ATE over 5 seeds: demo -12 %, raw 150-frame site -57 %; VO: demo -34 %, raw
    # site +16 %; kitchens a tie), none for monocular (the site video lost frames in its dark turn with it)
    lk_photometric: str = "auto"
    lk_photometric_box_px: int = 15  # side of the box whose mean divides each pixel (odd)
    lk_photometric_eps: float = 32.0  # grey levels added to the box mean: how far dark regions are normalised (16 / 32 / 64 measured)
    # new corners only on frames with fewer live tracks than this share of max_corners (1 = on every frame
    # that lost one: "replenished to max_corners"). 0.95 / 0.9 detect on 37 % / 21 % of the kitchen's
    # frames (front end 25 -> 19 / 17 ms CPU) but only 91 % / 70 % of the demo's (22 tracks lost per
    # frame); 0.9 cost demo VO accuracy (mean over 10 seeds 0.94 -> 1.12 cm), 0.95 about 0.06 cm (1.00).
    detect_below: float = 1.0
    border_px: int = 8  # tracks closer than this to the border are dropped
    ransac_threshold_px: float = 2.0  # PnP / essential RANSAC inlier threshold
    ransac_iterations: int = 100  # PnP RANSAC iterations
    keyframe_parallax_px: float = 20.0  # new keyframe when median parallax since last exceeds it
    keyframe_min_tracked: float = 0.6  # ... or the share of keyframe tracks still alive drops below it
    keyframe_min_map_points: int = 60  # RGB-D: ... or fewer live tracks than this carry a 3-D point
    local_map_keyframes: int = 5  # map points of this many recent keyframes are kept for tracking
    min_inliers: int = 15  # below: weak tracking (depth ICP carries the pose in RGB-D)
    min_inlier_ratio: float = 0.3  # below this share of PnP inliers tracking counts as weak
    rgbd_ransac_threshold_px: float = 1.0  # RGB-D: PnP inlier threshold (0 = ransac_threshold_px); the depth term keeps 1 px stable
    depth_weight: float = 1.0  # RGB-D: weight of the frame's own depth in the motion-only refinement (0 = reprojection only)
    map_point_fusion: bool = True  # RGB-D: a map point is the noise-weighted mean over the keyframes that measured it
    icp_fallback: bool = True  # RGB-D: point-to-plane ICP against the keyframe when colour is weak
    icp_method: str = "projective"  # projective (fast, prior on the prediction) | open3d (tensor ICP, KD-tree)
    icp_prior: float = 1.0  # projective ICP: weight of the pull towards the predicted pose
    icp_voxel_m: float = 0.04  # ICP point clouds are voxel-downsampled to this size
    icp_max_dist_m: float = 0.08  # ICP correspondence distance
    icp_iterations: int = 15
    icp_min_fitness: float = 0.3  # ICP results with fewer matched points than this share are rejected
    max_motion_m: float = 0.3  # a frame-to-frame jump larger than this is rejected as a failure
    depth_min_m: float = 0.1
    depth_max_m: float = 6.0
    reloc_keyframes: int = 5  # relocalise against this many recent keyframes
    reloc_icp_max_lost: int = 2  # RGB-D: depth-only relocalisation from the last pose after at most this many lost frames
    lost_frames_new_segment: int = 10  # lost longer than this: start a new segment
    mono_init_parallax_px: float = 25.0  # monocular: median parallax needed for the two-view start
    mono_min_init_points: int = 60  # monocular: triangulated points needed to accept the start
    mono_min_angle_deg: float = 2.0  # monocular: minimum triangulation angle of a new point
    # monocular two-view start, relaxed once fewer than half of the reference frame's tracks are left: this many
    # points seen under this angle suffice (ORB-SLAM2's start asks for 50 under 1 degree). Without it a walk that
    # turns while it moves forward lost the reference's tracks before 60 points reached 2 degrees, and restarted
    # every ~15 frames (the demo site: 43 % of its frames posed; docs/notes/track.md, Session 9)
    mono_init_relaxed_points: int = 40
    mono_init_relaxed_angle_deg: float = 1.0
    # monocular local bundle adjustment after each keyframe (pycolmap, in memory): the last mono_ba_keyframes
    # keyframes of the segment and the map points they see twice or more, the oldest two keyframes held fixed
    # (gauge and scale); Cauchy loss of mono_ba_loss_px, at most mono_ba_iterations; points that then reproject
    # worse than 2 x ransac_threshold_px in a window keyframe are dropped. With it, new points are admitted from
    # mono_ba_min_angle_deg (they are refined as observations accumulate). The demo site in mono: 65-74 % of the
    # frames posed in 4-5 segments -> 98-100 % in one; kitchens' VO and refined ATE lower (docs/notes/track.md,
    # Session 9 (monoh)); 5-17 ms CPU per keyframe on the shared 2-core VM (thread time, it doubles with the load;
    # mono_ba_iterations=5 saves ~25 % of it). false: the tracker before (points frozen at 2 degrees)
    mono_local_ba: bool = True
    mono_ba_keyframes: int = 6
    mono_ba_iterations: int = 10
    mono_ba_loss_px: float = 1.0
    mono_ba_min_angle_deg: float = 1.0
    # monocular: a track without a point is triangulated first against its first keyframe observation in the segment
    # when that keyframe is older than the local window (the longest baseline), then against the window's keyframes
    # as before. In a turn keyframes come every 2 frames and the window spans ~12; the demo site as an MJPG video went
    # from 1 to 4 of 5 seeds tracked in one segment, the site bag and the kitchens within their seed spread
    # (docs/notes/track.md, Session 10 (monoturn)). false: the window only (the tracker before)
    mono_tri_first_obs: bool = True
    # monocular: keyframes of the local map (new points are triangulated against them, their points kept for
    # tracking); 0 = local_map_keyframes (5, the tracker before). With mono_tri_first_obs, 8 held the video's turn in
    # one segment on 5 of 5 seeds (first_obs alone 4 of 5); site bag and kitchens within their seed spread, the refined
    # ATE means lower (docs/notes/track.md, Session 10 (monoturn))
    mono_local_map_keyframes: int = 8
    # write stats.png: null (default) = the `track` command writes it, a pipeline run does not (its report.html
    # has the same plot; matplotlib then stays out of the mapping time: ~0.5 s of CPU); true / false: always / never
    stats_plot: Optional[bool] = None
    seed: int = 0  # RANSAC seed

    @property
    def effective_quality(self) -> float:
        return self.quality_level * (self.lowq_factor if self.frontend == "klt-lowq" else 1.0)

    def validate(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {list(MODES)}, got {self.mode!r}")
        if self.frontend not in FRONTENDS:
            raise ValueError(f"frontend must be one of {list(FRONTENDS)}, got {self.frontend!r}")
        if self.max_corners < 8:
            raise ValueError(f"max_corners must be >= 8, got {self.max_corners}")
        if not 0.0 < self.quality_level < 1.0:
            raise ValueError(f"quality_level must be in (0, 1), got {self.quality_level}")
        if self.grid_cols < 1 or self.grid_rows < 1:
            raise ValueError("grid_cols and grid_rows must be >= 1")
        if self.lk_window < 3 or self.lk_window % 2 == 0:
            raise ValueError(f"lk_window must be odd and >= 3, got {self.lk_window}")
        if not 0 <= self.lk_levels <= 8:
            raise ValueError(f"lk_levels must be in 0..8, got {self.lk_levels}")
        if self.rgbd_ransac_threshold_px < 0 or self.depth_weight < 0:
            raise ValueError("rgbd_ransac_threshold_px and depth_weight must be >= 0")
        if self.lk_photometric not in ("auto", "none", "ratio"):
            raise ValueError(f"lk_photometric must be auto | none | ratio, got {self.lk_photometric!r}")
        if self.lk_photometric_box_px < 3 or self.lk_photometric_box_px % 2 == 0 or not self.lk_photometric_eps > 0:
            raise ValueError(f"lk_photometric_box_px must be odd and >= 3 and lk_photometric_eps > 0, got "
                             f"{self.lk_photometric_box_px}, {self.lk_photometric_eps}")
        if not -1 <= self.fb_levels <= 8:
            raise ValueError(f"fb_levels must be -1 (= lk_levels) or in 0..8, got {self.fb_levels}")
        if not 0.0 < self.detect_below <= 1.0:
            raise ValueError(f"detect_below must be in (0, 1], got {self.detect_below}")
        if self.fb_threshold_px <= 0 or self.ransac_threshold_px <= 0:
            raise ValueError("fb_threshold_px and ransac_threshold_px must be > 0")
        if not 0.0 <= self.keyframe_min_tracked <= 1.0:
            raise ValueError(f"keyframe_min_tracked must be in [0, 1], got {self.keyframe_min_tracked}")
        if self.min_inliers < 4:
            raise ValueError(f"min_inliers must be >= 4 (PnP), got {self.min_inliers}")
        if not 0 < self.depth_min_m < self.depth_max_m:
            raise ValueError("need 0 < depth_min_m < depth_max_m")
        if self.icp_method not in ("projective", "open3d"):
            raise ValueError(f"icp_method must be projective or open3d, got {self.icp_method!r}")
        if self.local_map_keyframes < 1 or self.reloc_keyframes < 1:
            raise ValueError("local_map_keyframes and reloc_keyframes must be >= 1")
        if self.mono_local_map_keyframes < 0:
            raise ValueError(f"mono_local_map_keyframes must be >= 0 (0 = local_map_keyframes), got "
                             f"{self.mono_local_map_keyframes}")
        if self.mono_ba_keyframes < 3:
            raise ValueError(f"mono_ba_keyframes must be >= 3 (two are held fixed), got {self.mono_ba_keyframes}")
        if self.mono_ba_iterations < 1 or self.mono_ba_loss_px <= 0:
            raise ValueError("mono_ba_iterations must be >= 1 and mono_ba_loss_px > 0")
        if not 0.0 < self.mono_ba_min_angle_deg < 90.0:
            raise ValueError(f"mono_ba_min_angle_deg must be in (0, 90), got {self.mono_ba_min_angle_deg}")
