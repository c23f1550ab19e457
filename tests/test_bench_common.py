"""Benchmark helpers: a child process's peak memory is its own, not its parent's."""

from __future__ import annotations

import subprocess
import sys

import pytest

from lowlight_mapper.bench.common import peak_rss_mib


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="VmHWM is Linux's")
def test_child_peak_memory_is_not_the_parents():
    big = bytearray(400 * 2**20)  # this process at 400+ MiB when the child is forked
    for i in range(0, len(big), 4096):
        big[i] = 1
    assert peak_rss_mib() > 400
    code = ("import resource; from lowlight_mapper.bench.common import peak_rss_mib; "
            "print(peak_rss_mib(), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    child, inherited = map(float, out.stdout.split())  # ru_maxrss said ~400+ here: the parent's high-water mark
    assert child < 200  # the child's own: an interpreter and numpy
    del big


_STAGE_CHILD = """
import json, sys
from lowlight_mapper.run import RunDir, peak_rss_mib

def allocate(out):
    buf = bytearray(300 * 2**20)
    for i in range(0, len(buf), 4096):  # touch every page: resident, not only reserved
        buf[i] = 1
    (out / "x.txt").write_text("ok")
    return {"n": len(buf)}

run = RunDir(sys.argv[1])
small = run.run_stage("00_small", 1, {}, {}, lambda out: {})
big = run.run_stage("10_alloc", 1, {}, {}, allocate)
print(json.dumps([json.loads((r.path / ".stage.json").read_text())["peak_rss_mib"] for r in (small, big)]
                 + [run.manifest()["stages"]["10_alloc"]["peak_rss_mib"]]))
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="VmHWM is Linux's")
def test_stage_records_the_process_peak_memory(tmp_path):
    import json

    out = subprocess.run([sys.executable, "-c", _STAGE_CHILD, str(tmp_path / "run")], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    small, big, in_manifest = json.loads(out.stdout)
    assert small < 200  # a fresh interpreter with numpy
    assert big >= small + 290  # the stage that allocated 300 MiB raised the high-water mark by that much
    assert in_manifest == big
