"""Config of the refine stage (owned by the refine package)."""

from __future__ import annotations

from dataclasses import dataclass

_LOSSES = ("trivial", "soft_l1", "cauchy", "huber")


@dataclass(frozen=True)
class RefineConfig:
    """pycolmap refinement: triangulation, bundle adjustment, loop closure, segment merging."""

    enabled: bool = True  # false: pass the VO trajectory through unchanged (still writes the model)
    min_track_length: int = 2  # keyframe observations needed to triangulate a track
    min_tri_angle_deg: float = 1.5  # monocular / no-depth tracks: smallest triangulation angle kept
    max_reproj_error_px: float = 4.0  # observations further than this from their point are dropped
    depth_edge_check: bool = False  # RGB-D with the recording: drop observation depths on depth edges (dark kitchen: 3.68 -> 3.62 cm, +10 s)
    depth_min_m: float = 0.1  # RGB-D: depths outside [min, max] are not used to initialise points
    depth_max_m: float = 8.0
    loss: str = "cauchy"  # robust loss of bundle adjustment: trivial | soft_l1 | cauchy | huber
    loss_scale_px: float = 2.0  # where the robust loss starts to bend, pixels
    rgbd_scale: str = "depth"  # RGB-D metric scale from: depth (virtual stereo residuals) | priors (VO positions) | both
    depth_sigma_rel: float = 0.01  # RGB-D: relative depth noise; weighs depth against reprojection (depth mode)
    prior_position_sigma_m: float = 0.05  # RGB-D: VO position prior std (priors mode; keeps metric scale)
    refine_intrinsics: bool = False  # also refine fx, fy (never the principal point); helps long sequences with assumed intrinsics
    max_iterations: int = 40  # Ceres iterations per bundle adjustment (VO starts close: 40 reach the same ATE as 100)
    function_tolerance: float = 1e-4  # Ceres: stop when the cost changes by less than this (relative) in a step (demo: 1e-6 took 24+10 iterations, 1e-4 the same ATE in fewer)
    ba_rounds: int = 2  # BA, drop outlier observations, BA again
    ba_before_loops: bool = False  # also bundle-adjust before loop detection (two BAs; the loop search then sees BA poses)
    threads: int = 1  # Ceres threads: 1 is deterministic (same input, same output); -1: all cores, results vary a little
    # ---- loop closure ------------------------------------------------------------------------
    loop_closure: bool = True  # needs the enhanced frames (FrameStore)
    loop_min_gap_keyframes: int = 15  # candidates at least this many keyframes apart
    loop_min_inliers: int = 40  # geometrically verified matches needed to accept a loop
    loop_candidates: int = 2  # best candidates (predicted overlap, else appearance) verified per keyframe (demo: 3 -> 2 same loops, 30 % fewer matchings)
    loop_features: int = 1000  # ORB features per keyframe (500: matching 4x faster, demo ATE 0.65 -> 0.68 cm)
    loop_search_radius: float = 1.0  # candidates' camera centres within this many median scene depths (0: no gate) ...
    loop_drift_fraction: float = 0.05  # ... plus this share of the path walked between them (VO drift)
    loop_max_view_angle_deg: float = 70.0  # candidates' optical axes at most this far apart
    loop_min_overlap: float = 0.3  # share of the query's points the current poses put in the candidate's view
    # query every n-th keyframe only for revisits within a VO segment (neighbours see the same; session 5: 1 -> 2,
    # demo 18 -> 12 loops, same ATE; session 7: 2 -> 4, demo 5 track seeds median 0.62 -> 0.60 cm, worst 0.94 ->
    # 0.72, kitchens identical, refine CPU -11..-23 %)
    loop_query_stride: int = 4
    loop_query_stride_segments: int = 2  # ... and every n-th for candidates in other segments (segment merging)
    loop_query_skip: int = 2  # after a loop is accepted at keyframe b, keyframes b+1..b+this are not queried (repeats)
    loop_max_per_keyframe: int = 2  # loops accepted per query keyframe
    loop_pnp_threshold_px: float = 3.0  # RANSAC threshold of the PnP / essential check
    loop_depth_residuals: bool = False  # RGB-D: loop matches' measured depth also as BA residuals (else seed only)
    pgo_sigma_m: float = 0.02  # pose graph: odometry edge std, metres (model units for monocular)
    pgo_sigma_deg: float = 0.5  # pose graph: odometry edge std, degrees
    pgo_loop_sigma_scale: float = 1.0  # loop edges' std relative to odometry edges' (> 1: trust loops less)
    # ---- safeguard: never worse than VO (refine/safeguard.py) ---------------------------------
    safeguard: bool = True  # judge the refinement on held-out tracks and step changes; redo without loops / keep VO
    holdout_fraction: float = 0.05  # share of tracks kept out of BA to judge it (0: no held-out check)
    holdout_tolerance: float = 0.02  # refined poses may fit the held-out tracks at most this much (relative) worse
    max_step_change_sigmas: float = 5.0  # a keyframe step may change by at most this many VO sigmas (pgo_sigma_m/deg)
    camera_check: bool = True  # RGB-D: after BA, free the focal length once (self-calibration, safeguard.camera_check); the
    # BA is kept only where the data confirm the camera to camera_check_tolerance: the focal they prefer is within it
    # (7-Scenes' assumed fx = 525: the 500-frame kitchens ask for +1.1..+3.9 %) and, with camera_check_split, the two
    # halves of the walk determine it to within it; else the VO poses are kept (decision camera_rejected)
    camera_check_tolerance: float = 0.01  # relative focal error the BA may live with: the accuracy of nominal / factory
    # intrinsics (~1 %), and above the self-calibration's own bias on exactly known synthetic cameras (0.1-0.7 %)
    camera_check_sigmas: float = 3.0  # noise floor of that limit: a border shift under this x the tracks' reprojection
    # noise is not resolvable either (binds only for noisy tracks on small images: 0.35 px at 640 x 480 -> 0.44 %)
    camera_check_split: bool = True  # also self-calibrate each half of the keyframes: when they differ by more than 2 x
    # the tolerance, the data do not determine the focal well enough to confirm it (lit 150-frame kitchen) -> rejected
    # ---- dense-depth pose graph (refine/depthgraph.py; RGB-D with the recording's depth) -------
    # keyframe-to-keyframe point-to-plane ICP edges (consecutive + neighbours + verified loops) in an Open3D pose
    # graph: depth does not darken and does not depend on the colour focal length the camera check may reject.
    # Parameters are Open3D reconstruction-system / multiway-registration defaults, not tuned per sequence.
    depth_graph: str = "auto"  # never | auto: where the camera check rejected the BA (refines the VO poses kept) | always: also
    # after an accepted BA (then judged by the held-out colour tracks; the demo site rejects it there)
    depth_graph_mode: str = "window"  # window: each keyframe ICP'd to its neighbours' clouds (frame-to-local-model, KinectFusion-like)
    # | pairs: Open3D multiway registration (pairwise ICP edges + loops, pose graph); measured worse on every sequence
    depth_graph_window: int = 2  # window mode: the local model holds this many keyframes on each side
    depth_graph_voxel_m: float = 0.03  # voxel of the keyframe clouds (Open3D tutorials / reconstruction system: 2-5 cm); normals from 2 x voxel
    depth_graph_max_depth_m: float = 3.0  # depths beyond this are not used (Open3D reconstruction system: max_depth 3.0)
    depth_graph_stride: int = 4  # back-project every n-th pixel in u and v before the voxel filter (at 525 px and 1-3 m: 0.8-2.3 cm apart, under the voxel)
    depth_graph_source_voxel_factor: float = 2.0  # window mode: the registered keyframe's points at this x voxel (the model
    # keeps the voxel; a coarser moving side, as Open3D's multi-scale ICP: same poses, half the time on the kitchens)
    depth_graph_max_corr_factor: float = 1.5  # ICP correspondence distance = this x voxel (Open3D multiway: 1.5)
    depth_graph_icp_iterations: int = 15  # point-to-plane ICP iterations per edge (Open3D: 30; edges start within mm of the VO, 15 give the same poses)
    depth_graph_neighbours: int = 2  # pairs mode: edges to the next 1 + this many keyframes (0: consecutive only)
    depth_graph_min_constraint: float = 0.05  # a translation direction along which fewer than this share of the matched
    # normals point (one wall, a corridor) is degenerate: ICP keeps the start there (0: off)
    depth_graph_min_fitness: float = 0.3  # edges whose clouds overlap less (Open3D: 0.3) are outliers
    depth_graph_max_change_m: float = 0.05  # ICP moving an edge further than this from its start: outlier
    depth_graph_max_change_deg: float = 3.0
    depth_graph_loop_preference: float = 1.0  # Open3D's preference_loop_closure for the uncertain edges (line process)
    depth_graph_tolerance: float = 0.0  # held-out keyframe pairs may be at most this much (relative) less consistent
    # ---- fewer keyframes in the BA (opt-in: a little accuracy for speed; docs/notes/refine.md, session 7) ------
    # The VO's keyframes and tracks stay as they are; keyframes left out get refined poses as non-keyframes do
    # (re-anchored to the kept keyframes around them), trajectory.tum still has every frame, sparse/ fewer images.
    ba_keyframes: str = "all"  # all: every VO keyframe | stride: every ba_keyframe_stride-th | parallax: a new kept
    # keyframe where the tracks shared with the last kept one moved ba_keyframe_parallax_px (median) or fewer than
    # ba_keyframe_min_shared of them remain (each segment's first and last keyframe are always kept)
    ba_keyframe_stride: int = 2  # stride: keep keyframe 0, n, 2n, ... of each segment
    ba_keyframe_parallax_px: float = 50.0  # parallax: the kept keyframe before the one whose shared tracks moved further
    # (the demo's VO keyframes are ~20 px apart: 50 keeps ~every 2nd, 40 three in four; the kitchens' 47 of 51)
    ba_keyframe_min_shared: float = 0.5  # parallax: ... or that shares fewer than this share of the last kept one's tracks
    ba_max_tracks_per_keyframe: int = 0  # > 0: tracks in the BA chosen longest first until each keyframe sees this
    # many (whole tracks kept or dropped; the safeguard's held-out tracks always stay); 0: every track (demo: 100 ->
    # refine CPU -27 %, same ATE; 70: the safeguard keeps the VO; fewer keyframes save more)
    ba_keyframe_scale_loops: bool = False  # loop_min_gap_keyframes / loop_query_stride(_segments) / loop_query_skip count
    # keyframes: true scales them by kept / all (the loop search then queries as many frames as with every keyframe;
    # demo: 7 -> 15 loops, +1 CPU-s, ATE within the seeds' spread); false: the same counts over the kept keyframes
    # ---- segments ----------------------------------------------------------------------------
    incremental: str = "auto"  # auto (when VO has several segments) | always | never
    incremental_min_matches: int = 15  # keyframe pairs with fewer shared tracks are not written

    def validate(self) -> None:
        if self.loss not in _LOSSES:
            raise ValueError(f"loss must be one of {list(_LOSSES)}, got {self.loss!r}")
        if self.incremental not in ("auto", "always", "never"):
            raise ValueError(f"incremental must be auto | always | never, got {self.incremental!r}")
        if self.rgbd_scale not in ("depth", "priors", "both"):
            raise ValueError(f"rgbd_scale must be depth | priors | both, got {self.rgbd_scale!r}")
        if not self.depth_sigma_rel > 0:
            raise ValueError(f"depth_sigma_rel must be > 0, got {self.depth_sigma_rel}")
        if self.min_track_length < 2:
            raise ValueError(f"min_track_length must be >= 2, got {self.min_track_length}")
        for name in ("min_tri_angle_deg", "max_reproj_error_px", "loss_scale_px", "prior_position_sigma_m",
                     "loop_pnp_threshold_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.depth_min_m < self.depth_max_m:
            raise ValueError(f"need 0 <= depth_min_m < depth_max_m, got {self.depth_min_m}, {self.depth_max_m}")
        if self.loop_query_stride < 1 or self.loop_query_stride_segments < 1:
            raise ValueError(f"loop_query_stride and loop_query_stride_segments must be >= 1, got "
                             f"{self.loop_query_stride} / {self.loop_query_stride_segments}")
        if self.loop_query_skip < 0 or not 0 <= self.loop_min_overlap <= 1:
            raise ValueError("loop_query_skip must be >= 0 and loop_min_overlap in [0, 1]")
        if not 0 <= self.holdout_fraction < 0.5 or self.holdout_tolerance < 0 or not self.max_step_change_sigmas > 0:
            raise ValueError("holdout_fraction in [0, 0.5), holdout_tolerance >= 0, max_step_change_sigmas > 0 needed")
        if not self.camera_check_sigmas > 0:
            raise ValueError(f"camera_check_sigmas must be > 0, got {self.camera_check_sigmas}")
        if not 0 <= self.camera_check_tolerance < 0.5:
            raise ValueError(f"camera_check_tolerance must be in [0, 0.5) (relative focal error), got "
                             f"{self.camera_check_tolerance}")
        if self.threads == 0 or self.threads < -1:
            raise ValueError(f"threads must be >= 1 or -1 (all cores), got {self.threads}")
        if not self.function_tolerance >= 0 or self.loop_search_radius < 0 or self.loop_drift_fraction < 0:
            raise ValueError("function_tolerance, loop_search_radius and loop_drift_fraction must be >= 0")
        if not 0 < self.loop_max_view_angle_deg <= 180:
            raise ValueError(f"loop_max_view_angle_deg must be in (0, 180], got {self.loop_max_view_angle_deg}")
        if self.max_iterations < 1 or self.ba_rounds < 1:
            raise ValueError("max_iterations and ba_rounds must be >= 1")
        if not (self.depth_graph_voxel_m > 0 and self.depth_graph_max_corr_factor > 0 and self.depth_graph_stride >= 1
                and self.depth_graph_icp_iterations >= 1 and self.depth_graph_neighbours >= 0
                and 0 <= self.depth_graph_min_fitness <= 1 and self.depth_graph_max_change_m > 0
                and self.depth_graph_max_change_deg > 0 and self.depth_graph_tolerance >= 0
                and self.depth_graph_max_depth_m > self.depth_min_m and self.depth_graph_loop_preference > 0
                and self.depth_graph_mode in ("window", "pairs") and self.depth_graph_window >= 1
                and self.depth_graph_source_voxel_factor >= 1 and 0 <= self.depth_graph_min_constraint < 1 / 3):
            raise ValueError("depth_graph_*: voxel, corr factor, change limits, loop preference > 0; stride, iterations >= 1; "
                             "neighbours >= 0; window >= 1; mode window | pairs; min_fitness in [0, 1]; tolerance >= 0; "
                             "max_depth_m > depth_min_m")
        if self.depth_graph not in ("never", "auto", "always"):
            raise ValueError(f"depth_graph must be never | auto | always, got {self.depth_graph!r}")
        if self.ba_keyframes not in ("all", "stride", "parallax"):
            raise ValueError(f"ba_keyframes must be all | stride | parallax, got {self.ba_keyframes!r}")
        if self.ba_max_tracks_per_keyframe < 0:
            raise ValueError(f"ba_max_tracks_per_keyframe must be >= 0 (0: every track), got "
                             f"{self.ba_max_tracks_per_keyframe}")
        if (self.ba_keyframe_stride < 1 or not self.ba_keyframe_parallax_px > 0
                or not 0 <= self.ba_keyframe_min_shared <= 1):
            raise ValueError("ba_keyframe_stride >= 1, ba_keyframe_parallax_px > 0 and ba_keyframe_min_shared in [0, 1] "
                             "needed")
        if self.loop_min_gap_keyframes < 2 or self.loop_min_inliers < 8 or self.loop_candidates < 1:
            raise ValueError("loop_min_gap_keyframes >= 2, loop_min_inliers >= 8, loop_candidates >= 1 needed")
