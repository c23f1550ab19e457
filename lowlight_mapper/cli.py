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
    parser.add_argument("--threads", type=_positive_int, default=None,
                        help="CPU threads for torch/OpenCV/Open3D (default: all cores)")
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


def _positive_int(text: str) -> int:
    """``--threads 0`` / ``-2`` used to be accepted (OMP_NUM_THREADS=0, torch refuses it later)."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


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
    from .progress import set_progress

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    _setup_logging(args.verbose, args.quiet)
    set_progress(False if args.quiet else None)
    _set_threads(args.threads)
    previous = _catch_sigterm()
    try:
        return _dispatch(args)
    finally:
        from .pipeline import join_warm_imports

        join_warm_imports()  # a run that failed early must not exit in the middle of Open3D's import (exit 134)
        if previous is not None:
            import signal

            signal.signal(signal.SIGTERM, previous)


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, ``timeout``, a cluster scheduler) raised as an interrupt, so the same cleanup runs.

    By default Python dies on SIGTERM without unwinding: ``convert`` left its ``.NAME.partial-PID``
    recording (433 MB for the kitchen as a bag) beside the output. Once pycolmap is loaded its own
    (glog) handler takes SIGTERM over and the process still dies at once; a run's stage folder is then
    cleaned by the next run and a half-written recording by the next write of the same name.
    """


def _catch_sigterm():
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def on_term(signum, frame):
        raise Terminated()

    try:
        return signal.signal(signal.SIGTERM, on_term)
    except (ValueError, OSError):
        return None


def _dispatch(args) -> int:
    from .errors import LowlightMapperError

    try:
        rc = args.func(args)
        return int(rc or 0)
    except LowlightMapperError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except Terminated:
        print("error: terminated (SIGTERM)", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1
    except Exception as e:  # noqa: BLE001 - sorted below
        why = _interrupted(e)  # Ctrl-C inside a compiled kernel surfaces as SystemError from KeyboardInterrupt
        if why is not None:
            term = isinstance(why, Terminated)
            print("error: terminated (SIGTERM)" if term else "error: interrupted", file=sys.stderr)
            return 143 if term else 130
        if isinstance(e, OSError) and (e.filename or e.strerror):
            # the environment, not a bug: a full disk, a missing or unwritable folder; one line naming the file
            log.debug("OS error", exc_info=True)
            where = f"{e.filename}: " if e.filename else ""
            print(f"error: {where}{e.strerror or e}" + (f" (and {e.filename2})" if e.filename2 else ""),
                  file=sys.stderr)
            if args.verbose:
                import traceback

                traceback.print_exc()
            return 1
        return _unexpected(e, args)


def _interrupted(e: BaseException) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt (or :class:`Terminated`) an exception was raised from, if any."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def _unexpected(e: Exception, args) -> int:
    """An error nobody raised on purpose: one line, the traceback with ``-v`` and in the log."""
    log.debug("unexpected error", exc_info=e)
    print(f"error: unexpected {type(e).__name__}: {e}" + ("" if args.verbose else " (run with -v for the traceback)"),
          file=sys.stderr)
    if args.verbose:
        import traceback

        traceback.print_exception(e)
    return 1


if __name__ == "__main__":
    sys.exit(main())
