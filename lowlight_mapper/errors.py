"""Exception types of the library. The CLI turns them into one-line messages and exit code 1."""

from __future__ import annotations

from pathlib import Path


class LowlightMapperError(Exception):
    """Base of every error the library raises on purpose."""


class InputError(LowlightMapperError):
    """A recording, image, trajectory or mesh that cannot be used.

    The message names the file and the problem, e.g. ``"rgb.txt: timestamps out of order at line 12"``.
    """

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}" if path is not None else problem)


class MissingIntrinsicsError(InputError):
    """A recording that carries no intrinsics (image folders, videos, TUM folders) opened without a camera."""


class ConfigError(LowlightMapperError):
    """A recipe or ``--set`` override that is not valid (unknown key, wrong type, bad value)."""


class StageError(LowlightMapperError):
    """A pipeline stage that could not produce its outputs."""
