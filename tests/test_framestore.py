"""FrameStore v2 (raw arrays, derived colour), the fast bag reader and the streaming helpers."""

from __future__ import annotations

import numpy as np
import pytest

from lowlight_mapper.errors import InputError
from lowlight_mapper.geometry import Intrinsics
from lowlight_mapper.io.base import Frame
from lowlight_mapper.io.framestore import FrameStore, derived_color
from lowlight_mapper.io.stream import depth_of, prefetch, read_frames

K = Intrinsics(64, 48, 52.0, 51.0, 31.7, 23.2)


def _frames(n=10, seed=0, depth=True):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        d16 = rng.integers(0, 6000, (K.height, K.width)).astype(np.uint16)
        d16[rng.random(d16.shape) < 0.1] = 0
        f = Frame(i, 100.0 + i / 30.0, K, color_u8=rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8),
                  depth_m=d16.astype(np.float32) * np.float32(0.001) if depth else None)
        f.meta["d16"] = d16
        out.append(f)
    return out


def test_round_trip_stored_colour_and_index(tmp_path):
    frames = _frames(6)
    with FrameStore(tmp_path / "fs") as fs:
        for f in frames[::2]:
            fs.write(f.index, f.timestamp, f.grey_u8, f.color_u8)
    fs = FrameStore(tmp_path / "fs")
    assert fs.meta["version"] == 2 and fs.color_mode == "stored"
    assert sorted(fs.index) == [0, 2, 4] and len(fs) == 3 and 2 in fs and 1 not in fs
    assert fs.index[4] == pytest.approx(frames[4].timestamp, abs=1e-9)
    for f in frames[::2]:
        assert np.array_equal(fs.grey(f.index), f.grey_u8)
        assert np.array_equal(fs.color(f.index), f.color_u8)
    g = fs.grey(2)
    g[:] = 0  # a copy: the store is read-only
    assert np.array_equal(fs.grey(2), frames[2].grey_u8)
    with pytest.raises(InputError):
        fs.grey(1)
    # the raw layout: one (N, H, W) array, row k = k-th row of the index
    raw = np.fromfile(tmp_path / "fs" / "grey.u8", np.uint8).reshape(3, K.height, K.width)
    assert np.array_equal(raw[1], frames[2].grey_u8)


def test_append_later_rows_win_and_truncated_data_is_an_error(tmp_path):
    a, b = _frames(3, seed=1), _frames(3, seed=2)
    with FrameStore(tmp_path / "fs") as fs:
        for f in a:
            fs.write(f.index, f.timestamp, f.grey_u8)
    with FrameStore(tmp_path / "fs") as fs:  # appending (as the version-1 store did)
        fs.write(1, 5.0, b[1].grey_u8)
    fs = FrameStore(tmp_path / "fs")
    assert len(fs) == 3 and fs.index[1] == 5.0 and fs.color_mode == "none" and fs.color(0) is None
    assert np.array_equal(fs.grey(1), b[1].grey_u8) and np.array_equal(fs.grey(2), a[2].grey_u8)
    with pytest.raises(InputError, match="cannot append"):
        with FrameStore(tmp_path / "fs") as fs2:
            fs2.write(9, 9.0, np.zeros((10, 10), np.uint8))
    p = tmp_path / "fs" / "grey.u8"
    p.write_bytes(p.read_bytes()[:-10])
    with pytest.raises(InputError, match="truncated"):
        FrameStore(tmp_path / "fs").grey(0)


def test_derived_colour_is_the_grey_gain_applied_to_rgb(tmp_path):
    from lowlight_mapper.enhance.api import apply_gain

    rng = np.random.default_rng(3)
    color = rng.integers(0, 120, (K.height, K.width, 3), dtype=np.uint8)
    grey = Frame(0, 0.0, K, color_u8=color).grey_u8
    enh_f32 = np.clip(grey.astype(np.float32) / 255.0 * rng.uniform(1.0, 3.0, grey.shape).astype(np.float32), 0, 1)
    enh_u8 = np.clip(enh_f32 * 255 + 0.5, 0, 255).astype(np.uint8)
    want = apply_gain(color, grey, enh_f32)  # the colour the enhance stage used to store
    got = derived_color(color, grey, enh_u8)
    d = np.abs(got.astype(int) - want.astype(int))
    # the only difference: the gain uses the stored (rounded) grey, E +- 0.5, instead of the float
    # one, so a channel c moves by at most 0.5 c / (G + 2) + rounding
    bound = 0.5 * color / (grey.astype(np.float64) + 2.0)[..., None] + 1.0
    assert np.all(d <= bound) and d.mean() < 0.5
    # exact formula: RGB x (E + 2) / (G + 2), rounded
    e, g = enh_u8.astype(np.float64), grey.astype(np.float64)
    exact = np.clip(np.rint(color * ((e + 2) / (g + 2))[..., None]), 0, 255)
    assert np.abs(got - exact).max() <= 1
    with FrameStore(tmp_path / "fs", color="derived") as fs:
        fs.write(7, 0.0, enh_u8)
    fs = FrameStore(tmp_path / "fs")
    assert fs.color_mode == "derived" and fs.color(7) is None  # no recording at hand
    assert np.array_equal(fs.color(7, color), got)

    class Src:
        random_access = True

        def __getitem__(self, i):
            return Frame(i, 0.0, K, color_u8=color)

    assert np.array_equal(FrameStore(tmp_path / "fs", source=Src()).color(7), got)


