"""Fleet scale: N emulated vehicles -> a mesh of Zenoh routers -> one depot collector, on loopback.

    python tools/fleet_sim.py [--vehicles 50] [--vehicle-procs 1] [--routers 1] [--db URL]
                              [--live-s 20] [--burst 10] [--catchup-vehicles N] [--hours 24]
                              [--day-alarms 100] [--router-outage-s 0] [--out results.json]
                              [--results-page docs/results/fleet.md]

Processes (each its own, all on 127.0.0.1): ``--routers`` Zenoh routers (``locomon-edge depot
router``), router *i* connecting to every router before it (explicit endpoints, scouting and
gossip off); ``--collectors`` collectors (``depot collect --connect`` the last router, ``--db``
passed as given, or ``pgtemp``: a throwaway PostgreSQL server of this run; several collectors
need PostgreSQL and share it through the vehicle leases); ``--vehicle-procs`` emulator processes
(``tools/fleet/emulator.py``: the light vehicles of :mod:`fleet.vehicles`, one Zenoh session per
process, or per vehicle with ``--sessions vehicle``) spread over the other routers (all on the one
router when ``--routers 1``). Vehicles and the collectors are never on the same router when there
are two or more, so every sample, query and acknowledgement crosses the mesh.

A collector outage (``--collector-kill-s S`` > 0, two or more collectors) follows the router
outage: the collector holding most leases is SIGKILLed, the vehicles raise ``--outage-alarms``
alarms, the hand-over is timed (until a surviving collector holds each of its leases), and it is
started again under a new id after at least S seconds.

Phases, each bounded by ``--phase-timeout-s``:

1. steady: every vehicle publishes its 1 Hz estimates (per bogie and module, the real core's
   estimate set) and health for ``--live-s``; measured: messages offered and decoded per second,
   rows written per second, the collector's backlog, CPU of every process.
2. burst: every vehicle raises ``--burst`` alarms at once (outbox first, then live); measured:
   end-to-end alarm latency (the vehicle's raise time to the row first seen in the database,
   polled every 0.2 s) p50/p99, and when the last was stored.
3. router outage (``--router-outage-s S`` > 0): the first vehicle router is SIGKILLed, every
   vehicle raises ``--outage-alarms`` alarms while it is down (those on that router publish into
   nothing), it is started again on the same port after S seconds; measured: the time until every
   outbox record is stored.
4. catch-up: ``--catchup-vehicles`` vehicles (default all) leave, fill their outboxes with
   ``--hours`` of snapshots (one per ``--snapshot-interval-s``) and ``--day-alarms`` alarms, and
   come back at the same moment while the others go on publishing; measured: records/s and MB/s
   until every record is stored.

Then: every vehicle acknowledged, raw windows fetched (bounded by ``--raw-wait-s``), and the
database checked: each vehicle's records are seq 1..N exactly once and its alarm events exactly
the ones it raised. Prints the results as JSON (``--out``: also to a file; ``--results-page``:
the figures as a table into that page between ``<!-- fleet:begin -->`` and ``<!-- fleet:end -->``).
Exit status 0 when every record was stored exactly once, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

from fleet import estimate_template
from fleet.measure import AlarmWatch, FleetDB, StatusTail, load_average, machine, proc_usage

from locomon_edge.zsession import free_port, tcp

HERE = Path(__file__).resolve().parent
PY = sys.executable


class PhaseError(RuntimeError):
    pass


def _mem_available_mb() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def _wait(pred, timeout_s: float, period_s: float = 0.25) -> float | None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if pred():
            return time.monotonic() - t0
        time.sleep(period_s)
    return None


class Child:
    """A router or collector process with its log and its /proc usage."""

    def __init__(self, role: str, argv: list[str], log: Path):
        self.role, self.argv, self.log = role, argv, log
        self.last_usage: dict | None = None
        self._before = {"cpu_s": 0.0, "peak_rss_mb": 0.0}  # earlier incarnations (killed and started again)
        self.restarts = 0
        self.start()

    def start(self):
        self._fh = open(self.log, "ab")
        self.p = subprocess.Popen(self.argv, stdout=self._fh, stderr=subprocess.STDOUT)

    def restart(self, argv: list[str] | None = None) -> None:
        """Start again (after a stop or a kill); CPU and peak RSS carry over from the last one."""
        if self.last_usage:
            self._before = {"cpu_s": self.last_usage["cpu_s"], "peak_rss_mb": self.last_usage["peak_rss_mb"]}
        self.argv = argv or self.argv
        self.restarts += 1
        self.start()

    def usage(self) -> dict | None:
        got = proc_usage(self.p.pid)
        if got is not None:
            b = self._before
            self.last_usage = {"cpu_s": round(b["cpu_s"] + got["cpu_s"], 2), "rss_mb": got["rss_mb"],
                               "peak_rss_mb": max(b["peak_rss_mb"], got["peak_rss_mb"])}
        return self.last_usage

    def stop(self, sig=signal.SIGTERM, timeout_s: float = 30.0) -> None:
        if self.p.poll() is None:
            self.usage()
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(10)
        self._fh.close()


class Emulator(Child):
    """Driver side of one ``tools/fleet/emulator.py`` (JSON lines over its stdin/stdout)."""

    def start(self):
        self._fh = open(self.log, "ab")
        # run as ``-m fleet.emulator`` with tools/ as the working directory: python puts it first on the import path
        self.p = subprocess.Popen(self.argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._fh,
                                  text=True, bufsize=1, cwd=str(HERE))
        self._replies: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self._replies.put(line)
        self._replies.put(None)

    def send(self, cmd: str, **kw) -> None:
        self.p.stdin.write(json.dumps({"cmd": cmd, **kw}) + "\n")
        self.p.stdin.flush()

    def reply(self, timeout_s: float) -> dict:
        try:
            line = self._replies.get(timeout=timeout_s)
        except queue.Empty:
            raise PhaseError(f"{self.role}: no reply within {timeout_s:.0f} s (log {self.log})") from None
        if line is None:
            raise PhaseError(f"{self.role} exited (rc {self.p.poll()}); log {self.log}")
        got = json.loads(line)
        if not got.get("ok"):
            raise PhaseError(f"{self.role}: {got.get('error')}")
        return got


class PgServer:
    """The tool's own PostgreSQL (tools/pgtemp.py: a throwaway server on a Unix socket) and the
    usage of all its processes: CPU is the sum over the postmaster and its children (the backends
    of the collectors' pools; the tool's own short reader connections come and go and are not
    counted once they have exited), memory the sum of their proportional set sizes (``Pss`` of
    /proc/PID/smaps_rollup: shared buffers counted once, not once per backend), its peak the
    largest sum seen (sampled every second)."""

    def __init__(self):
        from pgtemp import TempPostgres

        self.server = TempPostgres().start()
        self.url = self.server.new_database("fleet")
        self.pid = int((self.server.data / "postmaster.pid").read_text().split()[0])
        self.peak_mb = 0.0
        self._gone_cpu: dict[int, float] = {}

    def pids(self) -> list[int]:
        out = [self.pid]
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == self.pid:
                        out.append(int(d.name))
                except (OSError, ValueError, IndexError):
                    pass
        return out

    def usage(self) -> dict | None:
        cpu = pss = 0.0
        seen = {}
        for pid in self.pids():
            u = proc_usage(pid)
            if u is None:
                continue
            seen[pid] = u["cpu_s"]
            try:
                for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
                    if line.startswith("Pss:"):
                        pss += int(line.split()[1]) / 1024
                        break
            except OSError:
                pss += u["rss_mb"]
        # a backend that exited keeps its last CPU seconds in the total (the figures never go back)
        for pid, c in self._gone_cpu.items():
            if pid not in seen:
                cpu += c
        self._gone_cpu.update(seen)
        cpu += sum(seen.values())
        self.peak_mb = max(self.peak_mb, pss)
        return {"cpu_s": round(cpu, 2), "rss_mb": round(pss, 1), "peak_rss_mb": round(self.peak_mb, 1)}

    def stop(self) -> None:
        self.server.stop()


def call_all(emus: list[Emulator], cmd: str, wait_s: float, per: list[dict] | None = None, **kw) -> list[dict]:
    """The same command to every emulator at once (or ``per[i]`` extra arguments), then every reply."""
    for i, e in enumerate(emus):
        e.send(cmd, **kw, **(per[i] if per else {}))
    return [e.reply(wait_s) for e in emus]


class Fleet:
    def __init__(self, args, tmp: Path, db_url: str):
        from locomon_edge.config import load_config

        self.args, self.tmp, self.db_url = args, tmp, db_url
        self.cfg = load_config(args.config)
        self.snap_s = args.snapshot_interval_s or self.cfg.shell.outbox.snapshot_interval_s
        self.page = args.page_size or self.cfg.shell.outbox.page_size
        self.prefix = self.cfg.shell.zenoh.key_prefix
        self.db = FleetDB(db_url)
        self.routers: list[Child] = []
        self.ports: list[int] = []
        self.collector: Child | None = None  # the first collector (its status lines are the ones tailed)
        self.collectors: list[Child] = []
        self.pg = None  # a PgServer when the tool runs its own PostgreSQL
        self.emus: list[Emulator] = []
        self.tail: StatusTail | None = None
        self.names: list[str] = []
        self.placement: dict[str, int] = {}  # vehicle -> router index

    # -- processes ----------------------------------------------------------------------------------
    def router_argv(self, i: int) -> list[str]:
        argv = [PY, "-m", "locomon_edge.cli", "depot", "router", "--listen", tcp(self.ports[i])]
        for j in range(i):
            argv += ["--connect", tcp(self.ports[j])]
        return argv

    def collector_argv(self, c: int, role: str, collector_id: str | None = None) -> list[str]:
        a = self.args
        return [PY, "-m", "locomon_edge.cli", "depot", "collect", "--config", a.config,
                "--connect", tcp(self.ports[self.collector_router]), "--db", self.db_url, "--poll-s", str(a.poll_s),
                "--stale-s", str(a.stale_s), "--status-s", "2", "--stats-json", str(self.tmp / f"{role}.json"),
                "--lease-s", str(a.lease_s), "--collector-id", collector_id or role, *shlex.split(a.collector_args)]

    def start(self) -> dict:
        a = self.args
        n_r = max(1, a.routers)
        self.ports = [free_port() for _ in range(n_r)]
        for i in range(n_r):
            self.routers.append(Child(f"router-{i}", self.router_argv(i), self.tmp / f"router-{i}.log"))
        col_router = self.collector_router = n_r - 1
        vehicle_routers = list(range(n_r - 1)) if n_r > 1 else [0]
        n_c = max(1, a.collectors)
        for c in range(n_c):
            role = "collector" if n_c == 1 else f"collector-{c}"
            self.collectors.append(Child(role, self.collector_argv(c, role), self.tmp / f"{role}.log"))
        self.collector = self.collectors[0]
        self.tail = StatusTail(self.collector.log).start()
        template = estimate_template(self.cfg)
        (self.tmp / "template.json").write_text(json.dumps(template))
        n_p = max(1, min(a.vehicle_procs, a.vehicles))
        first = 0
        for k in range(n_p):
            count = a.vehicles // n_p + (1 if k < a.vehicles % n_p else 0)
            r = vehicle_routers[k % len(vehicle_routers)]
            self.emus.append(Emulator(f"emulator-{k}", [
                PY, "-m", "fleet.emulator", "--first", str(first), "--count", str(count),
                "--connect", tcp(self.ports[r]), "--template", str(self.tmp / "template.json"), "--prefix", self.prefix,
                "--page-size", str(self.page), "--config-hash", self.cfg.config_hash, "--sessions", a.sessions],
                self.tmp / f"emulator-{k}.log"))
            for i in range(first, first + count):
                self.names.append(f"sim-{i:04d}")
                self.placement[f"sim-{i:04d}"] = r
            first += count
        return {"routers": n_r, "collector_router": col_router, "vehicle_routers": vehicle_routers,
                "collectors": n_c, "sessions": a.sessions,
                "vehicle_procs": n_p, "estimates_per_vehicle": len(template),
                "live_messages_per_vehicle_s": len({(e["bogie"], e["module"]) for e in template}) + 1}

    def watch(self, max_rss_mb: float) -> None:
        """Every second: every process's usage (so the peaks are seen), and the collector
        SIGKILLed if its RSS passes ``max_rss_mb`` (its write queue is unbounded: a collector that
        cannot keep up grows until the machine has no memory left)."""
        self._watch_stop = threading.Event()

        def loop():
            while not self._watch_stop.wait(1.0):
                self.usage()
                avail = _mem_available_mb()
                if avail is not None and avail < 2500:
                    self.collector_killed = (f"every process SIGKILLed by the tool: the machine had {avail:.0f} MB "
                                             "of memory left")
                    for ch in self.children():
                        if ch.p.poll() is None:
                            ch.p.kill()
                    return
                for c in self.collectors:
                    if c.p.poll() is None and (c.last_usage or {}).get("rss_mb", 0) > max_rss_mb:
                        self.collector_killed = (f"{c.role} SIGKILLed by the tool at RSS {c.last_usage['rss_mb']:.0f} "
                                                 f"MB (> --max-collector-rss-mb {max_rss_mb:.0f}): it could not keep up")
                        c.p.kill()

        self.collector_killed = None
        threading.Thread(target=loop, name="watchdog", daemon=True).start()

    def children(self) -> list[Child]:
        return [*self.routers, *self.collectors, *self.emus]

    def usage(self) -> dict:
        out = {c.role: c.usage() for c in self.children()}
        if self.pg is not None:
            out["postgresql"] = self.pg.usage()
        return out

    def stop(self) -> dict:
        if getattr(self, "_watch_stop", None) is not None:
            self._watch_stop.set()
        final = {}
        for e in self.emus:
            if e.p.poll() is None:
                try:
                    e.send("quit")
                    final[e.role] = e.reply(60)
                except (PhaseError, OSError, ValueError):
                    pass
        usage = self.usage()
        for c in reversed(self.children()):
            c.stop()
        if self.tail is not None:
            self.tail.close()
        for role, got in final.items():  # the emulators' own getrusage (exact at exit)
            usage[role] = {**(usage.get(role) or {}), "cpu_s": got["cpu_s"], "peak_rss_mb": got["peak_rss_mb"]}
        return usage

    # -- helpers --------------------------------------------------------------------------------------
    def status(self) -> dict:
        got = call_all(self.emus, "status", self.args.phase_timeout_s)
        out = {"vehicles": {}, "published": 0, "overruns": 0, "queries": 0, "connected": 0, "linked": 0}
        for g in got:
            out["vehicles"].update(g["vehicles"])
            for k in ("published", "overruns", "queries", "connected", "linked"):
                out[k] += g[k]
        return out

    def stored_total(self) -> int:
        return self.db.one("SELECT COUNT(*) FROM records") or 0

    def cpu_delta(self, before: dict, after: dict, seconds: float) -> dict:
        """CPU seconds each role used between two usage samples, and as cores (cpu_s / seconds)."""
        out = {}
        for role, a in after.items():
            b = before.get(role)
            if a and b:
                d = a["cpu_s"] - b["cpu_s"]
                out[role] = {"cpu_s": round(d, 2), "cores": round(d / seconds, 3) if seconds > 0 else None}
        return out


def by_role(cpu: dict) -> dict:
    """Per-process figures summed per role (routers, collector, emulators)."""
    out: dict = {}
    for role, d in cpu.items():
        group = role if role in ("collector", "postgresql") else role.split("-")[0] + "s"
        g = out.setdefault(group, {"cpu_s": 0.0, "cores": 0.0})
        g["cpu_s"] = round(g["cpu_s"] + d["cpu_s"], 2)
        g["cores"] = round(g["cores"] + (d["cores"] or 0.0), 3)
    return out


def run(args, tmp: Path, db_url: str, pg: PgServer | None = None) -> dict:
    f = Fleet(args, tmp, db_url)
    f.pg = pg
    T = args.phase_timeout_s
    res: dict = {"vehicles": args.vehicles, "burst": args.burst, "hours": args.hours, "day_alarms": args.day_alarms,
                 "db_kind": f.db.kind, "started_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                 "machine": machine(), "load_average_start": load_average(), "phases": {}}
    res["snapshot_interval_s"], res["page_size"] = f.snap_s, f.page
    res["publish_interval_s"] = args.publish_interval_s
    phases = res["phases"]
    try:
        res.update(f.start())
        f.watch(args.max_collector_rss_mb)
        # -- connect ----------------------------------------------------------------------------------
        t0 = time.monotonic()
        got = call_all(f.emus, "connect", T + 60, timeout_s=T)
        failed = sum(g["failed"] for g in got)
        if failed:
            raise PhaseError(f"{failed} vehicles could not reach their router")
        if _wait(f.db.exists, 60) is None:
            raise PhaseError(f"the collector did not create its database (log {f.collector.log})")
        phases["connect"] = {"s": round(time.monotonic() - t0, 2)}
        time.sleep(2.0)  # the collector's subscriber declaration reaches every router
        # -- 1 steady -----------------------------------------------------------------------------------
        call_all(f.emus, "ticks", T, on=True, refresh_every=args.refresh_every, period_s=args.publish_interval_s)
        time.sleep(min(args.warmup_s, args.live_s))  # first-heard catch-ups of every vehicle
        s0, u0, m0 = f.status(), f.usage(), time.monotonic()
        time.sleep(max(0.0, args.live_s - args.warmup_s))
        s1, u1, m1 = f.status(), f.usage(), time.monotonic()
        st = {"s": round(m1 - m0, 1), "offered_msgs_per_s": round((s1["published"] - s0["published"]) / (m1 - m0), 1),
              "ticker_overruns": s1["overruns"] - s0["overruns"], "cpu": f.cpu_delta(u0, u1, m1 - m0)}
        st["cpu_by_role"] = by_role(st["cpu"])
        pair = f.tail.between(m0, m1 + 2.5)
        if pair:
            a, b = pair
            dt = b["t_s"] - a["t_s"]
            rows = lambda d: d.get("estimate_rows", 0) + d.get("health_rows", 0) + d.get("records_new", 0)  # noqa: E731
            st["decoded_msgs_per_s"] = round((b.get("messages", 0) - a.get("messages", 0)) / dt, 1)
            st["rows_per_s"] = round((rows(b) - rows(a)) / dt, 1)
            st["backlog_start"], st["backlog_end"] = a.get("backlog"), b.get("backlog")
            st["backlog_max"] = f.tail.max_backlog(m0, m1 + 2.5)
            st["backlog_growth_per_s"] = round(((b.get("backlog") or 0) - (a.get("backlog") or 0)) / dt, 1)
            col = st["cpu"].get(f.collector.role)  # the first collector's (each decodes every message)
            if col and st["decoded_msgs_per_s"]:
                st["collector_cpu_us_per_msg"] = round(1e6 * col["cores"] / st["decoded_msgs_per_s"], 1)
        phases["steady"] = st
        # -- 2 burst ----------------------------------------------------------------------------------------
        watch = AlarmWatch(f.db, time.time() - 1.0).start()
        u0, m0 = f.usage(), time.monotonic()
        got = call_all(f.emus, "burst", T, n=args.burst)
        n_burst = sum(g["alarms"] for g in got)
        raise_spread = max(g["t_last"] for g in got) - min(g["t_first"] for g in got)
        keys_burst = None
        ok = _wait(lambda: len(watch.seen) >= n_burst, T, 0.2)
        m1 = time.monotonic()
        watch.close()
        phases["burst"] = {"alarms": n_burst, "raise_spread_s": round(raise_spread, 2),
                           "all_stored_s": None if ok is None else round(m1 - m0, 2),
                           **watch.latencies(keys_burst), "cpu": f.cpu_delta(u0, f.usage(), m1 - m0)}
        res["burst_alarms"] = n_burst
        res["burst_stored_s"] = phases["burst"]["all_stored_s"]
        if ok is None:
            raise PhaseError(f"burst: {len(watch.seen)} of {n_burst} alarms stored after {T:.0f} s")
        # -- 3 router outage --------------------------------------------------------------------------------
        if args.router_outage_s > 0:
            r0 = f.routers[0]
            on_r0 = sum(1 for v in f.names if f.placement[v] == 0)
            r0.stop(signal.SIGKILL)
            t_kill = time.monotonic()
            got = call_all(f.emus, "burst", T, n=args.outage_alarms)
            time.sleep(max(0.0, args.router_outage_s - (time.monotonic() - t_kill)))
            r0.restart()
            t_back = time.monotonic()
            want = sum(v[0] for v in f.status()["vehicles"].values())
            ok = _wait(lambda: f.stored_total() >= want, T, 0.5)
            phases["router_outage"] = {"router": r0.role, "vehicles_on_it": on_r0, "down_s": round(t_back - t_kill, 1),
                                       "alarms_raised_while_down": sum(g["alarms"] for g in got),
                                       "all_stored_after_restart_s": None if ok is None else round(ok, 2),
                                       "vehicles_linked_after": f.status()["linked"]}
            if ok is None:
                raise PhaseError(f"router outage: {f.stored_total()} of {want} records stored {T:.0f} s after "
                                 "the router came back")
        # -- 3b collector outage: one of several collectors SIGKILLed, its leases handed over -----------------
        if args.collector_kill_s > 0 and len(f.collectors) > 1:
            phases["collector_outage"] = collector_outage(f, args)
        # -- 4 catch-up -----------------------------------------------------------------------------------
        k = args.vehicles if args.catchup_vehicles is None else min(args.catchup_vehicles, args.vehicles)
        if k > 0 and args.hours > 0:
            # spread over the emulators (and so over the routers): every (n/k)-th vehicle
            step = args.vehicles / k
            away = [f.names[int(i * step)] for i in range(k)]
            away_set = set(away)
            per = [{"names": [n for n in e_names if n in away_set]} for e_names in _split(f.names, f.emus)]
            got = call_all(f.emus, "offline", T * 2, per=per, hours=args.hours, snapshot_interval_s=f.snap_s,
                           alarms=args.day_alarms)
            day_records, day_bytes = sum(g["records"] for g in got), sum(g["bytes"] for g in got)
            if args.quiet_catchup:
                call_all(f.emus, "ticks", T, on=False)
            time.sleep(args.stale_s + 1.0)  # longer than the collector's stale_s: heard again = catch up
            want = sum(v[0] for v in f.status()["vehicles"].values())
            u0, m0 = f.usage(), time.monotonic()
            for e, p in zip(f.emus, per):
                e.send("connect", names=p["names"], timeout_s=T)
            for e in f.emus:
                e.reply(T + 60)
            T_cu = args.catchup_timeout_s or T
            ok = _wait(lambda: f.stored_total() >= want, T_cu, 1.0)
            m1 = time.monotonic()
            cu = {"vehicles": k, "records": day_records, "mb": round(day_bytes / 1e6, 1),
                  "outbox_fill_s": round(max(g["s"] for g in got), 1), "s": None if ok is None else round(m1 - m0, 2),
                  "cpu": f.cpu_delta(u0, f.usage(), m1 - m0)}
            cu["cpu_by_role"] = by_role(cu["cpu"])
            stored_now = f.stored_total()
            done = day_records - max(0, want - stored_now)
            cu["records_per_s"] = round(done / (m1 - m0), 1)
            cu["mb_per_s"] = round(day_bytes / 1e6 * done / max(day_records, 1) / (m1 - m0), 2)
            cu["records_stored"] = done
            cu["live_during"] = not args.quiet_catchup
            col = cu["cpu_by_role"].get("collector") or cu["cpu_by_role"].get("collectors")  # all of them
            if col and done:
                cu["collector_cpu_ms_per_record"] = round(1e3 * col["cpu_s"] / done, 2)
                live = ((st.get("cpu_by_role") or {}).get("collector")
                        or (st.get("cpu_by_role") or {}).get("collectors") or {}).get("cores")
                if not args.quiet_catchup and live is not None:  # less what the live load costs
                    cu["collector_cpu_ms_per_record_net"] = round(1e3 * (col["cpu_s"] - live * (m1 - m0)) / done, 2)
            phases["catchup"] = cu
            res["day_records"], res["day_mb"] = day_records, cu["mb"]
            res["catchup_s"] = cu["s"]
            res["catchup_records_per_s"], res["catchup_mb_per_s"] = cu["records_per_s"], cu["mb_per_s"]
            if ok is None:  # the figures so far stand; the check below says what is missing
                res["error"] = f"catch-up: {stored_now} of {want} records stored after {T_cu:.0f} s"
                if f.collector_killed:
                    res["error"] += f"; {f.collector_killed}"
            if args.quiet_catchup:
                call_all(f.emus, "ticks", T, on=True, refresh_every=args.refresh_every, period_s=args.publish_interval_s)
        else:
            res["catchup_s"] = 0.0
        # -- acknowledgements, raw windows, verification ------------------------------------------------------
        short = bool(res.get("error"))  # a phase already gave up: check what is there, quickly
        acked = _wait(lambda: all(a >= n for n, a, _ in f.status()["vehicles"].values()), 5 if short else 60, 1.0)
        res["all_acked"] = acked is not None
        expected = {}
        for g in call_all(f.emus, "expected", T):
            expected.update(g["vehicles"])
        n_raw = sum(len(x["alarm_seqs"]) for x in expected.values())
        t_raw = time.monotonic()
        _wait(lambda: (f.db.one("SELECT COUNT(*) FROM raw_windows") or 0) >= n_raw, 5 if short else args.raw_wait_s, 1.0)
        res["raw_windows_expected"] = n_raw
        res["raw_wait_s"] = round(time.monotonic() - t_raw, 1)
        s_end = f.status()
        res["ticker_overruns"] = s_end["overruns"]
        res["outbox_queries_answered"] = s_end["queries"]
        res.update(verify(f.db, expected))
        res["db_mb"] = f.db.size_mb()
    except PhaseError as e:
        res["error"] = str(e) + (f"; {f.collector_killed}" if getattr(f, "collector_killed", None) else "")
    finally:
        res["usage"] = f.stop()
        res["usage_by_role"] = {}
        for role, u in res["usage"].items():
            if u:
                g = res["usage_by_role"].setdefault(role.split("-")[0], {"cpu_s": 0.0, "peak_rss_mb": 0.0, "n": 0})
                g["cpu_s"] = round(g["cpu_s"] + u["cpu_s"], 1)
                g["peak_rss_mb"] = max(g["peak_rss_mb"], u["peak_rss_mb"])
                g["n"] += 1
        for c in f.collectors:
            try:
                res[c.role] = json.loads((tmp / f"{c.role}.json").read_text())
            except (OSError, ValueError):
                pass
        res["load_average_end"] = load_average()
    return res


def collector_outage(f: Fleet, args) -> dict:
    """SIGKILL the collector holding the most vehicle leases; every vehicle raises ``--outage-alarms`` alarms while it is down
    (the others store them live); measured: the hand-over, i.e. the time from the kill until every
    vehicle whose lease it held is leased by a surviving collector (read from ``vehicle_leases``
    every 0.25 s); then it is started again (a new collector id, as a restarted process gets by
    default) after at least ``--collector-kill-s``, and every outbox record must be stored."""
    T = args.phase_timeout_s
    now = time.time()
    counts = dict(f.db.query("SELECT collector, COUNT(*) FROM vehicle_leases WHERE expires_utc>=? GROUP BY collector",
                             (now,)))
    ids = [c.argv[c.argv.index("--collector-id") + 1] for c in f.collectors]
    k = max(range(len(ids)), key=lambda i: (counts.get(ids[i], 0), i))  # the one holding most leases
    victim, vid = f.collectors[k], ids[k]
    held = [v for (v,) in f.db.query("SELECT vehicle FROM vehicle_leases WHERE collector=? AND expires_utc>=?",
                                     (vid, now))]
    victim.stop(signal.SIGKILL)
    t_kill = time.monotonic()
    got = call_all(f.emus, "burst", T, n=args.outage_alarms)
    held_set = set(held)

    def handed_over() -> bool:
        rows = f.db.query("SELECT vehicle, collector, expires_utc FROM vehicle_leases WHERE collector<>?", (vid,))
        t = time.time()
        return held_set <= {v for v, c, e in rows if e >= t}

    ho = _wait(handed_over, max(T, 3 * args.lease_s + 30), 0.25) if held else 0.0
    t_handed = time.monotonic()
    time.sleep(max(0.0, args.collector_kill_s - (t_handed - t_kill)))
    new_id = f"{vid}-restarted"
    victim.restart(f.collector_argv(k, victim.role, new_id))
    down_s = time.monotonic() - t_kill
    want = sum(v[0] for v in f.status()["vehicles"].values())
    ok = _wait(lambda: f.stored_total() >= want, T, 0.5)
    leases = dict(f.db.query("SELECT collector, COUNT(*) FROM vehicle_leases GROUP BY collector"))
    out = {"collector": victim.role, "collector_id": vid, "leases_held_at_kill": len(held),
           "handover_s": None if ho is None else round(ho, 2), "lease_s": args.lease_s,
           "down_s": round(down_s, 1), "restarted_as": new_id,
           "alarms_raised_while_down": sum(g["alarms"] for g in got),
           "all_stored_after_restart_s": None if ok is None else round(ok, 2), "leases_after": leases}
    if ho is None:
        raise PhaseError(f"collector outage: {victim.role}'s {len(held)} leases not all handed over")
    if ok is None:
        raise PhaseError(f"collector outage: {f.stored_total()} of {want} records stored {T:.0f} s after "
                         f"{victim.role} came back")
    return out


def _split(names: list[str], emus: list) -> list[list[str]]:
    """The vehicle names of each emulator (contiguous slices, as started)."""
    out, i = [], 0
    for e in emus:
        n = int(e.argv[e.argv.index("--count") + 1])
        out.append(names[i:i + n])
        i += n
    return out


def verify(db: FleetDB, expected: dict) -> dict:
    """Every vehicle's records are seq 1..N exactly once and its alarm events exactly its alarms."""
    rec = {v: (n, lo, hi, d) for v, n, lo, hi, d in
           db.query("SELECT vehicle, COUNT(*), MIN(seq), MAX(seq), COUNT(DISTINCT seq) FROM records GROUP BY vehicle")}
    events: dict[str, list[int]] = {}
    for v, seq in db.query("SELECT vehicle, seq FROM alarm_events"):
        events.setdefault(v, []).append(int(seq))
    missing = unexpected = dup = 0
    bad = []
    for v, x in expected.items():
        n = x["records"]
        got = rec.get(v, (0, None, None, 0))
        if got != (n, 1 if n else None, n if n else None, n):
            bad.append(v)
            missing += max(0, n - got[3])
            unexpected += max(0, got[0] - n)
        ev = events.get(v, [])
        dup += len(ev) - len(set(ev))
        missing += len(set(x["alarm_seqs"]) - set(ev))
        unexpected += len(set(ev) - set(x["alarm_seqs"]))
    unexpected += sum(rec[v][0] for v in rec if v not in expected)
    out = {"records_expected": sum(x["records"] for x in expected.values()),
           "records_stored": db.one("SELECT COUNT(*) FROM records"),
           "alarm_events_expected": sum(len(x["alarm_seqs"]) for x in expected.values()),
           "alarm_events_stored": db.one("SELECT COUNT(*) FROM alarm_events"),
           "alarm_events_via": dict(db.query("SELECT via, COUNT(*) FROM alarm_events GROUP BY via")),
           "estimate_rows": db.one("SELECT COUNT(*) FROM estimates"),
           "raw_windows": db.one("SELECT COUNT(*) FROM raw_windows"),
           "health_rows": db.one("SELECT COUNT(*) FROM health"),
           "missing": missing, "unexpected": unexpected, "duplicates": dup,
           "vehicles_wrong": bad[:20]}
    return out


