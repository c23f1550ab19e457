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
