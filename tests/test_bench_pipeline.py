"""The whole-pipeline benchmark: its machinery on a tiny synthetic site, its metrics on known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lowlight_mapper.bench import pipeline as bp
from lowlight_mapper.geometry import Trajectory

# light settings so that the tiny run stays a few seconds: no GLB/OBJ, no plan image, fewer mesh samples
_LIGHT = ["export.mesh_formats=[ply]", "export.plan_view=false", "evaluate.mesh_samples=20000"]


def _line(n: int, speed: float, rate: float = 30.0) -> Trajectory:
    t = np.arange(n) / rate
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = speed * t
    return Trajectory(t, T)


def test_rpe_seconds_known_answers():
    gt = _line(90, 1.0)
    assert bp.rpe_seconds(gt, gt) == pytest.approx(0.0, abs=1e-12)
    # 10 % too fast: 0.1 m of error over every second
    assert bp.rpe_seconds(_line(90, 1.1), gt) == pytest.approx(0.1, rel=1e-6)
    # half the scale, undone by the Sim(3) scale
    assert bp.rpe_seconds(_line(90, 0.5), gt, scale=2.0) == pytest.approx(0.0, abs=1e-9)
    # every 3rd pose only (COLMAP): still judged over 1 s
    sub = _line(90, 1.1).subset(np.arange(0, 90, 3))
    assert bp.rpe_seconds(sub, gt) == pytest.approx(0.1, rel=1e-6)
    # shorter than 1 s: no pair
    assert math.isnan(bp.rpe_seconds(_line(20, 1.0), _line(20, 1.0)))


@pytest.fixture(scope="module")
def tiny_site(tmp_path_factory):
    """34 frames (1.1 s) of the synthetic dark site at 160x120, with its true trajectory and mesh."""
    return bp.synthetic_site(tmp_path_factory.mktemp("site"), frames=34, width=160, height=120, shadow_size=64,
                             overrides=_LIGHT)


def test_suite_on_tiny_site(tiny_site, tmp_path):
    seq = tiny_site
    assert seq.frames == 34 and seq.depth and seq.duration_s == pytest.approx(34 / 30, abs=0.01)
    systems = [bp.SystemSpec("ours (none)", "ours", ["enhance.method=none"]),
               bp.SystemSpec("Open3D RGB-D odometry + TSDF", "open3d", seeded=False, needs_depth=True),
               bp.SystemSpec("ours (broken)", "ours", ["enhance.method=no-such-enhancer"])]
    tables, records = bp.bench_tables([seq], systems, tmp_path / "work", seeds=1, isolate=False)
    t = tables[0]
    assert t.columns == bp.COLUMNS
    rows = {r[1]: dict(zip(t.columns, r)) for r in t.rows}
    assert set(rows) == {s.name for s in systems}

    ours = rows["ours (none)"]
    assert ours["frames"] == 34 and ours["runs"] == 1
    ate = ours["ATE Sim3 cm (median)"]
    assert isinstance(ate, float) and math.isfinite(ate) and 0 < ate < 5.0  # cm, on 34 frames of a 1.1 m path
    # RPE over 1 s of a 1.1 s, 160x120 recording is a handful of pairs: across noise realisations of the
    # same site it spans 1.5-18 cm (synth notes), so this only checks that it is a sane number
    assert math.isfinite(ours["ATE SE3 cm"]) and 0 < ours["RPE 1 s cm"] < 25.0
    assert ours["with pose %"] > 90
    for col in ("enhance ms/f", "track ms/f", "refine ms/f", "fuse ms/f"):
        assert ours[col] is not None and ours[col] >= 0, col
    parts = sum(ours[c] for c in ("enhance ms/f", "track ms/f", "refine ms/f", "fuse ms/f"))
    # e2e: the wall time from the start of enhance to the end of fuse: at least track + refine + fuse (they run
    # one after another; enhance runs beside track by default), at most the sum of the four stages plus the
    # pipeline's bookkeeping between them (cache keys, renames: well under 0.5 s in all)
    assert sum(ours[c] for c in ("track ms/f", "refine ms/f", "fuse ms/f")) <= ours["e2e ms/f"] <= parts + 500.0 / 34
    assert ours["e2e / duration"] == pytest.approx(ours["e2e ms/f"] * 34 / 1000.0 / seq.duration_s, rel=1e-6)
    assert ours["peak RSS MiB"] > 50
    assert 0.2 < ours["F@2cm"] <= 1.0

    o3d = rows["Open3D RGB-D odometry + TSDF"]
    assert math.isfinite(o3d["ATE Sim3 cm (median)"]) and o3d["track ms/f"] > 0
    assert o3d["F@2cm"] is not None and 0 <= o3d["F@2cm"] <= 1

    broken = rows["ours (broken)"]
    assert str(broken["ATE Sim3 cm (median)"]).startswith("error: ") and "no-such-enhancer" in broken["ATE Sim3 cm (median)"]

    md = t.markdown()
    assert "| ours (none) |" in md and "error: " in md
    speed = {r[1]: dict(zip(tables[1].columns, r)) for r in tables[1].rows}
    assert set(speed) == {"ours (none)"}  # ours only, the failed run left out
    sp = speed["ours (none)"]
    assert sp["e2e s"] == pytest.approx(ours["e2e ms/f"] * 34 / 1000.0, rel=1e-6)
    assert sp["real-time factor"] == pytest.approx(ours["e2e / duration"], rel=1e-6)
    for col in ("enhance CPU ms/f", "track CPU ms/f", "refine CPU ms/f", "fuse CPU ms/f"):
        assert sp[col] is not None and sp[col] > 0, col
    # the process's CPU time over the mapping span: enhance's and track's CPU columns both count their shared span
    cpu_parts = sum(sp[c] for c in ("enhance CPU ms/f", "track CPU ms/f", "refine CPU ms/f", "fuse CPU ms/f")) * 34 / 1000
    cpu_later = sum(sp[c] for c in ("track CPU ms/f", "refine CPU ms/f", "fuse CPU ms/f")) * 34 / 1000
    assert cpu_later * 0.999 - 0.01 <= sp["e2e CPU s"] <= cpu_parts + 0.5  # + the bookkeeping between stages
    assert sp["load avg"] is not None and sp["load avg"] >= 0
    targets = bp.targets_table(records, [])
    assert targets.columns[-1] == "met"


def test_missing_data_is_a_note(tmp_path):
    tables = bp.run_suite(tmp_path, tmp_path / "no_data_here", synth_frames=None, systems=[], seeds=1,
                          memory_check=False)
    notes = " ".join(tables[0].notes)
    assert "redkitchen: skipped" in notes and "EuRoC: skipped" in notes
    assert tables[0].rows == []


def test_kitchen_pingpong_same_frames(shared_data, tmp_path):
    if not (shared_data / bp.KITCHEN).is_dir():
        pytest.skip("redkitchen frames not in the shared data")
    spec = bp.kitchen_pingpong(shared_data, tmp_path, 5, 12)
    assert spec.frames == 12
    names = [(tmp_path / "kitchen_pingpong_5x12" / f"frame-{i:06d}.pose.txt").resolve().name for i in range(12)]
    # 0 1 2 3 4 3 2 1 0 1 2 3
    assert [int(n[6:12]) for n in names] == [0, 1, 2, 3, 4, 3, 2, 1, 0, 1, 2, 3]


@pytest.mark.slow
def test_child_process_isolation(tiny_site, tmp_path):
    """The real path: each system in a child process, its own peak memory."""
    seq = tiny_site
    r = bp.run_system(seq, bp.SystemSpec("ours (none)", "ours", ["enhance.method=none"]), tmp_path / "run", isolate=True)
    assert "error" not in r, r
    assert math.isfinite(r["ate_sim3_m"]) and r["ate_sim3_m"] < 0.05
    assert r["peak_rss_mib"] > 50
    bad = bp.run_system(seq, bp.SystemSpec("x", "ours", ["enhance.method=nope"]), tmp_path / "bad", isolate=True)
    assert "nope" in bad["error"]
