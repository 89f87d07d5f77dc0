"""The alarm raw-window ring keeps the frames' int16 counts exactly (values are counts x scale)."""

from __future__ import annotations

import numpy as np

from locomon_edge.pipeline.raw_ring import RawRing, _ring_add, _ring_window
from locomon_edge.ticks import TickBlock
from tests.oracles.raw_ring import ring_add_numpy, ring_window_numpy


def test_ring_returns_the_counts_of_the_window_still_held():
    rng = np.random.default_rng(3)
    n_ch, ticks = 5, 100
    scale = np.array([0.0047885494552446055, 0.0011971373638111514, 0.001, 0.02, 0.0047885494552446055])
    ring = RawRing(n_ch, ticks, scale)
    counts = rng.integers(-32767, 32768, size=(250, n_ch)).astype(np.int16)
    counts[7, 2] = counts[120, 0] = -32768  # not available
    values = counts * scale
    values[counts == -32768] = np.nan
    for a in range(0, 250, 10):
        sl = slice(a, a + 10)
        ring.add(TickBlock(np.arange(a, a + 10, dtype=np.int64), values[sl], np.ones((10, 2), bool),
                           np.zeros((10, 2), np.uint8), False))
    idx, got = ring.window(140, 260)  # 150..249 still held, 140..149 overwritten, 250.. not yet
    np.testing.assert_array_equal(idx, np.arange(150, 250))
    assert got.dtype == np.int16
    np.testing.assert_array_equal(got, counts[150:250])
    idx, got = ring.window(118, 125)
    assert idx.size == 0  # long gone
    ring2 = RawRing(n_ch, 300, scale)
    ring2.add(TickBlock(np.arange(250, dtype=np.int64), values, np.ones((250, 2), bool), np.zeros((250, 2), np.uint8), True))
    idx, got = ring2.window(0, 249)
    np.testing.assert_array_equal(got, counts)  # incl. the -32768 (NaN) entries


def test_ring_wraps_inside_a_block_and_keeps_gaps_out():
    scale = np.full(3, 0.01)
    ring = RawRing(3, 95, scale)  # 10-tick blocks wrap inside a block every 95 ticks
    counts = (np.arange(400 * 3).reshape(400, 3) % 30000).astype(np.int16)
    values = counts * scale
    for a in list(range(0, 200, 10)) + list(range(210, 400, 10)):  # ticks 200..209 never arrive
        ring.add(TickBlock(np.arange(a, a + 10, dtype=np.int64), values[a : a + 10], np.ones((10, 2), bool),
                           np.zeros((10, 2), np.uint8), False))
    idx, got = ring.window(300, 399)
    np.testing.assert_array_equal(idx, np.arange(305, 400))
    np.testing.assert_array_equal(got, counts[305:400])
    ring2 = RawRing(3, 400, scale)
    for a in list(range(0, 200, 10)) + list(range(210, 400, 10)):
        ring2.add(TickBlock(np.arange(a, a + 10, dtype=np.int64), values[a : a + 10], np.ones((10, 2), bool),
                            np.zeros((10, 2), np.uint8), False))
    idx, got = ring2.window(190, 219)
    np.testing.assert_array_equal(idx, np.r_[190:200, 210:220])
    np.testing.assert_array_equal(got, counts[np.r_[190:200, 210:220]])


def test_ring_kernel_matches_its_numpy_twin():
    """RawRing.add (one kernel call) and its numpy twin (slice copies) leave identical rings: blocks
    wrapping the ring, a gap, a block longer than the ring, NaNs, shuffled indices."""
    rng = np.random.default_rng(8)
    scale = np.full(4, 0.003)
    a, b = RawRing(4, 97, scale), RawRing(4, 97, scale)
    values = rng.normal(size=(600, 4))
    values[rng.random((600, 4)) < 0.05] = np.nan
    blocks = [np.arange(s, s + 10) for s in range(0, 300, 10)] + [np.arange(320, 450)]  # gap, then > ring
    blocks.append(rng.permutation(np.arange(450, 470)))
    for idx in blocks:
        blk = TickBlock(idx.astype(np.int64), values[idx], np.ones((len(idx), 2), bool),
                        np.zeros((len(idx), 2), np.uint8), False)
        a.add(blk)
        ring_add_numpy(b, blk)
    np.testing.assert_array_equal(a.index, b.index)
    np.testing.assert_array_equal(a.counts, b.counts)
    assert a.counts.dtype == np.int16 and (a.index >= 0).all()
    assert (a.counts == -32768).any() and (a.counts != -32768).any()
    c = RawRing(4, 97, scale)
    for idx in blocks:  # the plain-Python twin of the kernel itself
        _ring_add.py_func(c.counts, c.index, c.scale, idx.astype(np.int64), values[idx])
    np.testing.assert_array_equal(c.counts, a.counts)


def test_window_kernel_matches_its_numpy_twin():
    """RawRing.window (one kernel pass) = its numpy twin (chunked numpy): partly overwritten and
    missing samples, NaN/inf, values beyond the int16 range, halves rounded to even."""
    rng = np.random.default_rng(9)
    scale = np.array([0.01, 0.003, 0.02, 0.5])
    ring = RawRing(4, 500, scale)
    counts = rng.integers(-40000, 40000, size=(1300, 4)).astype(np.float64)
    counts[::7, 1] += 0.5  # exact halves
    values = counts * scale
    values[rng.random((1300, 4)) < 0.03] = np.nan
    values[5, 2] = np.inf
    for a in list(range(0, 600, 10)) + list(range(700, 1300, 10)):  # 600..699 never arrive
        idx = np.arange(a, a + 10, dtype=np.int64)
        ring.add(TickBlock(idx, values[a : a + 10], np.ones((10, 2), bool), np.zeros((10, 2), np.uint8), False))
    for first, last in ((750, 1299), (0, 1299), (1200, 1210), (1250, 1400), (10, 5)):
        i1, c1 = ring.window(first, last)
        i2, c2 = ring_window_numpy(ring, first, last)
        np.testing.assert_array_equal(i1, i2)
        np.testing.assert_array_equal(c1, c2)
        assert c1.dtype == np.int16 and i1.dtype == np.int64
        i3, c3 = _ring_window.py_func(ring.counts, ring.index, first, last) if last >= first else (i2, c2)
        np.testing.assert_array_equal(c3, c1)
    i, c = ring.window(800, 1299)
    assert len(i) == 500 and (c == 32767).any() and (c == -32767).any() and (c == -32768).any()
