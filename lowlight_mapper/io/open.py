"""Format detection and the single entry point :func:`open_sequence` (filled in by the io package)."""

from __future__ import annotations

from pathlib import Path

from ..errors import InputError


def detect_format(path: str | Path) -> str:
    raise InputError(path, "format detection not implemented yet")


def open_sequence(path, recipe=None, **kw):
    raise InputError(path, "readers not implemented yet")
