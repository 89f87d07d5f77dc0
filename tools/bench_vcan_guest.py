"""Run inside the emulated guest kernel (``tools/bench.py --vcan`` boots it): frames per second the
daemon's SocketCAN receive path sustains, over a bare python-can receive loop, on vcan0.

    bench_vcan_guest.py --out OUT.json [--quick] [--frames N]

Both receivers read the same feed: can-utils' ``canplayer -t`` (C, timestamps ignored: as fast as
the guest sends) plays N valid CAN FD frames of bogie A (FrameCodec, CRC and counter correct) onto
vcan0. vcan does not push back, so a receiver slower than the sender loses frames in its socket
queue; the sustained rate is frames received over the time from the first to the last. Receivers:

* ``bare``: ``can.Bus(interface="socketcan", channel="vcan0", fd=True)`` and ``bus.recv()`` in a loop
  (what a user would write with python-can);
* ``daemon``: the daemon's :class:`~locomon_edge.shell.sources.SocketCanSource` on an asyncio loop
  (event-loop reader, raw ``struct canfd_frame`` reads parsed with numpy into FrameBatches), the
  handler counting frames (receive path only; decode, CRC and alignment are timed on the host).

``vcan_receive_ratio`` = daemon rate / bare rate.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

import numpy as np  # noqa: E402


def make_log(path: Path, n: int) -> Path:
    """A candump log (canplayer format) of n valid FD frames of bogie A on vcan0."""
    from locomon_edge.config import load_config
    from locomon_edge.frames import load_codec

    cfg = load_config(ROOT / "config" / "locomon.yaml")
    codec = load_codec(cfg.can.dbc_path, cfg.vehicle, cfg.can.messages)
    bogie = cfg.vehicle.bogies[0].name
    lay = codec.layouts[bogie]
    rng = np.random.default_rng(0)
    data = codec.encode(bogie, np.arange(n) % 65536, np.zeros(n, np.uint8),
                        rng.normal(scale=0.5, size=(n, lay.n_channels)))
    with open(path, "w") as f:
        for i in range(n):
            f.write(f"({i * 0.001:.6f}) vcan0 {lay.frame_id:03X}##0{bytes(data[i]).hex().upper()}\n")
    return path


def play(log: Path) -> subprocess.Popen:
    return subprocess.Popen(["canplayer", "-t", "-I", str(log)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def bare(log: Path, idle_s: float) -> dict:
    import can

    bus = can.Bus(interface="socketcan", channel="vcan0", fd=True)
    try:
        proc = play(log)
        n, t_first, t_last = 0, None, None
        while True:
            msg = bus.recv(timeout=idle_s)
            if msg is None:
                break
            t = time.perf_counter()
            if t_first is None:
                t_first = t
            t_last = t
            n += 1
        proc.wait(60)
    finally:
        bus.shutdown()
    return {"frames": n, "seconds": (t_last - t_first) if n > 1 else float("nan")}


def daemon(log: Path, idle_s: float) -> dict:
    from locomon_edge.shell.sources import SocketCanSource

    state = {"n": 0, "first": None, "last": None}

    def handler(batch, expected_bogie):
        t = time.perf_counter()
        if state["first"] is None:
            state["first"] = t
        state["last"] = t
        state["n"] += len(batch)

    async def main():
        loop = asyncio.get_running_loop()
        src = SocketCanSource("vcan0", 0, handler, max_per_read=512, timeout_s=60.0)
        src.open(loop)
        try:
            proc = play(log)
            while True:
                before = state["n"]
                await asyncio.sleep(idle_s)
                if state["n"] == before and (state["n"] > 0 or proc.poll() is not None):
                    break
            proc.wait(60)
        finally:
            src.close()

    asyncio.run(main())
    n = state["n"]
    return {"frames": n, "seconds": (state["last"] - state["first"]) if n > 1 else float("nan")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--frames", type=int, default=None)
    a = ap.parse_args()
    n = a.frames or (5000 if a.quick else 20000)
    with tempfile.TemporaryDirectory() as tmp:
        log = make_log(Path(tmp) / "feed.log", n)
        rb = bare(log, 3.0)
        rd = daemon(log, 3.0)
    fb = rb["frames"] / rb["seconds"]
    fd = rd["frames"] / rd["seconds"]
    out = {"vcan_receive_ratio": fd / fb, "vcan_bare_frames_per_s": fb, "vcan_daemon_frames_per_s": fd,
           "vcan_frames_sent": n, "vcan_bare_frames_received": rb["frames"],
           "vcan_daemon_frames_received": rd["frames"], "vcan_guest_cpus": os.cpu_count()}
    a.out.write_text(json.dumps(out, indent=2))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
