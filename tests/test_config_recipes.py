"""Shipped recipes load strictly; bad recipes name the key and the file; dump/load round trip."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from lowlight_mapper.config import RECIPE_DIR, Recipe, dump_recipe, list_recipes, load_recipe, to_dict
from lowlight_mapper.errors import ConfigError

EXPECTED = {"realsense_d435", "tum_rgbd", "sevenscenes", "euroc_mono", "synthetic_site"}
RECIPES = sorted(RECIPE_DIR.glob("*.yaml"))


def test_expected_recipes_are_shipped():
    assert EXPECTED <= {p.stem for p in RECIPES}
    names = dict(list_recipes())
    for n in EXPECTED:
        assert names[n], f"{n} has no description"


@pytest.mark.parametrize("path", RECIPES, ids=lambda p: p.stem)
def test_recipe_loads_strictly_and_round_trips(path, tmp_path):
    r = load_recipe(path)
    assert r.name == path.stem
    assert load_recipe(path.stem) == r  # by name as by path
    # the resolved recipe written as YAML loads back to the same recipe
    out = tmp_path / "resolved.yaml"
    dump_recipe(r, out)
    assert load_recipe(out) == r


@pytest.mark.parametrize("path", RECIPES, ids=lambda p: p.stem)
def test_every_set_field_is_commented(path):
    """Each field a recipe sets (a 'key: value' line inside a section) carries a comment saying why."""
    data = yaml.safe_load(path.read_text())
    defaults = to_dict(Recipe())
    lines = path.read_text().splitlines()
    for section, body in data.items():
        if not isinstance(body, dict):
            continue
        for key in body:
            assert key in defaults[section], f"{path.name}: {section}.{key} unknown"
            pat = re.compile(rf"^\s+{re.escape(key)}\s*:")
            hits = [ln for ln in lines if pat.match(ln)]
            assert hits, f"{path.name}: {section}.{key} not on its own line"
            for ln in hits:
                # the comment is on the line itself or on the line above it
                i = lines.index(ln)
                assert "#" in ln or lines[i - 1].strip().startswith("#"), f"{path.name}: {section}.{key} has no comment"


def test_recipe_values():
    k = load_recipe("sevenscenes")
    assert (k.camera.fx, k.camera.fy, k.camera.depth_fx, k.camera.depth_fy) == (525.0, 525.0, 585.0, 585.0)
    assert k.reader.register_depth is True and k.reader.depth_scale == pytest.approx(0.001)
    t = load_recipe("tum_rgbd")
    assert t.camera.fx == pytest.approx(517.3) and t.camera.cy == pytest.approx(255.3)
    assert t.reader.depth_scale == pytest.approx(1 / 5000)
    e = load_recipe("euroc_mono")
    assert e.track.mode == "mono" and e.fuse.enabled is False
    assert load_recipe("synthetic_site").reader.format == "bag"


def _bad(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    return p


def test_unknown_key_names_key_and_file(tmp_path):
    p = _bad(tmp_path, "fuse:\n  voxel_sise: 0.02\n")
    with pytest.raises(ConfigError) as e:
        load_recipe(p)
    msg = str(e.value)
    assert str(p) in msg and "voxel_sise" in msg and "fuse" in msg


def test_unknown_section_names_it(tmp_path):
    p = _bad(tmp_path, "fusion:\n  voxel_size: 0.02\n")
    with pytest.raises(ConfigError, match="fusion") as e:
        load_recipe(p)
    assert str(p) in str(e.value)


@pytest.mark.parametrize("text,key", [
    ("fuse:\n  voxel_size: two\n", "fuse.voxel_size"),
    ("track:\n  max_corners: 2.5\n", "track.max_corners"),
    ("fuse:\n  enabled: 'yes'\n", "fuse.enabled"),
    ("camera:\n  dist: 0.1\n", "camera.dist"),
    ("reader:\n  stride: true\n", "reader.stride"),
])
def test_wrong_type_names_key_and_file(tmp_path, text, key):
    p = _bad(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_recipe(p)
    assert key in str(e.value) and str(p) in str(e.value)


def test_bad_value_and_bad_yaml(tmp_path):
    with pytest.raises(ConfigError, match="voxel_size"):
        load_recipe(_bad(tmp_path, "fuse:\n  voxel_size: -1.0\n"))
    with pytest.raises(ConfigError, match="not valid YAML at line 2"):
        load_recipe(_bad(tmp_path, "fuse:\n  voxel_size: a: b\n"))
    with pytest.raises(ConfigError, match="mapping"):
        load_recipe(_bad(tmp_path, "- a\n- b\n"))
    with pytest.raises(ConfigError, match="no such recipe"):
        load_recipe("no_such_recipe_name")


def test_overrides():
    r = load_recipe("synthetic_site", ["fuse.voxel_size=0.03", "track.max_corners=150", "camera.dist=[0.1, 0, 0, 0]"])
    assert r.fuse.voxel_size == 0.03 and r.track.max_corners == 150 and r.camera.dist == (0.1, 0.0, 0.0, 0.0)
    with pytest.raises(ConfigError, match="track.max_corners"):
        load_recipe("synthetic_site", ["track.max_corners=many"])
    with pytest.raises(ConfigError, match="key=value"):
        load_recipe(None, ["fuse.voxel_size"])
    with pytest.raises(ConfigError, match="unknown key"):
        load_recipe(None, ["fuse.nope=1"])


def test_bad_set_values_are_blamed_on_the_set_not_the_recipe_file():
    """A --set value that breaks a section names the --set, not the recipe file (which is fine); types read as
    a user writes them ("int or null", not "Optional")."""
    from lowlight_mapper.config import load_recipe
    from lowlight_mapper.errors import ConfigError

    with pytest.raises(ConfigError) as e:
        load_recipe("realsense_d435", ["track.max_corners=300", "fuse.voxel_size=-1"])
    msg = str(e.value)
    assert msg.startswith("--set fuse.voxel_size=-1:") and "voxel_size must be > 0" in msg
    assert "realsense_d435.yaml" not in msg and "max_corners" not in msg
    with pytest.raises(ConfigError, match=r"^--set reader.stop=abc: reader.stop: expected int or null, got 'abc'"):
        load_recipe("realsense_d435", ["reader.stop=abc"])
