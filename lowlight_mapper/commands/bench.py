"""``lowlight-mapper bench SUITE``: benchmark tables (markdown + JSON) with the peers side by side."""

from __future__ import annotations

SUITES = ["pipeline", "enhance", "track", "refine", "fuse", "synth", "ablation"]


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmarks: accuracy, speed and memory against peers")
    p.add_argument("suite", choices=SUITES + ["all"], help="which suite (all = every suite)")
    p.add_argument("--quick", action="store_true", help="fewer frames and seeds (minutes, not hours)")
    p.add_argument("--out", default="bench_results", help="output folder for SUITE.md / SUITE.json")
    p.add_argument("--data", default=None, help="shared data folder (default: ../shared/data or $LOWLIGHT_MAPPER_DATA)")
    p.add_argument("--seeds", type=int, default=None, help="seeds for random methods (default 5, quick 3)")
    p.add_argument("--frames", type=int, default=None, help="track: frames of the kitchen (default 500, quick 200)")
    p.add_argument("--enhancers", default=None, help="track: comma-separated enhancers for our tracker (default: all)")
    p.add_argument("--peer-enhancers", default=None, help="track: enhancers the peer trackers run under (default: --enhancers)")
    p.add_argument("--o3d-enhancers", default=None, help="track: enhancers Open3D odometry runs under (default: --peer-enhancers)")
    p.add_argument("--methods", default=None, type=lambda v: [m for m in v.split(",") if m],
                   help="enhance: comma-separated methods to measure (default: all; e.g. uvle)")
    p.set_defaults(func=run)


def run(args) -> int:
    import importlib
    import logging

    from ..bench.common import write_tables

    log = logging.getLogger("lowlight_mapper.bench")
    _check_args(args)
    suites = SUITES if args.suite == "all" else [args.suite]
    for s in suites:
        try:
            mod = importlib.import_module(f"..bench.{s}", __package__)
        except ModuleNotFoundError as e:
            if e.name and e.name.endswith(f"bench.{s}"):
                log.warning("bench %s: suite not available in this build, skipped", s)
                continue
            raise
        tables = mod.run(args)
        md, js = write_tables(tables, args.out, s)
        print(md.read_text())
        print(f"written {md} and {js}")
    return 0


def _check_args(args) -> None:
    """What a benchmark found wrong only at its end, or not at all, said before it starts.

    ``--data /nope`` silently measured the default shared data instead; ``--methods bogus`` wrote an
    empty table with exit code 0; an unwritable ``--out`` failed after the whole benchmark had run.
    """
    from pathlib import Path

    from ..enhance.config import METHODS
    from ..errors import ConfigError, InputError
    from .common import check_output

    if args.data is not None and not Path(args.data).is_dir():
        raise InputError(args.data, "no such data folder (--data)")
    if args.methods is not None:
        bad = [m for m in args.methods if m not in METHODS]
        if bad or not args.methods:
            raise ConfigError(f"--methods: unknown {', '.join(map(repr, bad)) or '(none given)'} "
                              f"(one or more of {', '.join(METHODS)})")
    for name in ("seeds", "frames"):
        v = getattr(args, name, None)
        if v is not None and v < 1:
            raise ConfigError(f"--{name} must be >= 1, got {v}")
    check_output(args.out, "dir")