def test_version_1_folders_still_read(tmp_path):
    import cv2

    yy, xx = np.mgrid[0:K.height, 0:K.width]
    f = Frame(3, 1.5, K, color_u8=np.stack([xx * 3, yy * 4, xx + yy], -1).astype(np.uint8))
    d = tmp_path / "v1"
    d.mkdir()
    (d / "index.csv").write_text("index,timestamp\n3,1.5\n")
    cv2.imwrite(str(d / "000003.grey.png"), f.grey_u8)
    cv2.imwrite(str(d / "000003.color.jpg"), cv2.cvtColor(f.color_u8, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 100])
    fs = FrameStore(d)
    assert fs.meta["version"] == 1 and list(fs.index) == [3]
    assert np.array_equal(fs.grey(3), f.grey_u8)
    assert np.abs(fs.color(3).astype(int) - f.color_u8).mean() < 3


def test_bag_fast_reader_equals_playback_and_reads_only_what_is_asked(tmp_path):
    from lowlight_mapper.io import open_sequence
    from lowlight_mapper.io.write import write_sequence

    frames = _frames(12)
    bag = write_sequence(iter(frames), tmp_path / "s.bag", "bag", K, rate_hz=30.0, depth_scale=0.001)
    seq = open_sequence(bag)
    play = list(seq._iter_playback())  # pyrealsense2 playback, the reference
    fast = list(seq.iter_frames())
    assert [f.index for f in fast] == list(range(12)) == [f.index for f in play]
    for a, b in zip(play, fast):
        assert np.array_equal(a.color_u8, b.color_u8) and np.array_equal(a.depth_m, b.depth_m)
        assert a.timestamp == b.timestamp
    # iteration of the sequence now goes the fast way
    assert all(np.array_equal(a.color_u8, b.color_u8) for a, b in zip(seq, fast))
    # depth only, raw units, a sparse selection
    part = list(seq.iter_frames([9, 1, 4], color=False, depth_as_u16=True))
    assert [f.index for f in part] == [1, 4, 9]
    for f in part:
        assert f.color_u8 is None and f.grey_u8 is None and f.depth_m is None
        d, s = depth_of(f)
        assert d.dtype == np.uint16 and s == pytest.approx(0.001) and np.array_equal(d, frames[f.index].meta["d16"])
    # colour only
    c = list(seq.iter_frames(range(0, 12, 5), depth=False))
    assert [f.index for f in c] == [0, 5, 10] and all(f.depth_m is None for f in c)
    assert np.array_equal(c[1].grey_u8, frames[5].grey_u8)
    # the generic helper: fast path on bags, plain indexing elsewhere
    assert [f.index for f in read_frames(seq, [3, 2], color=False)] == [2, 3]

    class Plain:
        random_access = True

        def __getitem__(self, i):
            return frames[i]

    got = list(read_frames(Plain(), [5, 1], color=False, depth_as_u16=True))
    assert [f.index for f in got] == [1, 5] and depth_of(got[0])[1] == 1.0


def test_prefetch_order_errors_and_early_stop():
    assert list(prefetch(iter(range(50)), depth=3)) == list(range(50))

    def bad():
        yield 1
        raise InputError("x", "broken")

    with pytest.raises(InputError):
        list(prefetch(bad()))
    seen = []

    def slow():
        for i in range(1000):
            seen.append(i)
            yield i

    for i in prefetch(slow(), depth=2):
        if i == 3:
            break
    assert len(seen) < 20  # the producer stopped soon after the consumer


def test_prefetch_starts_at_once_and_stops_when_dropped():
    import gc
    import threading
    import time

    started = threading.Event()

    def gen():
        started.set()
        for i in range(10**6):
            yield i

    it = prefetch(gen(), depth=2, name="t-prefetch")
    assert started.wait(5)  # working before the first next()
    del it
    gc.collect()
    for _ in range(50):
        if not any(t.name == "t-prefetch" for t in threading.enumerate()):
            break
        time.sleep(0.1)
    assert not any(t.name == "t-prefetch" for t in threading.enumerate())


def _rss_file_kib() -> int | None:
    try:
        for line in open("/proc/self/status"):
            if line.startswith("RssFile:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


@pytest.mark.skipif(_rss_file_kib() is None, reason="needs Linux's RssFile")
def test_reading_every_frame_does_not_grow_resident_memory(tmp_path):
    # a memory map made every frame read once count in the reader's resident memory (3000 frames: +0.9 GiB)
    rng = np.random.default_rng(0)
    h, w, n = 480, 640, 120  # 37 MB of grey and 110 MB of colour
    with FrameStore(tmp_path / "fs", color="stored") as fs:
        for i in range(n):
            fs.write(i, i / 30.0, rng.integers(0, 256, (h, w), dtype=np.uint8),
                     rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    fs = FrameStore(tmp_path / "fs")
    before = _rss_file_kib()
    total = 0
    for i in range(n):
        g, c = fs.grey(i), fs.color(i)
        assert g.shape == (h, w) and c.shape == (h, w, 3) and g.flags.writeable
        total += int(g[0, 0]) + int(c[0, 0, 0])
    grown_mib = (_rss_file_kib() - before) / 1024
    assert grown_mib < 20, f"file-backed resident memory grew by {grown_mib:.0f} MiB reading {n} frames"
    fs.close()
    assert fs._fds == {}


def test_a_pickled_store_reads_with_its_own_descriptor(tmp_path):
    import pickle

    with FrameStore(tmp_path / "fs") as fs:
        for i in range(3):
            fs.write(i, i / 30.0, np.full((8, 6), 10 * i, np.uint8))
    fs = FrameStore(tmp_path / "fs")
    assert fs.grey(1)[0, 0] == 10 and len(fs._fds) == 1
    copy = pickle.loads(pickle.dumps(fs))
    assert copy._fds == {}
    fs.close()  # the original's descriptor is gone; the copy opens its own
    assert copy.grey(2)[0, 0] == 20
    copy.close()
