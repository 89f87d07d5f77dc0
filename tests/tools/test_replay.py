"""tools/replay.py puts a recording onto a bus, frame for frame, with its timing (scaled)."""

from __future__ import annotations

import can
import numpy as np

import replay
from locomon_edge.frames import FrameBatch, messages_to_batch, read_frames, write_frames


def recording(path, n=200, period_s=0.005):
    rng = np.random.default_rng(1)
    b = FrameBatch(1.7e9 + np.arange(n) * period_s, (np.arange(n) % 2).astype(np.int16),
                   np.where(np.arange(n) % 2, 0x120, 0x110).astype(np.uint32), np.ones(n, bool),
                   np.full(n, 64, np.uint8), rng.integers(0, 256, (n, 64), dtype=np.uint8), np.zeros(n, np.uint8))
    write_frames(path, b)
    return b


def receive_all(bus, n, timeout=5.0):
    got = []
    while len(got) < n:
        m = bus.recv(timeout)
        if m is None:
            break
        got.append(m)
    return got


def test_frames_arrive_in_order_on_their_channels(tmp_path):
    src = recording(tmp_path / "r.blf")
    rx0 = can.Bus(interface="virtual", channel="t-a", fd=True)
    rx1 = can.Bus(interface="virtual", channel="t-b", fd=True)
    try:
        summary = replay.main(str(tmp_path / "r.blf"), "virtual", ["t-a", "t-b"], speed=0)
        a = messages_to_batch(receive_all(rx0, 100))
        b = messages_to_batch(receive_all(rx1, 100))
    finally:
        rx0.shutdown()
        rx1.shutdown()
    assert summary["sent"] == 200 and summary["errors"] == 0
    np.testing.assert_array_equal(a.data, src.data[0::2])  # recorded bus 0 -> first channel
    np.testing.assert_array_equal(b.data, src.data[1::2])
    assert (a.arbitration_id == 0x110).all() and a.is_fd.all()


def test_pacing_follows_recorded_time_scaled(tmp_path):
    recording(tmp_path / "r.blf", n=100, period_s=0.01)  # 0.99 s of recording
    rx = can.Bus(interface="virtual", channel="t-c", fd=True)
    try:
        summary = replay.main(str(tmp_path / "r.blf"), "virtual", ["t-c"], speed=3.0)
        got = receive_all(rx, 100)
    finally:
        rx.shutdown()
    assert len(got) == 100
    assert summary["wall_s"] >= 0.99 / 3.0 * 0.95  # not faster than the scaled recording
    t = np.array([m.timestamp for m in got])
    assert np.all(np.diff(t) >= 0)
    assert read_frames(tmp_path / "r.blf").timestamp.size == 100
