"""``lowlight-mapper eval-mesh MESH GT_MESH``: accuracy, completeness, Chamfer, F-score (Tanks and Temples)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("eval-mesh", help="mesh accuracy/completeness/Chamfer/F-score against a ground-truth mesh",
                       description="Sample both surfaces by area and measure distances to the other surface "
                                   "(Knapitsch et al. 2017). --crop restricts GT to what the scan could have seen.")
    p.add_argument("mesh", help="reconstructed mesh (or point cloud) PLY/OBJ/GLB")
    p.add_argument("gt_mesh", help="ground-truth mesh")
    p.add_argument("--threshold", type=float, default=0.02, help="F-score distance threshold, metres (default 0.02)")
    p.add_argument("--icp", action="store_true", help="align MESH to GT with ICP first")
    p.add_argument("--crop", choices=["none", "bbox", "observed"], default="none",
                   help="restrict GT: none, bbox (reconstruction's box + 2 x threshold), observed (seen by the "
                        "cameras of --trajectory, ray-cast visibility; needs --intrinsics)")
    p.add_argument("--trajectory", default=None, help="TUM trajectory in the GT frame (for --crop observed)")
    p.add_argument("--intrinsics", default=None, help="intrinsics JSON (Intrinsics.to_dict, e.g. RUN/20_track/intrinsics.json)")
    p.add_argument("--depth-max", type=float, default=4.0, help="camera range for --crop observed (default 4 m)")
    p.add_argument("--min-views", type=int, default=1, help="--crop observed: GT must be seen by this many cameras")
    p.add_argument("--align-trajectory", nargs=2, metavar=("EST_TUM", "GT_TUM"), default=None,
                   help="first move MESH by the SE(3) that aligns EST_TUM (its camera path) onto GT_TUM "
                        "(e.g. RUN/30_refine/trajectory.tum and the recording's groundtruth); --trajectory is then "
                        "taken in MESH's frame")
    p.add_argument("--samples", type=int, default=200000, help="points sampled per surface (default 200000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also write the metrics as JSON here")
    p.set_defaults(func=run)


def run(args) -> int:
    import json
    from pathlib import Path

    from ..errors import ConfigError, InputError
    from ..evaluate.mesh import evaluate_mesh
    from ..geometry import Intrinsics, Trajectory

    traj = intr = None
    if args.crop == "observed":
        if not args.trajectory or not args.intrinsics:
            raise ConfigError("--crop observed needs --trajectory and --intrinsics")
        traj = Trajectory.read_tum(args.trajectory)
        ip = Path(args.intrinsics)
        if not ip.is_file():
            raise InputError(ip, "intrinsics file not found")
        try:
            intr = Intrinsics.from_dict(json.loads(ip.read_text()))
        except (ValueError, KeyError, TypeError) as e:
            raise InputError(ip, f"not an intrinsics JSON ({e})") from None
    init = None
    if args.align_trajectory:
        from ..evaluate.mesh import trajectory_alignment

        est, ref = (Trajectory.read_tum(p) for p in args.align_trajectory)
        try:
            init, ainfo = trajectory_alignment(est, ref)
        except ValueError as e:
            raise InputError(args.align_trajectory[0], str(e)) from None
        print(f"trajectory alignment: {ainfo['pairs']} pose pairs, rmse {100 * ainfo['rmse_m']:.2f} cm")
    if args.threshold <= 0 or args.samples < 100:
        raise ConfigError("--threshold must be > 0 and --samples >= 100")
    try:
        r = evaluate_mesh(args.mesh, args.gt_mesh, threshold=args.threshold, samples=args.samples, icp=args.icp,
                          crop=args.crop, trajectory=traj, intrinsics=intr, depth_max=args.depth_max, seed=args.seed,
                          min_views=args.min_views, init_transform=init)
    except ValueError as e:
        raise InputError(args.mesh, str(e)) from None
    t = r["threshold_m"]
    print(f"{args.mesh} vs {args.gt_mesh}  (GT crop: {r['crop']}, {100 * r['gt_kept_fraction']:.1f}% of GT kept; "
          f"{r['distance']} distances; ICP: {'yes' if r['icp'] else 'no'})")
    if r["icp"]:
        print(f"  ICP fitness {r['icp']['fitness']:.3f}, inlier rmse {100 * r['icp']['inlier_rmse']:.2f} cm")
    print(f"  accuracy     {100 * r['accuracy_m']:.2f} cm (median {100 * r['accuracy_median_m']:.2f}, 90% {100 * r['accuracy_p90_m']:.2f})")
    print(f"  completeness {100 * r['completeness_m']:.2f} cm (median {100 * r['completeness_median_m']:.2f}, 90% {100 * r['completeness_p90_m']:.2f})")
    print(f"  chamfer      {100 * r['chamfer_m']:.2f} cm (mean of the two)")
    print(f"  @{100 * t:.1f} cm: precision {r['precision']:.3f}  recall {r['recall']:.3f}  F-score {r['fscore']:.3f}")
    if args.json:
        from ..run import atomic_write_json

        atomic_write_json(args.json, r)
        print(f"  written {args.json}")
    return 0
