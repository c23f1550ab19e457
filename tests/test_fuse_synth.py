"""End to end on the synthetic site (slow: renders two 300-frame visits at 320x240).

Fuses each visit from its ground-truth poses, checks the F-score against the site's GT mesh and
that ``compare`` finds the free-standing wall the generator moved by 10 cm between the visits.
"""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def visits(tmp_path_factory):
    synth = pytest.importorskip("lowlight_mapper.synth.generate")
    from lowlight_mapper.fuse.config import FuseConfig
    from lowlight_mapper.fuse.stage import fuse_stage
    from lowlight_mapper.io.open import open_sequence

    d = tmp_path_factory.mktemp("synth")
    out = {}
    for name, moved in (("v1", 0.0), ("v2", 0.1)):
        rec = synth.generate(d / name, frames=300, seed=0, fmt="tum", width=320, height=240,
                             moved_wall_offset_m=moved)
        seq = open_sequence(rec)
        fuse_stage(FuseConfig(), seq, seq.groundtruth, None, d / f"fuse_{name}")
        out[name] = (d / f"fuse_{name}" / "mesh.ply", seq)
    return out


def test_fscore_against_site_gt(visits):
    from lowlight_mapper.evaluate.mesh import evaluate_mesh

    mesh, seq = visits["v1"]
    r = evaluate_mesh(mesh, seq.gt_mesh_path, threshold=0.02, samples=100000, crop="observed",
                      trajectory=seq.groundtruth, intrinsics=seq.intrinsics, min_views=3)
    assert r["precision"] > 0.93
    assert r["fscore"] > 0.88


def test_compare_finds_moved_site_wall(visits):
    from lowlight_mapper.evaluate.compare import compare_meshes
    from lowlight_mapper.fuse.clean import read_mesh
    from lowlight_mapper.synth.site import make_site

    a = read_mesh(visits["v2"][0])
    b = read_mesh(visits["v1"][0])
    s, _, _ = compare_meshes(a, b, threshold=0.05)
    lo, hi = (np.asarray(x) for x in make_site(0, moved_wall_offset_m=0.1).moved_wall_box)
    assert s["regions"], "no change found"
    top = s["regions"][0]
    c = np.asarray(top["centroid"])
    assert np.all(c[:2] > lo[:2] - 0.3) and np.all(c[:2] < hi[:2] + 0.3)  # on the moved wall
    assert 0.06 < abs(top["mean_signed_m"]) < 0.13
    assert top["area_m2"] > 1.0
    # nothing else of that size changed
    assert all(r["area_m2"] < 0.5 * top["area_m2"] for r in s["regions"][1:])