def _fmt(x, unit: str = "") -> str:
    return "null (not measured)" if x is None else f"{x:,}{unit}" if isinstance(x, int) else f"{x:,.4g}{unit}"


def results_table(res: dict, argv: list[str]) -> str:
    ph = res.get("phases", {})
    st, bu, cu, ro = ph.get("steady", {}), ph.get("burst", {}), ph.get("catchup", {}), ph.get("router_outage")
    lines = [f"Measured {res['started_utc']} on {res['machine']}, load average {res['load_average_start']} at the "
             f"start and {res['load_average_end']} at the end (1, 5, 15 min).", "",
             "    " + " ".join(["python tools/fleet_sim.py", *argv]), "",
             f"{res['vehicles']} vehicles in {res.get('vehicle_procs')} emulator processes on "
             f"{len(res.get('vehicle_routers', []))} router(s), live output every {res.get('publish_interval_s')} s; "
             f"{res.get('collectors', 1)} collector(s) on another "
             f"({res.get('routers')} routers in all); one Zenoh session "
             f"{'per emulator process' if res.get('sessions') == 'process' else 'per vehicle'}; "
             f"database: {res['db_kind']}. "
             f"Result: **{'every record stored exactly once' if res.get('ok') else 'NOT OK: ' + str(res.get('error') or 'see the counts')}**.",
             "", "| phase | figure | value |", "|---|---|---|"]
    row = lambda p, k, v: lines.append(f"| {p} | {k} | {v} |")  # noqa: E731
    row("steady", "live messages offered (vehicles' puts)", _fmt(st.get("offered_msgs_per_s"), " /s"))
    row("steady", "messages decoded by the collector", _fmt(st.get("decoded_msgs_per_s"), " /s"))
    row("steady", "rows written (estimates thinned to 1 per 10 s per module, health)", _fmt(st.get("rows_per_s"), " /s"))
    row("steady", "collector backlog (queued writes) start / end / max",
        f"{st.get('backlog_start')} / {st.get('backlog_end')} / {st.get('backlog_max')}")
    row("steady", "collector backlog growth", _fmt(st.get("backlog_growth_per_s"), " items/s"))
    row("steady", "collector CPU per decoded message", _fmt(st.get("collector_cpu_us_per_msg"), " µs"))
    for role, c in (st.get("cpu_by_role") or {}).items():
        row("steady", f"CPU of the {role}", _fmt(c["cores"], " cores"))
    row("burst", "alarms raised at once", _fmt(bu.get("alarms")))
    row("burst", "raise → row in the database p50 / p99 / max",
        f"{_fmt(bu.get('stored_p50_s'), ' s')} / {_fmt(bu.get('stored_p99_s'), ' s')} / {_fmt(bu.get('stored_max_s'), ' s')}")
    row("burst", "raise → received by the collector p50 / p99",
        f"{_fmt(bu.get('received_p50_s'), ' s')} / {_fmt(bu.get('received_p99_s'), ' s')}")
    row("burst", "all stored after", _fmt(bu.get("all_stored_s"), " s"))
    if ro:
        row("router outage", f"{ro['router']} killed, vehicles on it", _fmt(ro["vehicles_on_it"]))
        row("router outage", "alarms raised while it was down", _fmt(ro["alarms_raised_while_down"]))
        row("router outage", "every record stored after its restart", _fmt(ro["all_stored_after_restart_s"], " s"))
    co = ph.get("collector_outage")
    if co:
        row("collector outage", f"{co['collector']} SIGKILLed, vehicles it held leases of", _fmt(co["leases_held_at_kill"]))
        row("collector outage", f"lease hand-over to the other collector(s) (lease {co['lease_s']} s)",
            _fmt(co["handover_s"], " s"))
        row("collector outage", "alarms raised while it was down", _fmt(co["alarms_raised_while_down"]))
        row("collector outage", f"down for; every record stored after its restart",
            f"{co['down_s']} s; {_fmt(co['all_stored_after_restart_s'], ' s')}")
    if cu:
        row("catch-up", "vehicles back at once, records, MB",
            f"{cu['vehicles']}, {cu['records']:,}, {cu['mb']}")
        row("catch-up", "records stored", _fmt(cu.get("records_per_s"), " /s"))
        row("catch-up", "outbox JSON stored", _fmt(cu.get("mb_per_s"), " MB/s"))
        row("catch-up", "all stored after", _fmt(cu.get("s"), " s"))
        row("catch-up", "records stored in the phase (others publishing live: "
            f"{'yes' if cu.get('live_during') else 'no'})", _fmt(cu.get("records_stored")))
        row("catch-up", "collector CPU per record (all its work)", _fmt(cu.get("collector_cpu_ms_per_record"), " ms"))
        if cu.get("collector_cpu_ms_per_record_net") is not None:
            row("catch-up", "collector CPU per record, less the steady live load",
                _fmt(cu.get("collector_cpu_ms_per_record_net"), " ms"))
        for role, c in (cu.get("cpu_by_role") or {}).items():
            row("catch-up", f"CPU of the {role}", _fmt(c["cores"], " cores"))
    row("end", "raw windows fetched / expected",
        f"{_fmt(res.get('raw_windows'))} / {_fmt(res.get('raw_windows_expected'))} (waited {res.get('raw_wait_s')} s)")
    row("end", "records expected / stored / missing / duplicates",
        f"{_fmt(res.get('records_expected'))} / {_fmt(res.get('records_stored'))} / {_fmt(res.get('missing'))} / "
        f"{_fmt(res.get('duplicates'))}")
    row("end", "every vehicle acknowledged", res.get("all_acked"))
    row("end", "database size", _fmt(res.get("db_mb"), " MB"))
    for role, u in (res.get("usage_by_role") or {}).items():
        row("whole run", f"{role} ({u['n']} process{'es' if u['n'] > 1 else ''}): CPU, peak RSS (largest)",
            f"{u['cpu_s']:,.1f} s, {u['peak_rss_mb']:,.0f} MB")
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(HERE.parent / "config" / "locomon.yaml"))
    ap.add_argument("--vehicles", type=int, default=50)
    ap.add_argument("--vehicle-procs", type=int, default=1, help="emulator processes the vehicles are split over")
    ap.add_argument("--routers", type=int, default=1, help="Zenoh routers in the mesh (the collector on the last)")
    ap.add_argument("--live-s", type=float, default=20.0, help="length of the steady phase")
    ap.add_argument("--warmup-s", type=float, default=5.0, help="first seconds of the steady phase not measured")
    ap.add_argument("--publish-interval-s", type=float, default=1.0,
                    help="each vehicle's live estimates and health this often (the daemon's publish_interval_ms)")
    ap.add_argument("--refresh-every", type=int, default=10, help="redraw the estimate values every N ticks")
    ap.add_argument("--burst", type=int, default=10, help="alarms each vehicle raises at once")
    ap.add_argument("--router-outage-s", type=float, default=0.0, help="kill the first router this long (0: no outage)")
    ap.add_argument("--outage-alarms", type=int, default=3, help="alarms each vehicle raises while it is down")
    ap.add_argument("--catchup-vehicles", type=int, default=None, help="vehicles away and back at once (default all)")
    ap.add_argument("--quiet-catchup", action="store_true",
                    help="the vehicles that stay publish nothing during the catch-up (its own cost alone)")
    ap.add_argument("--hours", type=float, default=24.0, help="time out of reach")
    ap.add_argument("--snapshot-interval-s", type=float, default=None, help="default: the config's outbox setting")
    ap.add_argument("--day-alarms", type=int, default=100, help="alarms raised while out of reach")
    ap.add_argument("--page-size", type=int, default=None, help="outbox page size (default: the config's)")
    ap.add_argument("--db", help="the collector's --db, passed as given (a SQLite path or URL, or postgresql://...), "
                                 "or pgtemp: a throwaway PostgreSQL server of this run (tools/pgtemp.py); "
                                 "default: a SQLite file in a temporary directory")
    ap.add_argument("--poll-s", type=float, default=30.0, help="the collector's discovery period")
    ap.add_argument("--stale-s", type=float, default=None,
                    help="the collector's silence before a catch-up (default: 3 s or 1.5 publish intervals if longer; "
                         "shorter than the interval, every live message would start one)")
    ap.add_argument("--collectors", type=int, default=1,
                    help="collector processes sharing the database (several need PostgreSQL: --db pgtemp or a URL)")
    ap.add_argument("--collector-kill-s", type=float, default=0.0,
                    help="SIGKILL the collector holding most leases, start it again after at least this long (0: no kill)")
    ap.add_argument("--lease-s", type=float, default=30.0, help="the collectors' --lease-s")
    ap.add_argument("--sessions", choices=("process", "vehicle"), default="process",
                    help="emulated vehicles on one Zenoh session per emulator process (default) or one each")
    ap.add_argument("--collector-args", default="", help="more flags for depot collect (one string)")
    ap.add_argument("--phase-timeout-s", "--timeout-s", type=float, default=600.0, help="give up a phase after this long")
    ap.add_argument("--catchup-timeout-s", type=float, default=None, help="the catch-up's (default: --phase-timeout-s)")
    ap.add_argument("--max-collector-rss-mb", type=float, default=6000.0,
                    help="SIGKILL the collector past this RSS (it could not keep up; the run reports it)")
    ap.add_argument("--raw-wait-s", type=float, default=120.0, help="wait at most this long for the raw windows")
    ap.add_argument("--out", help="write the results JSON here")
    ap.add_argument("--results-page", help="write the figures into this page (between its fleet markers)")
    ap.add_argument("--results-block", default="fleet",
                    help="the page's markers: <!-- BLOCK:begin --> ... <!-- BLOCK:end --> (default fleet)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary directory")
    args = ap.parse_args(argv)
    for name in ("vehicles", "vehicle_procs", "routers"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be at least 1")
    if args.stale_s is None:
        args.stale_s = max(3.0, 1.5 * args.publish_interval_s)
    if args.collectors > 1 and not (args.db or "").startswith(("pgtemp", "postgres")):
        ap.error("--collectors 2 or more share one database: give --db pgtemp or a postgresql:// URL")
    tmp = Path(tempfile.mkdtemp(prefix="fleet_"))
    pg = None
    if args.db == "pgtemp":
        try:
            pg = PgServer()
        except (RuntimeError, ImportError, OSError) as e:
            print(f"error: --db pgtemp: {e}", file=sys.stderr)
            return 2
    db_url = pg.url if pg else (args.db or str(tmp / "depot.sqlite"))
    try:
        res = run(args, tmp, db_url, pg)
    finally:
        if pg is not None:
            pg.stop()
    res["workdir"] = str(tmp)
    res["argv"] = argv
    ok = (not res.get("error") and res.get("missing") == 0 and res.get("unexpected") == 0
          and res.get("duplicates") == 0 and res.get("burst_stored_s") is not None)
    res["ok"] = bool(ok)
    text = json.dumps(res, indent=1)
    print(text)
    if args.out:
        Path(args.out).write_text(text)
    if args.results_page:
        from _results import replace_between

        replace_between(Path(args.results_page), f"<!-- {args.results_block}:begin -->",
                        f"<!-- {args.results_block}:end -->", results_table(res, argv))
    if not args.keep and (not args.db or pg is not None) and ok:
        for p in tmp.iterdir():
            p.unlink()
        tmp.rmdir()
    return 0 if ok else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
