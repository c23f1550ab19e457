"""Progress bars for long loops: tqdm on a terminal, silent otherwise (the CLI decides)."""

from __future__ import annotations

import os
import sys
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")

_ENABLED: bool | None = None  # None: auto (stderr is a terminal)


def set_progress(enabled: bool | None) -> None:
    """Force progress bars on/off (None = only when stderr is a terminal). Called by the CLI."""
    global _ENABLED
    _ENABLED = enabled


def progress_enabled() -> bool:
    if os.environ.get("LOWLIGHT_MAPPER_PROGRESS") in ("0", "1"):
        return os.environ["LOWLIGHT_MAPPER_PROGRESS"] == "1"
    if _ENABLED is not None:
        return _ENABLED
    return sys.stderr.isatty()


def progress(iterable: Iterable[T], total: int | None = None, desc: str = "", unit: str = "frame") -> Iterator[T]:
    """Wrap ``iterable`` in a progress bar when enabled."""
    if not progress_enabled():
        yield from iterable
        return
    from tqdm import tqdm

    yield from tqdm(iterable, total=total, desc=desc, unit=unit, leave=False, dynamic_ncols=True)
