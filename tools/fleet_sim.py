"""Fleet scale: N simulated vehicles -> one Zenoh router -> one depot collector, on loopback.

    python tools/fleet_sim.py [--vehicles 50] [--burst 100] [--live-s 20] [--hours 24]
                              [--snapshot-interval-s 60] [--day-alarms 100] [--out results.json]

Phase 1 (live): every vehicle publishes 1 Hz estimates (per bogie and module, the real core's
estimate set) and 1 Hz health, and raises a burst of ``--burst`` alarms at once (outbox first,
then live). Phase 2 (back from a day out of reach): every vehicle leaves, fills its outbox with
``--hours`` of snapshots (one per ``--snapshot-interval-s``, the daemon's default 60 s) and
``--day-alarms`` alarms, then all come back at the same moment and go on publishing live; the
collector catches every outbox up. The router and the collector are separate processes
(``locomon-edge depot router`` and ``collect``); the vehicles share this process, one Zenoh
session each. Checks that the database holds every record of every outbox exactly once and that
every vehicle received the depot's outbox acknowledgement; prints measured numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from fleet import SimVehicle, estimate_template

from locomon_edge.zsession import free_port, tcp, wait_transport

HERE = Path(__file__).resolve().parent


def _counts(db: Path) -> tuple[dict[str, int], int]:
    if not db.exists():
        return {}, 0
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
    try:
        rec = dict(con.execute("SELECT vehicle, COUNT(*) FROM records GROUP BY vehicle").fetchall())
        alarms = con.execute("SELECT COUNT(*) FROM alarm_events").fetchone()[0]
        return rec, alarms
    except sqlite3.OperationalError:
        return {}, 0
    finally:
        con.close()


def _wait(pred, timeout_s: float, period_s: float = 0.25) -> float | None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return time.monotonic() - t0
        time.sleep(period_s)
    return None


class Ticker:
    """Publishes every connected vehicle's 1 Hz estimates and health on a thread."""

    def __init__(self, vehicles: list[SimVehicle]):
        self.vehicles = vehicles
        self.stop = threading.Event()
        self.ticks = 0
        self.overruns = 0
        self._t = threading.Thread(target=self._run, name="ticker", daemon=True)

    def start(self):
        self._t.start()
        return self

    def _run(self):
        nxt = time.monotonic()
        while not self.stop.is_set():
            for v in self.vehicles:
                if v.session is not None:
                    try:
                        v.publish_tick()
                    except Exception:  # noqa: BLE001 - a vehicle reconnecting
                        pass
            self.ticks += 1
            nxt += 1.0
            delay = nxt - time.monotonic()
            if delay < 0:
                self.overruns += 1
                nxt = time.monotonic()
            self.stop.wait(max(0.0, delay))

    def close(self):
        self.stop.set()
        self._t.join(5)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(HERE.parent / "config" / "locomon.yaml"))
    ap.add_argument("--vehicles", type=int, default=50)
    ap.add_argument("--burst", type=int, default=100, help="alarms each vehicle raises at once (phase 1)")
    ap.add_argument("--live-s", type=float, default=20.0, help="length of the live phase")
    ap.add_argument("--hours", type=float, default=24.0, help="time out of reach (phase 2)")
    ap.add_argument("--snapshot-interval-s", type=float, default=None, help="default: the config's outbox setting")
    ap.add_argument("--day-alarms", type=int, default=100, help="alarms raised while out of reach")
    ap.add_argument("--page-size", type=int, default=None, help="outbox page size (default: the config's)")
    ap.add_argument("--db", help="collector database (default: a temporary directory)")
    ap.add_argument("--out", help="write the results JSON here")
    ap.add_argument("--timeout-s", type=float, default=600.0, help="give up waiting after this long")
    ap.add_argument("--keep", action="store_true", help="keep the temporary directory")
    args = ap.parse_args(argv)

    from locomon_edge.config import load_config

    cfg = load_config(args.config)
    snap_s = args.snapshot_interval_s or cfg.shell.outbox.snapshot_interval_s
    page = args.page_size or cfg.shell.outbox.page_size
    prefix = cfg.shell.zenoh.key_prefix
    tmp = Path(tempfile.mkdtemp(prefix="fleet_"))
    db = Path(args.db) if args.db else tmp / "depot.sqlite"
    port = free_port()
    ep = tcp(port)
    py = sys.executable
    procs: list[subprocess.Popen] = []
    vehicles: list[SimVehicle] = []
    ticker = None
    results: dict = {"vehicles": args.vehicles, "burst": args.burst, "hours": args.hours,
                     "snapshot_interval_s": snap_s, "page_size": page, "day_alarms": args.day_alarms}
    try:
        procs.append(subprocess.Popen([py, "-m", "locomon_edge.cli", "depot", "router", "--listen", ep],
                                      stderr=open(tmp / "router.log", "w")))
        procs.append(subprocess.Popen(
            [py, "-m", "locomon_edge.cli", "depot", "collect", "--config", args.config, "--connect", ep, "--db", str(db),
             "--poll-s", "5", "--stale-s", "3", "--status-s", "5", "--stats-json", str(tmp / "collector.json")],
            stderr=open(tmp / "collector.log", "w")))
        template = estimate_template(cfg)
        results["estimates_per_vehicle"] = len(template)
        for i in range(args.vehicles):
            v = SimVehicle(f"sim-{i:03d}", template, prefix, page_size=page, config_hash=cfg.config_hash, seed=i)
            v.connect([ep])
            vehicles.append(v)
        if not all(wait_transport(v.session, 20) for v in vehicles):
            raise RuntimeError("vehicles could not reach the router")
        if _wait(db.exists, 30) is None:
            raise RuntimeError("the collector did not create its database")
        time.sleep(1.0)  # let the collector's subscriber declaration reach the router
        # -- phase 1: live + burst -------------------------------------------------------------------
        ticker = Ticker(vehicles).start()
        time.sleep(min(3.0, args.live_s / 4))
        t_burst = time.monotonic()
        for v in vehicles:
            v.raise_alarms(args.burst)
        n_burst = args.vehicles * args.burst
        dt = _wait(lambda: _counts(db)[1] >= n_burst, args.timeout_s)
        results["burst_alarms"] = n_burst
        results["burst_stored_s"] = None if dt is None else round(time.monotonic() - t_burst, 2)
        rest = args.live_s - (time.monotonic() - t_burst)
        if rest > 0:
            time.sleep(rest)
        # -- phase 2: out of reach for a day, then all back at once ------------------------------------
        for v in vehicles:
            v.disconnect()
        t0 = time.monotonic()
        for v in vehicles:
            v.offline_day(args.hours, snap_s, args.day_alarms)
        results["outbox_fill_s"] = round(time.monotonic() - t0, 2)
        total_records = sum(len(v.records) for v in vehicles)
        day_records = sum(len(v.records) for v in vehicles) - n_burst
        day_bytes = sum(sum(len(r) for r in v.records[args.burst:]) for v in vehicles)
        results["day_records"] = day_records
        results["day_mb"] = round(day_bytes / 1e6, 1)
        time.sleep(max(0.0, 4.0 - (time.monotonic() - t0)))  # longer than the collector's stale_s
        t_back = time.monotonic()
        threads = [threading.Thread(target=v.connect, args=([ep],)) for v in vehicles]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        want = {v.vehicle: len(v.records) for v in vehicles}

        def all_stored():
            rec, _ = _counts(db)
            return all(rec.get(k, 0) >= n for k, n in want.items())

        dt = _wait(all_stored, args.timeout_s, 0.5)
        t_done = time.monotonic()
        results["catchup_s"] = None if dt is None else round(t_done - t_back, 2)
        if dt is not None:
            results["catchup_records_per_s"] = round(day_records / (t_done - t_back), 1)
            results["catchup_mb_per_s"] = round(day_bytes / 1e6 / (t_done - t_back), 2)
        acked = _wait(lambda: all(v.acked_upto >= len(v.records) for v in vehicles), 60)
        results["all_acked"] = acked is not None
        time.sleep(2.0)
        results["live_ticks"] = ticker.ticks
        results["ticker_overruns"] = ticker.overruns
        ticker.close()
        ticker = None
        # -- verification -------------------------------------------------------------------------------
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=30)
        missing = extra = dup = 0
        for v in vehicles:
            got = [r[0] for r in con.execute("SELECT seq FROM records WHERE vehicle=? ORDER BY seq", (v.vehicle,))]
            missing += len(set(range(1, len(v.records) + 1)) - set(got))
            extra += len(set(got) - set(range(1, len(v.records) + 1)))
            ev = [r[0] for r in con.execute("SELECT seq FROM alarm_events WHERE vehicle=?", (v.vehicle,))]
            dup += len(ev) - len(set(ev))
            missing += len(set(v.alarm_seqs) - set(ev))
        results["records_expected"] = total_records
        results["records_stored"] = con.execute("SELECT COUNT(*) FROM records").fetchone()[0]
        results["alarm_events_expected"] = sum(len(v.alarm_seqs) for v in vehicles)
        results["alarm_events_stored"] = con.execute("SELECT COUNT(*) FROM alarm_events").fetchone()[0]
        results["alarm_events_via"] = dict(con.execute("SELECT via, COUNT(*) FROM alarm_events GROUP BY via").fetchall())
        results["estimate_rows"] = con.execute("SELECT COUNT(*) FROM estimates").fetchone()[0]
        results["raw_windows"] = con.execute("SELECT COUNT(*) FROM raw_windows").fetchone()[0]
        results["health_rows"] = con.execute("SELECT COUNT(*) FROM health").fetchone()[0]
        con.close()
        results["missing"], results["unexpected"], results["duplicates"] = missing, extra, dup
        results["db_mb"] = round(sum(p.stat().st_size for p in db.parent.glob(db.name + "*")) / 1e6, 1)
    finally:
        if ticker is not None:
            ticker.close()
        for v in vehicles:
            v.disconnect()
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
        try:
            results["collector"] = json.loads((tmp / "collector.json").read_text())
        except (OSError, ValueError):
            pass
        results["workdir"] = str(tmp)
    ok = (results.get("missing") == 0 and results.get("unexpected") == 0 and results.get("duplicates") == 0
          and results.get("catchup_s") is not None and results.get("burst_stored_s") is not None)
    results["ok"] = bool(ok)
    text = json.dumps(results, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    if not args.keep and not args.db and ok:
        for f in tmp.iterdir():
            f.unlink()
        tmp.rmdir()
    return 0 if ok else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
