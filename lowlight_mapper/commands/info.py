"""``lowlight-mapper info RECORDING``: what a recording holds (format, streams, frames, camera, truth)."""

from __future__ import annotations

from .common import add_recipe_args


def register(sub) -> None:
    p = sub.add_parser("info", help="print what a recording holds (format, streams, frames, rate, intrinsics, truth)",
                       description="Open a recording (EuRoC, TUM RGB-D, 7-Scenes, RealSense .bag, image folder, "
                                   "video) and print its format, streams, frame count, duration, rate, resolution, "
                                   "intrinsics, depth scale and whether ground truth is present. Reads indexes and "
                                   "metadata only (one image at most).")
    p.add_argument("recording", help="recording file or folder")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    add_recipe_args(p)
    p.set_defaults(func=run)


def _fmt_intr(k: dict) -> str:
    s = f"fx {k['fx']:.3f}  fy {k['fy']:.3f}  cx {k['cx']:.3f}  cy {k['cy']:.3f}"
    if k.get("dist"):
        s += "  dist [" + ", ".join(f"{d:.6g}" for d in k["dist"]) + "]"
    return s


def run(args) -> int:
    import dataclasses
    import json

    from ..errors import MissingIntrinsicsError
    from ..io import open_sequence
    from .common import load_recipe_from_args

    recipe = load_recipe_from_args(args)
    no_intrinsics = False
    try:
        seq = open_sequence(args.recording, recipe)
    except MissingIntrinsicsError:
        # image folders, videos and TUM folders carry no intrinsics; info used to stop there, so a user
        # could not even see the frame count and resolution needed to pick them
        no_intrinsics = True
        seq = open_sequence(args.recording, dataclasses.replace(
            recipe, camera=dataclasses.replace(recipe.camera, fx=1.0, fy=None, cx=None, cy=None, dist=None)))
    with seq:
        info = seq.info()
        if seq.groundtruth is not None:
            info["groundtruth_path_length_m"] = round(seq.groundtruth.path_length(), 4)
    if no_intrinsics:
        info["intrinsics"] = None
        for k in list((info.get("extra") or {})):
            if isinstance(info["extra"][k], dict) and {"fx", "fy"} <= set(info["extra"][k]):
                info["extra"][k] = None  # derived from the placeholder focal length
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    w, h = info["resolution"]
    rows = [
        ("path", info["path"]),
        ("format", f"{info['format']} ({info['sensor']})"),
        ("streams", ", ".join(info["streams"])),
        ("frames", f"{info['frames']}"),
        ("duration", f"{info['duration_s']:.3f} s"),
        ("rate", f"{info['rate_hz']:.3f} Hz"),
        ("resolution", f"{w}x{h}"),
        ("intrinsics", _fmt_intr(info["intrinsics"]) if info["intrinsics"] else
         "none in the recording: give them with --set camera.fx=... (fy, cx, cy) or a recipe's camera section"),
        ("depth scale", "-" if info["depth_scale"] is None else f"{info['depth_scale']:.9g} m/unit"),
        ("ground truth", (f"yes, {info['groundtruth_poses']} poses, path {info['groundtruth_path_length_m']:.3f} m"
                          if info["groundtruth"] else "no")),
        ("gt mesh", info["gt_mesh"] or "no"),
    ]
    for k, v in (info.get("extra") or {}).items():
        if isinstance(v, dict) and {"fx", "fy"} <= set(v):
            v = _fmt_intr(v)
        elif v is None and no_intrinsics:
            continue
        rows.append((k.replace("_", " "), str(v)))
    width = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    return 0
