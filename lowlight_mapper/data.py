"""Where the shared real data lives (tests and benchmarks; never committed)."""

from __future__ import annotations

import os
from pathlib import Path


def shared_data_dir(override: str | Path | None = None) -> Path | None:
    """``override``, ``$LOWLIGHT_MAPPER_DATA`` or ``../shared/data`` relative to the repository, if present."""
    cands = []
    if override:
        cands.append(Path(override))
    if os.environ.get("LOWLIGHT_MAPPER_DATA"):
        cands.append(Path(os.environ["LOWLIGHT_MAPPER_DATA"]))
    repo = Path(__file__).resolve().parent.parent
    cands += [repo.parent / "shared" / "data", Path.cwd().parent / "shared" / "data"]
    for c in cands:
        if c.is_dir():
            return c
    return None
