"""Play a recorded CAN log onto a bus with its timing, or scaled.

    python tools/replay.py LOG --interface socketcan --channel vcan0 [--channel vcan1] [--speed X]

With one ``--channel`` every frame goes to it; with several, the recording's bus number i (0 =
can0 = bogie A) goes to the i-th channel. ``--speed 2`` plays twice as fast, ``--speed 0`` as fast
as the bus takes it. Frames whose bus has no channel are skipped (counted). Prints a summary.
"""

from __future__ import annotations

import sys
import time


def main(log: str, interface: str = "socketcan", channels: list[str] | None = None, speed: float = 1.0,
         fd: bool = True) -> dict:
    import can

    from locomon_edge.frames import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, iter_frame_batches

    channels = channels or ["vcan0"]
    buses = [can.Bus(interface=interface, channel=ch, fd=fd) for ch in channels]
    sent = skipped = errors = 0
    t_rec0 = None
    t_wall0 = time.perf_counter()
    max_late = 0.0
    try:
        for batch in iter_frame_batches(log, 1024):
            for i in range(len(batch)):
                if batch.flags[i] & FLAG_ERROR:
                    skipped += 1
                    continue
                ch = int(batch.channel[i])
                if len(buses) == 1:
                    bus = buses[0]
                elif 0 <= ch < len(buses):
                    bus = buses[ch]
                else:
                    skipped += 1
                    continue
                t = float(batch.timestamp[i])
                if t_rec0 is None:
                    t_rec0 = t
                if speed > 0:
                    due = t_wall0 + (t - t_rec0) / speed
                    delay = due - time.perf_counter()
                    if delay > 0.0005:
                        time.sleep(delay)
                    else:
                        max_late = max(max_late, -delay)
                n = int(batch.dlc[i])
                msg = can.Message(
                    arbitration_id=int(batch.arbitration_id[i]),
                    is_extended_id=bool(batch.flags[i] & FLAG_EXTENDED),
                    is_remote_frame=bool(batch.flags[i] & FLAG_REMOTE),
                    is_fd=bool(batch.is_fd[i]),
                    bitrate_switch=bool(batch.is_fd[i]),
                    dlc=n,
                    data=bytes(batch.data[i, :n]),
                )
                for attempt in range(50):
                    try:
                        bus.send(msg, timeout=0.1)
                        sent += 1
                        break
                    except can.CanOperationError:  # transmit queue full: wait for the bus
                        time.sleep(0.001)
                else:
                    errors += 1
    finally:
        for b in buses:
            b.shutdown()
    wall = time.perf_counter() - t_wall0
    return {"sent": sent, "skipped": skipped, "errors": errors, "wall_s": round(wall, 3),
            "max_late_s": round(max_late, 4)}


if __name__ == "__main__":
    import argparse
    import json

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log")
    p.add_argument("--interface", default="socketcan")
    p.add_argument("--channel", action="append", help="output bus (repeat: recorded bus i -> i-th channel)")
    p.add_argument("--speed", type=float, default=1.0, help="time scale (2 = twice as fast, 0 = no pacing)")
    p.add_argument("--classic", action="store_true", help="open the bus without CAN FD")
    a = p.parse_args()
    try:
        print(json.dumps(main(a.log, a.interface, a.channel, a.speed, not a.classic)))
    except Exception as e:  # noqa: BLE001 - a tool: one clear line, status 1
        print(f"replay: {e}", file=sys.stderr)
        sys.exit(1)
