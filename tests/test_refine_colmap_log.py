"""COLMAP's glog lines (hundreds per incremental mapping) stay off the user's terminal unless -vv (DEBUG)."""

import logging

import pytest


def _map_empty_database(tmp_path):
    import pycolmap

    db = tmp_path / "database.db"
    pycolmap.Database.open(str(db)).close()
    (tmp_path / "models").mkdir()
    pycolmap.incremental_mapping(str(db), str(tmp_path), str(tmp_path / "models"), pycolmap.IncrementalPipelineOptions())


@pytest.mark.parametrize("debug", [False, True])
def test_incremental_mapping_log_lines_only_at_debug(tmp_path, capfd, debug):
    import pycolmap

    from lowlight_mapper.refine.incremental import colmap_log_quiet

    lg = logging.getLogger("lowlight_mapper.refine.incremental")
    old_level = lg.level
    lg.setLevel(logging.DEBUG if debug else logging.INFO)
    before = pycolmap.logging.minloglevel
    try:
        with colmap_log_quiet():
            _map_empty_database(tmp_path)
    finally:
        lg.setLevel(old_level)
    err = capfd.readouterr().err
    assert ("Loading database" in err) == debug
    assert pycolmap.logging.minloglevel == before  # restored
