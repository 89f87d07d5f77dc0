"""The alarm raw-window ring: the last samples of every channel by sample index, kept as the frames'
int16 counts, so that an alarm's raw window (pre-trigger included) can be copied out when it is
raised. Pure numeric state: no files, no clock."""

from __future__ import annotations

import numpy as np
from numba import njit

from ..ticks import TickBlock


@njit(cache=True)
def _count(v, scale):
    """The frame's int16 count of value ``v``: clip(rint(v / scale), -32767, 32767); -32768 when
    ``v`` is not finite (not available)."""
    c = v / scale
    if not np.isfinite(c):
        return np.int16(-32768)
    c = np.rint(c)
    if c > 32767.0:
        c = 32767.0
    elif c < -32767.0:
        c = -32767.0
    return np.int16(c)


@njit(cache=True)
def _ring_add(counts, index, scale, sample_index, block_values):
    """counts[i % n] = the int16 counts of block_values[i], index[i % n] = i, for the block's last
    n samples (n = the ring's length)."""
    n = counts.shape[0]
    k = sample_index.shape[0]
    for r in range(max(0, k - n), k):
        i = sample_index[r]
        s = i % n
        index[s] = i
        for j in range(counts.shape[1]):
            counts[s, j] = _count(block_values[r, j], scale[j])


@njit(cache=True)
def _ring_window(counts, index, first, last):
    """(indices, int16 counts) of the samples first..last held in the ring."""
    n = counts.shape[0]
    nc = counts.shape[1]
    k = 0
    for i in range(first, last + 1):
        if index[i % n] == i:
            k += 1
    idx = np.empty(k, np.int64)
    out = np.empty((k, nc), np.int16)
    r = 0
    for i in range(first, last + 1):
        s = i % n
        if index[s] != i:
            continue
        idx[r] = i
        out[r] = counts[s]
        r += 1
    return idx, out


class RawRing:
    """The last ``ticks`` samples of every channel by sample index, for alarm raw windows.

    Kept as the frames' int16 counts (value = counts x scale, -32768 = not available): half the
    memory of float32 and a window is a plain copy. One kernel call a block on the 1 kHz path (a
    numpy call there costs much more when the caches went cold between 10 ms slices)."""

    def __init__(self, n_channels: int, ticks: int, scale: np.ndarray | None = None):
        self.counts = np.full((ticks, n_channels), -32768, np.int16)
        self.index = np.full(ticks, -1, np.int64)
        self.scale = np.ones(n_channels) if scale is None else np.asarray(scale, np.float64)
        self.n = ticks

    def add(self, block: TickBlock) -> None:
        """Keep the block's samples."""
        idx, values = block.sample_index, block.values
        if values.dtype != np.float64 or idx.dtype != np.int64:  # the kernel's one signature
            idx, values = np.asarray(idx, np.int64), np.asarray(values, np.float64)
        _ring_add(self.counts, self.index, self.scale, idx, values)

    def window(self, first: int, last: int) -> tuple[np.ndarray, np.ndarray]:
        """(sample_index, int16 counts) of the samples of [first, last] still in the ring (one
        kernel pass: no event-loop stall at an alarm capture)."""
        if last < first:
            return np.zeros(0, np.int64), np.empty((0, self.counts.shape[1]), np.int16)
        return _ring_window(self.counts, self.index, int(first), int(last))
