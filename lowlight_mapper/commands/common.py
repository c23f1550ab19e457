"""Shared argparse helpers for subcommands (light: no heavy imports)."""

from __future__ import annotations


def add_recipe_args(p, default: str | None = None) -> None:
    """``--recipe NAME|PATH`` and repeatable ``--set key=value``."""
    p.add_argument("--recipe", default=default, help="recipe name (see 'lowlight-mapper recipes') or YAML path")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a recipe field, e.g. --set camera.fx=585 (repeatable)")


def load_recipe_from_args(args):
    from ..config import load_recipe

    return load_recipe(getattr(args, "recipe", None), getattr(args, "overrides", None))


def check_output(path, kind: str = "dir", not_inside=None):
    """Refuse, before any work, an output the command could not write: one ``InputError`` line.

    ``kind`` is ``"dir"`` (an output folder: may exist as a folder) or ``"file"`` (may exist as a
    file; overwriting is the command's own decision). Checks that the output is not the other kind,
    that no part of its parent path is a file, and that the nearest existing folder can be written
    (probed by creating and removing an empty folder there: permissions, read-only mounts, /proc), and,
    with ``not_inside``, that it does not lie in that input folder.
    Without this the first write deep inside a stage failed as "unexpected FileExistsError" /
    "FileNotFoundError: /proc/.x.partial-123". Returns the path.
    """
    import os
    import tempfile
    from pathlib import Path

    from ..errors import InputError

    p = Path(path)
    if not_inside is not None and Path(not_inside).is_dir():
        src = Path(not_inside).resolve()
        if p.resolve() == src or src in p.resolve().parents:
            raise InputError(p, f"the output must not lie inside the recording {not_inside} "
                                "(inputs are never written to)")
    if p.exists() or p.is_symlink():
        if kind == "dir" and not p.is_dir():
            raise InputError(p, "exists and is a file, not a folder: give another output folder")
        if kind == "file" and p.is_dir():
            raise InputError(p, "exists and is a folder, not a file: give an output file name")
    base = p if (kind == "dir" and p.is_dir()) else p.parent
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise InputError(base, f"is a file, so {p} cannot be created under it")
    try:
        probe = tempfile.mkdtemp(prefix=".lowlight-write-test-", dir=base)
        os.rmdir(probe)
    except OSError as e:
        raise InputError(p, f"cannot write the output here ({base}: {e.strerror or e})") from None
    return p
