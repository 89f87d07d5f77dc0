"""What the fleet tool measures with: the depot database read from outside (SQLite file or
PostgreSQL URL), the collector's status lines, CPU seconds and peak RSS of processes (/proc), and
percentiles."""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import time
from pathlib import Path

CLOCK_TICKS = os.sysconf("SC_CLK_TCK")


def proc_usage(pid: int) -> dict | None:
    """``{"cpu_s", "rss_mb", "peak_rss_mb"}`` of a live process (user + system CPU seconds from
    /proc/PID/stat, VmRSS and VmHWM from /proc/PID/status); None once it has gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()
    cpu = (int(fields[11]) + int(fields[12])) / CLOCK_TICKS  # utime, stime (fields 14, 15 of stat(5))
    mem = {}
    for line in status.splitlines():
        k, _, v = line.partition(":")
        if k in ("VmRSS", "VmHWM"):
            mem[k] = int(v.split()[0]) / 1024
    return {"cpu_s": round(cpu, 2), "rss_mb": round(mem.get("VmRSS", 0.0), 1),
            "peak_rss_mb": round(mem.get("VmHWM", 0.0), 1)}


def percentile(values: list[float], q: float) -> float | None:
    """The ``q`` quantile (0..1) by linear interpolation between order statistics; None when empty."""
    if not values:
        return None
    xs = sorted(values)
    pos = q * (len(xs) - 1)
    lo = int(pos)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


def load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def machine() -> str:
    from _results import cpu_model  # tools/, beside this package

    return f"{cpu_model('unknown CPU')}, {os.cpu_count()} logical CPUs"


class FleetDB:
    """Read-only queries on the depot database the collector writes: a SQLite file (a path or
    ``sqlite:///ABSOLUTE/PATH``) or a PostgreSQL server (``postgresql://...``, needs psycopg).
    The tables and columns are the store's (records, alarm_events, raw_windows, estimates, ...)."""

    def __init__(self, url: str):
        self.url = str(url)
        if self.url.startswith(("postgresql://", "postgres://")):
            try:
                import psycopg
            except ImportError:
                raise SystemExit(f"--db {self.url}: reading a PostgreSQL depot needs psycopg "
                                 "(pip install 'psycopg[binary]')") from None
            self.kind, self._psycopg = "postgresql", psycopg
            self.path = None
        else:
            self.kind = "sqlite"
            self.path = Path(self.url[len("sqlite://"):] if self.url.startswith("sqlite:///") else self.url)

    def exists(self) -> bool:
        if self.kind == "sqlite":
            return self.path.exists() and bool(self.query("SELECT name FROM sqlite_master WHERE name='records'"))
        return bool(self.query("SELECT 1 FROM information_schema.tables WHERE table_name='records'"))

    def query(self, sql: str, args: tuple = ()) -> list[tuple]:
        """Rows of ``sql`` (``?`` placeholders); [] while the tables do not exist yet."""
        if self.kind == "sqlite":
            if not self.path.exists():
                return []
            con = sqlite3.connect(f"file:{self.path}?mode=ro", uri=True, timeout=30)
            try:
                return con.execute(sql, args).fetchall()
            except sqlite3.OperationalError:
                return []
            finally:
                con.close()
        try:
            with self._psycopg.connect(self.url, autocommit=True, connect_timeout=10) as con:
                return con.execute(sql.replace("?", "%s"), args).fetchall()
        except self._psycopg.errors.UndefinedTable:
            return []

    def one(self, sql: str, args: tuple = ()):
        rows = self.query(sql, args)
        return rows[0][0] if rows else None

    def size_mb(self) -> float | None:
        if self.kind == "sqlite":
            return round(sum(p.stat().st_size for p in self.path.parent.glob(self.path.name + "*")) / 1e6, 1)
        got = self.one("SELECT pg_database_size(current_database())")
        return None if got is None else round(got / 1e6, 1)


class AlarmWatch:
    """Polls ``alarm_events`` every ``period_s`` on a thread and notes when each row
    (vehicle, seq) was first seen in the database: the end of the end-to-end alarm latency
    (``seen - utc``, ``utc`` being the vehicle's raise time; resolution: the period plus the query).

    Rows commit in about the order the collector received them (one writer draining a FIFO), so
    each poll asks only for rows received from a few seconds before the newest one seen."""

    def __init__(self, db: FleetDB, since_utc: float, period_s: float = 0.2, slack_s: float = 5.0):
        self.db = db
        self.period_s = period_s
        self.slack_s = slack_s
        self.since = since_utc
        self.seen: dict[tuple[str, int], tuple[float, float, float]] = {}  # -> (seen, utc, received)
        self.polls = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="alarm-watch", daemon=True)

    def start(self):
        self._t.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            rows = self.db.query("SELECT vehicle, seq, utc, received_utc FROM alarm_events WHERE received_utc >= ?",
                                 (self.since,))
            now = time.time()
            newest = self.since
            for v, seq, utc, rec in rows:
                self.seen.setdefault((v, int(seq)), (now, float(utc), float(rec)))
                newest = max(newest, float(rec))
            self.since = max(self.since, newest - self.slack_s)
            self.polls += 1
            self._stop.wait(self.period_s)

    def close(self):
        self._stop.set()
        self._t.join(30)

    def latencies(self, keys=None) -> dict:
        items = [v for k, v in self.seen.items() if keys is None or k in keys]
        stored = [s - u for s, u, _ in items]
        recv = [r - u for _, u, r in items]
        r3 = (lambda x: None if x is None else round(x, 3))
        return {"alarms_seen": len(items),
                "stored_p50_s": r3(percentile(stored, 0.5)), "stored_p99_s": r3(percentile(stored, 0.99)),
                "stored_max_s": r3(max(stored) if stored else None),
                "received_p50_s": r3(percentile(recv, 0.5)), "received_p99_s": r3(percentile(recv, 0.99)),
                "poll_period_s": self.period_s}


class StatusTail:
    """Follows the collector's log and keeps its JSON status lines (``{"t_s": ..., counters}``)
    with the monotonic time each was read."""

    def __init__(self, log: Path, period_s: float = 0.5):
        self.log = Path(log)
        self.period_s = period_s
        self.lines: list[tuple[float, dict]] = []
        self._pos = 0
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="status-tail", daemon=True)

    def start(self):
        self._t.start()
        return self

    def _read(self):
        try:
            with open(self.log, "rb") as f:
                f.seek(self._pos)
                data = f.read()
        except OSError:
            return
        cut = data.rfind(b"\n") + 1
        self._pos += cut
        now = time.monotonic()
        for line in data[:cut].splitlines():
            if line.startswith(b'{"t_s"'):
                try:
                    self.lines.append((now, json.loads(line)))
                except ValueError:
                    pass

    def _run(self):
        while not self._stop.wait(self.period_s):
            self._read()

    def close(self):
        self._stop.set()
        self._t.join(10)
        self._read()

    def between(self, t0: float, t1: float) -> tuple[dict, dict] | None:
        """The first and last status lines read within [t0, t1] (monotonic), if two."""
        got = [d for t, d in self.lines if t0 <= t <= t1]
        return (got[0], got[-1]) if len(got) >= 2 else None

    def max_backlog(self, t0: float, t1: float) -> int | None:
        got = [d.get("backlog", 0) for t, d in self.lines if t0 <= t <= t1]
        return max(got) if got else None
