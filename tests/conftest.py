import os
from pathlib import Path

import pytest

from lowlight_mapper.data import shared_data_dir

os.environ.setdefault("LOWLIGHT_MAPPER_PROGRESS", "0")


@pytest.fixture(scope="session")
def shared_data() -> Path:
    d = shared_data_dir()
    if d is None:
        pytest.skip("shared data not found (../shared/data or $LOWLIGHT_MAPPER_DATA)")
    return d


def need_data(shared: Path, rel: str) -> Path:
    p = shared / rel
    if not p.exists():
        pytest.skip(f"{p} not present")
    return p


@pytest.fixture
def calls(tmp_path, monkeypatch) -> Path:
    """The file the fake pipeline stages of the pipeline tests append their names to (``$FAKE_CALLS``)."""
    p = tmp_path / "calls.txt"
    monkeypatch.setenv("FAKE_CALLS", str(p))
    return p
