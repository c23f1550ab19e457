"""The ``lowlight-mapper`` command line: argparse subcommands, lazy heavy imports, one-line errors.

Each subcommand lives in ``lowlight_mapper/commands/<name>.py`` with ``register(subparsers)``;
those modules import nothing heavy at module level, so ``lowlight-mapper --help`` is instant.
Errors the library raises on purpose (:class:`~lowlight_mapper.errors.LowlightMapperError`)
become one line on stderr and exit code 1; anything else prints one line too, with the
traceback under ``-v`` and in the run's log file.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

# Order = order in --help. Each is lowlight_mapper.commands.<module>.
COMMAND_MODULES = [
    "info", "convert", "synth", "darken", "enhance", "train", "track", "refine", "fuse",
    "export_cmd", "eval_traj", "eval_mesh", "compare", "run_cmd", "batch", "recipes", "demo", "bench",
]

log = logging.getLogger("lowlight_mapper")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    parser = argparse.ArgumentParser(
        prog="lowlight-mapper",
        description="Maps from dark construction-site recordings: enhance (UVLE-Net), track (KLT VO), "
        "refine (pycolmap), fuse (Open3D TSDF), export, evaluate.",
    )
    parser.add_argument("--version", action="version", version=f"lowlight-mapper {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors; no progress bars")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads for torch/OpenCV/Open3D (default: all cores)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(f".commands.{name}", __package__)
        except ModuleNotFoundError as e:
            if e.name and e.name.endswith(f"commands.{name}"):
                continue  # command not built yet
            raise
        mod.register(sub)
    return parser


def _setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else (logging.DEBUG if verbose >= 2 else logging.INFO)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(levelname).1s %(name)s: %(message)s" if verbose else "%(message)s"))
    root = logging.getLogger("lowlight_mapper")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False


def _set_threads(n: int | None) -> None:
    if n is None:
        return
    os.environ["OMP_NUM_THREADS"] = str(n)
    try:
        import cv2

        cv2.setNumThreads(n)
    except ImportError:
        pass
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)
    os.environ["LOWLIGHT_MAPPER_THREADS"] = str(n)


def main(argv: list[str] | None = None) -> int:
    from .errors import LowlightMapperError
    from .progress import set_progress

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    _setup_logging(args.verbose, args.quiet)
    set_progress(False if args.quiet else None)
    _set_threads(args.threads)
    try:
        rc = args.func(args)
        return int(rc or 0)
    except LowlightMapperError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1
    except Exception as e:  # unexpected: one line, traceback with -v and in the log
        log.debug("unexpected error", exc_info=True)
        print(f"error: unexpected {type(e).__name__}: {e}" + ("" if args.verbose else " (run with -v for the traceback)"),
              file=sys.stderr)
        if args.verbose:
            import traceback

            traceback.print_exc()
        return 1


if __name__ == "__main__":
    sys.exit(main())
