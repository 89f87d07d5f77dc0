"""One fleet emulator process: a slice of the fleet's :class:`~fleet.vehicles.SimVehicle` s, driven
by ``tools/fleet_sim.py`` over stdin/stdout.

    cd tools && python -m fleet.emulator --first 0 --count 250 --connect tcp/127.0.0.1:7447 --template T.json

Sessions (``--sessions``): ``process`` (the default) multiplexes every vehicle of the process on ONE
Zenoh session: each vehicle declares its own key expressions on it (``locomon/<vehicle>/...``:
outbox and raw-window queryables, acknowledgement and close subscribers, publishers), so the depot
sees exactly what a session per vehicle would give it. Its callbacks are direct (on zenoh's
threads) and only hand the work to ``--dispatch-threads`` Python threads, so a process holds a few
dozen threads whatever its vehicle count. ``vehicle``: one session per vehicle as a real vehicle
computer has (5 threads a vehicle with plain callbacks, or ``--direct-callbacks``), which stopped
at about 700 vehicles on this machine (docs/results/fleet.md). A vehicle "out of reach"
undeclares its interface (its own session, if it has one, is closed).

Protocol: one JSON object a line on stdin (``{"cmd": ..., ...}``), one JSON reply a line on stdout
(``{"ok": true, ...}`` or ``{"ok": false, "error": ...}``). Commands:

- ``connect`` (``names``: a subset, default all): open the process's session (once) and declare
  those vehicles on it, or open their own sessions (``--sessions vehicle``), and wait for a
  transport; replies ``connected``, ``failed``, ``s``.
- ``ticks`` (``on``, ``refresh_every``, ``period_s``): start / stop the live output of every
  connected vehicle every ``period_s`` (the daemon's ``publish_interval_ms``; default 1 s), each
  vehicle at its own phase in the period (a real fleet's vehicles are not in step);
  the estimate values are redrawn every ``refresh_every`` ticks (:meth:`SimVehicle.publish_tick`).
- ``burst`` (``n``): every connected vehicle raises ``n`` alarms (outbox first, then live).
- ``offline`` (``names``, ``hours``, ``snapshot_interval_s``, ``alarms``): those vehicles leave
  and fill their outboxes as a day out of reach does; replies ``records`` and ``bytes`` added.
- ``status``: per vehicle ``[records in the outbox, acknowledged up to, alarm events]``, the live
  messages put, ticks, overruns, outbox queries answered.
- ``expected``: per vehicle the outbox length and its alarm sequence numbers (the verification).
- ``quit``: close every session, reply this process's CPU seconds and peak RSS, exit.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import queue
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from fleet.vehicles import SimVehicle

from locomon_edge.zsession import n_transports, wait_transport


class Dispatcher:
    """Zenoh callbacks of many vehicles served by a few Python threads: the direct callback (on a
    zenoh thread) only queues the handler and its sample or query, so zenoh's threads are never
    held by a handler. A query is finalized by the handler (``query.drop()``), not by the callback's
    return."""

    def __init__(self, threads: int = 4):
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self.handled = 0
        self.failed = 0
        self._threads = [threading.Thread(target=self._run, name=f"dispatch-{i}", daemon=True)
                         for i in range(max(1, threads))]
        for t in self._threads:
            t.start()

    def wrap(self, fn):
        from zenoh.handlers import Callback

        put = self._q.put
        return Callback(lambda x: put((fn, x)), indirect=False)

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            fn, x = item
            try:
                fn(x)
                self.handled += 1
            except Exception:  # noqa: BLE001 - one bad sample does not stop the vehicles
                self.failed += 1

    def backlog(self) -> int:
        return self._q.qsize()

    def close(self) -> None:
        for _ in self._threads:
            self._q.put(None)
        for t in self._threads:
            t.join(5)


class Emulator:
    def __init__(self, vehicles: list[SimVehicle], connect: list[str], shared_session: bool = True,
                 dispatch_threads: int = 4):
        self.vehicles = vehicles
        self.shared_session = shared_session
        self.session = None  # the one session of every vehicle (shared_session)
        self.dispatcher = Dispatcher(dispatch_threads) if shared_session else None
        self.by_name = {v.vehicle: v for v in vehicles}
        self.endpoints = connect
        self.published = 0
        self.ticks = 0
        self.overruns = 0
        self.refresh_every = 10
        self.period_s = 1.0
        self._tick_stop: threading.Event | None = None
        self._tick_thread: threading.Thread | None = None
        self._lock = threading.Lock()  # a vehicle's session is not swapped under the ticker

    def _pick(self, names) -> list[SimVehicle]:
        return self.vehicles if names is None else [self.by_name[n] for n in names if n in self.by_name]

    def connect(self, names=None, timeout_s: float = 60.0) -> dict:
        t0 = time.monotonic()
        todo = [v for v in self._pick(names) if v.session is None]
        if self.shared_session:
            if self.session is None:
                from locomon_edge.zsession import open_checked, session_config

                conf = session_config("peer", connect=self.endpoints)
                conf.insert_json5("transport/shared_memory/enabled", "false")  # see SimVehicle.connect
                self.session = open_checked(conf)
            linked = wait_transport(self.session, timeout_s)
            with self._lock:
                for v in todo:
                    v.attach(self.session, self.dispatcher.wrap)
            n = len(todo) if linked else 0
            return {"connected": n, "failed": len(todo) - n, "s": round(time.monotonic() - t0, 2)}

        def one(v):
            v.connect(self.endpoints)
            return wait_transport(v.session, timeout_s)

        with ThreadPoolExecutor(8) as ex:
            ok = list(ex.map(one, todo))
        return {"connected": sum(ok), "failed": len(ok) - sum(ok), "s": round(time.monotonic() - t0, 2)}

    def ticks_on(self, refresh_every: int = 10, period_s: float = 1.0) -> dict:
        if self._tick_thread is None:
            self.refresh_every = max(1, int(refresh_every))
            self.period_s = max(0.05, float(period_s))
            self._tick_stop = threading.Event()
            self._tick_thread = threading.Thread(target=self._tick_loop, name="ticker", daemon=True)
            self._tick_thread.start()
        return {}

    def ticks_off(self) -> dict:
        if self._tick_thread is not None:
            self._tick_stop.set()
            self._tick_thread.join(10)
            self._tick_thread = None
        return {}

    def _tick_loop(self) -> None:
        """Each period: vehicle k of n publishes at k/n of the period."""
        n = max(1, len(self.vehicles))
        t_sec = time.monotonic()
        while not self._tick_stop.is_set():
            refresh = self.ticks % self.refresh_every == 0
            for k, v in enumerate(self.vehicles):
                delay = t_sec + self.period_s * k / n - time.monotonic()
                if delay > 0 and self._tick_stop.wait(delay):
                    return
                with self._lock:
                    if v.session is None:
                        continue
                    try:
                        self.published += v.publish_tick(refresh=refresh)
                    except Exception:  # noqa: BLE001 - a session closing under us
                        pass
            self.ticks += 1
            t_sec += self.period_s
            if time.monotonic() > t_sec:
                self.overruns += 1
                t_sec = time.monotonic()

    def burst(self, n: int) -> dict:
        t0 = time.time()
        count = 0
        for v in self.vehicles:
            if v.session is not None:
                with self._lock:
                    count += len(v.raise_alarms(int(n)))
        return {"alarms": count, "t_first": t0, "t_last": time.time()}

    def offline(self, names, hours: float, snapshot_interval_s: float, alarms: int) -> dict:
        t0 = time.monotonic()
        picked = self._pick(names)
        before = {v.vehicle: len(v.records) for v in picked}
        for v in picked:
            with self._lock:
                v.disconnect()
        n_bytes = n_rec = 0
        for v in picked:
            v.offline_day(hours, snapshot_interval_s, alarms)
            new = v.records[before[v.vehicle]:]
            n_rec += len(new)
            n_bytes += sum(len(r) for r in new)
        return {"records": n_rec, "bytes": n_bytes, "vehicles": len(picked), "s": round(time.monotonic() - t0, 2)}

    def status(self) -> dict:
        return {"vehicles": {v.vehicle: [len(v.records), v.acked_upto, len(v.alarm_seqs)] for v in self.vehicles},
                "published": self.published, "ticks": self.ticks, "overruns": self.overruns,
                "queries": sum(v.queries for v in self.vehicles),
                "connected": sum(v.session is not None for v in self.vehicles),
                "linked": sum(n_transports(v.session) > 0 for v in self.vehicles if v.session is not None),
                "threads": threading.active_count(), "os_threads": _os_threads(),
                "dispatch_backlog": self.dispatcher.backlog() if self.dispatcher else 0}

    def expected(self) -> dict:
        return {"vehicles": {v.vehicle: {"records": len(v.records), "alarm_seqs": list(v.alarm_seqs)}
                             for v in self.vehicles}}

    def quit(self) -> dict:
        self.ticks_off()
        for v in self.vehicles:
            with self._lock:
                v.disconnect()
        if self.session is not None:
            self.session.close()
            self.session = None
        if self.dispatcher is not None:
            self.dispatcher.close()
        ru = resource.getrusage(resource.RUSAGE_SELF)
        return {"cpu_s": round(ru.ru_utime + ru.ru_stime, 2), "peak_rss_mb": round(ru.ru_maxrss / 1024, 1)}


def _os_threads() -> int | None:
    """Threads of this process (zenoh's included), from /proc."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Threads:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--first", type=int, required=True, help="index of this process's first vehicle")
    ap.add_argument("--count", type=int, required=True, help="vehicles in this process")
    ap.add_argument("--name-format", default="sim-{:04d}", help="vehicle id from its index")
    ap.add_argument("--connect", action="append", required=True, metavar="EP", help="router endpoint")
    ap.add_argument("--template", required=True, help="JSON file: the core's estimate list (fleet.estimate_template)")
    ap.add_argument("--prefix", default="locomon")
    ap.add_argument("--page-size", type=int, default=200)
    ap.add_argument("--config-hash", default="sim")
    ap.add_argument("--sessions", choices=("process", "vehicle"), default="process",
                    help="one Zenoh session for every vehicle of the process (default), or one per vehicle")
    ap.add_argument("--dispatch-threads", type=int, default=4,
                    help="Python threads serving the shared session's callbacks (--sessions process)")
    ap.add_argument("--direct-callbacks", action="store_true",
                    help="--sessions vehicle: zenoh callbacks on zenoh's threads, not a thread each")
    args = ap.parse_args(argv)
    template = json.loads(Path(args.template).read_text())
    vehicles = [SimVehicle(args.name_format.format(i), template, args.prefix, page_size=args.page_size,
                           config_hash=args.config_hash, seed=i) for i in range(args.first, args.first + args.count)]
    for v in vehicles:
        v.direct_callbacks = args.direct_callbacks
    emu = Emulator(vehicles, args.connect, shared_session=args.sessions == "process",
                   dispatch_threads=args.dispatch_threads)
    handlers = {
        "connect": lambda m: emu.connect(m.get("names"), float(m.get("timeout_s", 60))),
        "ticks": lambda m: (emu.ticks_on(m.get("refresh_every", 10), m.get("period_s", 1.0)) if m.get("on", True)
                            else emu.ticks_off()),
        "burst": lambda m: emu.burst(m["n"]),
        "offline": lambda m: emu.offline(m.get("names"), float(m["hours"]), float(m["snapshot_interval_s"]),
                                         int(m.get("alarms", 0))),
        "status": lambda m: emu.status(),
        "expected": lambda m: emu.expected(),
        "quit": lambda m: emu.quit(),
    }
    out = sys.stdout
    for line in sys.stdin:
        if not line.strip():
            continue
        try:
            msg = json.loads(line)
            reply = {"ok": True, **handlers[msg["cmd"]](msg)}
        except Exception as e:  # noqa: BLE001 - one bad command is an error reply, not a dead process
            reply = {"ok": False, "error": f"{type(e).__name__}: {e}"}
            msg = {}
        out.write(json.dumps(reply, separators=(",", ":")) + "\n")
        out.flush()
        if msg.get("cmd") == "quit":
            break
    else:
        emu.quit()  # the driver went away
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
