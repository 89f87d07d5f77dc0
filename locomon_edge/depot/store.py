"""The depot's store: every vehicle's estimates, alarm events, raw windows and health.

:class:`DepotStore` is what the collector needs of a store; two implement it, chosen by a URL
(:func:`open_store`, :func:`parse_db`): :class:`Store`, SQLite (WAL; a plain path or
``sqlite:///ABSOLUTE/PATH``; the default, embedded), and
:class:`~locomon_edge.depot.pgstore.PostgresStore` (``postgresql://...``, the ``[postgresql]``
extra, imported only then). Both run the ops below (:class:`QueuedStore`), PostgreSQL with its
statements translated; readers (:func:`open_reader`, :class:`DepotReader`) serve the report and
the close command from either.

Exactly once: every outbox record of a vehicle (alarm events and estimate snapshots) is a row of
``records`` with primary key ``(vehicle, epoch, seq)`` — the vehicle computer's state epoch and its
outbox sequence number, both of which the daemon puts into the live alarm payload too — and is
expanded into ``alarm_events`` (UNIQUE ``(vehicle, epoch, seq)``) or ``estimates`` only when that
insert was new. A live alarm event and the same event fetched again from the outbox after a
reconnect are therefore stored once. Sequence numbers and alarm ids start again in a new epoch (a
vehicle computer whose state was lost): rows of different epochs are never merged (``alarms`` is
keyed by ``(vehicle, epoch, alarm_id)``), and ``epochs`` lists every epoch of a vehicle with when it
was first heard (the report's "vehicle computer state reset" events). Schema-1 payloads have no
epoch and are stored under epoch ``""``.

``epochs.outbox_next`` is the catch-up watermark of one (vehicle, epoch): every record below it has
been fetched from the vehicle's outbox (pages are contiguous; the page's ``next``), written in the
same transaction as the page's records, so a crash never skips a record. Live events above the
watermark do not move it.

A database written before epochs (``PRAGMA user_version`` 0) is migrated when opened for writing:
its rows become epoch ``""`` (:func:`migrate`).

Time: ``utc`` columns are Unix seconds of the best clock known for the row: the vehicle's UTC when
it looks like one (> 2001), else the outbox record's creation time, else the depot's receive time.

One writer thread owns the connection; callers :meth:`submit` work (or call the typed methods of
:class:`DepotStore`) and :meth:`flush` to wait. Readers (report, tests) open their own connection.
"""

from __future__ import annotations

import json
import logging
import queue
import sqlite3
import threading
import time
from pathlib import Path
from typing import Callable, Protocol

from .. import protocol

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2  # PRAGMA user_version: 2 = keyed by (vehicle, epoch, ...)
_TABLES_V1 = ("records", "alarm_events", "alarms", "raw_windows", "closes")  # those keyed by epoch from 2 on
SCHEMA = """
CREATE TABLE IF NOT EXISTS vehicles (
    vehicle TEXT PRIMARY KEY, first_seen_utc REAL, last_seen_utc REAL, software_version TEXT,
    config_hash TEXT, schema INTEGER, outbox_next INTEGER NOT NULL DEFAULT 0, catchups INTEGER NOT NULL DEFAULT 0,
    last_catchup_utc REAL, last_health TEXT, active_alarms TEXT, epoch TEXT);
CREATE TABLE IF NOT EXISTS epochs (
    vehicle TEXT NOT NULL, epoch TEXT NOT NULL, first_seen_utc REAL, last_seen_utc REAL,
    outbox_next INTEGER NOT NULL DEFAULT 0, catchups INTEGER NOT NULL DEFAULT 0, last_catchup_utc REAL,
    reason TEXT, PRIMARY KEY (vehicle, epoch));
CREATE TABLE IF NOT EXISTS records (
    vehicle TEXT NOT NULL, epoch TEXT NOT NULL, seq INTEGER NOT NULL, kind TEXT NOT NULL, key TEXT, created_utc REAL,
    sample_index INTEGER, received_utc REAL NOT NULL, via TEXT NOT NULL, PRIMARY KEY (vehicle, epoch, seq));
CREATE TABLE IF NOT EXISTS alarm_events (
    vehicle TEXT NOT NULL, epoch TEXT NOT NULL, seq INTEGER NOT NULL, alarm_id TEXT, event TEXT,
    alarm_sequence INTEGER, kind TEXT, severity TEXT, condition TEXT, state TEXT, bogie TEXT, components TEXT,
    advice TEXT, estimate REAL, reference REAL, ratio REAL, sample_index INTEGER, utc REAL, position TEXT,
    received_utc REAL NOT NULL, via TEXT NOT NULL, payload TEXT NOT NULL, UNIQUE (vehicle, epoch, seq));
CREATE INDEX IF NOT EXISTS alarm_events_alarm ON alarm_events (vehicle, epoch, alarm_id);
CREATE TABLE IF NOT EXISTS alarms (
    vehicle TEXT NOT NULL, epoch TEXT NOT NULL, alarm_id TEXT NOT NULL, state TEXT, severity TEXT, kind TEXT,
    bogie TEXT, components TEXT, condition TEXT, advice TEXT, last_seq INTEGER, first_utc REAL, last_utc REAL,
    payload TEXT, PRIMARY KEY (vehicle, epoch, alarm_id));
CREATE TABLE IF NOT EXISTS estimates (
    vehicle TEXT NOT NULL, bogie TEXT, module TEXT, name TEXT, quantity TEXT, utc REAL,
    sample_index INTEGER, estimate REAL, std REAL, reference REAL, ratio REAL, settled INTEGER,
    identifiable INTEGER, frozen INTEGER, unit TEXT, elements TEXT, source TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS estimates_series ON estimates (vehicle, bogie, module, name, utc);
CREATE TABLE IF NOT EXISTS estimates_latest (
    vehicle TEXT NOT NULL, bogie TEXT NOT NULL, module TEXT NOT NULL, name TEXT NOT NULL, utc REAL,
    sample_index INTEGER, estimate REAL, std REAL, reference REAL, ratio REAL, settled INTEGER,
    identifiable INTEGER, frozen INTEGER, PRIMARY KEY (vehicle, bogie, module, name));
CREATE TABLE IF NOT EXISTS health (
    vehicle TEXT NOT NULL, utc REAL, received_utc REAL, uptime_s REAL, frame_rate_hz REAL, cpu_pct REAL,
    processing_errors INTEGER, outbox_depth INTEGER, sensors TEXT, payload TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS health_vehicle ON health (vehicle, utc);
CREATE TABLE IF NOT EXISTS raw_windows (
    vehicle TEXT NOT NULL, epoch TEXT NOT NULL, alarm_seq INTEGER NOT NULL, meta TEXT NOT NULL, data BLOB NOT NULL,
    received_utc REAL NOT NULL, PRIMARY KEY (vehicle, epoch, alarm_seq));
CREATE TABLE IF NOT EXISTS closes (
    vehicle TEXT NOT NULL, epoch TEXT NOT NULL, alarm_id TEXT NOT NULL, action TEXT NOT NULL, note TEXT,
    requested_utc REAL, sent_count INTEGER NOT NULL DEFAULT 0, last_sent_utc REAL, confirmed_seq INTEGER,
    PRIMARY KEY (vehicle, epoch, alarm_id));
"""

EPOCH_2001 = 978307200.0


def connect(path: str | Path, readonly: bool = False) -> sqlite3.Connection:
    if readonly:
        con = sqlite3.connect(f"file:{Path(path)}?mode=ro", uri=True, timeout=30.0)
    else:
        con = sqlite3.connect(str(path), timeout=30.0, isolation_level=None, check_same_thread=False)
        con.execute("PRAGMA journal_mode=WAL")
        con.execute("PRAGMA synchronous=NORMAL")  # WAL + NORMAL: durable up to the last checkpoint
        migrate(con)
        con.executescript(SCHEMA)
        con.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
    con.row_factory = sqlite3.Row
    return con


def _columns(con: sqlite3.Connection, table: str) -> list[str]:
    return [r[1] for r in con.execute(f"PRAGMA table_info({table})")]


def migrate(con: sqlite3.Connection) -> bool:
    """Bring a database written before epochs to schema 2 in one transaction: the tables keyed by
    vehicle get an ``epoch`` column (``""`` for every old row) in their keys, and each vehicle's
    watermark becomes that of its epoch ``""``. True if it migrated."""
    if not _columns(con, "records") or "epoch" in _columns(con, "records"):
        return False  # a new database, or one of schema 2
    log.warning("migrating depot database to schema %d: existing rows become epoch \"\"", SCHEMA_VERSION)
    con.execute("BEGIN IMMEDIATE")
    try:
        old = {t: _columns(con, t) for t in _TABLES_V1 if _columns(con, t)}
        for t in old:
            con.execute(f"ALTER TABLE {t} RENAME TO {t}_v1")
        for idx in ("alarm_events_alarm",):
            con.execute(f"DROP INDEX IF EXISTS {idx}")
        if "epoch" not in _columns(con, "vehicles"):
            con.execute("ALTER TABLE vehicles ADD COLUMN epoch TEXT")
        for stmt in SCHEMA.split(";"):  # one by one: executescript would commit half-way
            if stmt.strip():
                con.execute(stmt)
        for t, cols in old.items():
            names = ", ".join(cols)
            con.execute(f"INSERT INTO {t} (epoch, {names}) SELECT '', {names} FROM {t}_v1")
            con.execute(f"DROP TABLE {t}_v1")
        con.execute("INSERT OR IGNORE INTO epochs (vehicle, epoch, first_seen_utc, last_seen_utc, outbox_next, "
                    "catchups, last_catchup_utc) SELECT vehicle, '', first_seen_utc, last_seen_utc, outbox_next, "
                    "catchups, last_catchup_utc FROM vehicles")
        con.execute("UPDATE vehicles SET epoch='' WHERE epoch IS NULL")
        con.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
        con.execute("COMMIT")
    except BaseException:
        con.execute("ROLLBACK")
        raise
    return True


def best_utc(*candidates) -> float | None:
    """The first candidate that is a plausible Unix time (seconds after 2001)."""
    for c in candidates:
        try:
            v = float(c)
        except (TypeError, ValueError):
            continue
        if v > EPOCH_2001:
            return v
    return None


def _j(v) -> str | None:
    return None if v is None else json.dumps(v, separators=(",", ":"), default=str)


def _f(v):
    try:
        return None if v is None else float(v)
    except (TypeError, ValueError):
        return None


class DepotStore(Protocol):
    """What the collector and the ``close`` command need of a depot store (SQLite or PostgreSQL).

    Writes are queued to one writer thread and applied in transactions; every op below is atomic:

    * :meth:`live_alarm` and :meth:`outbox_page` insert each outbox record once, keyed by
      ``(vehicle, epoch, seq)`` (a duplicate is counted in ``counts["records_dup"]`` and changes
      nothing), and expand a new one into its alarm event or estimate rows;
    * :meth:`outbox_page` moves the epoch's catch-up watermark to the page's ``next`` in the same
      transaction as the page's records (a crash never skips a record);
    * ``on_new_alarm(vehicle, epoch, seq, body)`` runs after a newly stored alarm event committed.

    Reads (:meth:`watermarks`, :meth:`current_epochs`, :meth:`unconfirmed_closes`,
    :meth:`epoch_of_alarm`) see what the writer committed.
    """

    url: str
    counts: dict[str, int]
    on_new_alarm: Callable[[str, str, int, dict], None] | None

    @property
    def backlog(self) -> int: ...
    def submit(self, op: str, *args) -> None: ...
    def flush(self, timeout: float = 60.0) -> bool: ...
    def close(self, timeout: float = 60.0) -> None: ...
    def live_alarm(self, payload: dict, received_utc: float) -> None: ...
    def outbox_page(self, vehicle: str, page: dict, received_utc: float) -> None: ...
    def catchup_done(self, vehicle: str, received_utc: float, epoch: str | None = None) -> None: ...
    def estimates(self, payload: dict, received_utc: float) -> None: ...
    def health(self, payload: dict, received_utc: float) -> None: ...
    def active(self, payload: dict, received_utc: float) -> None: ...
    def raw(self, vehicle: str, epoch: str, alarm_seq: int, meta: dict, data: bytes, received_utc: float) -> None: ...
    def close_request(self, vehicle: str, epoch: str, alarm_id: str, action: str, note: str, utc: float) -> None: ...
    def close_sent(self, vehicle: str, epoch: str, alarm_id: str, utc: float) -> None: ...
    def watermarks(self) -> dict[tuple[str, str], int]: ...
    def current_epochs(self) -> dict[str, str]: ...
    def unconfirmed_closes(self, vehicle: str, epoch: str) -> list[dict]: ...
    def epoch_of_alarm(self, vehicle: str, alarm_id: str) -> str | None: ...
    def hold_lease(self, vehicle: str, collector: str, ttl_s: float, now: float | None = None) -> bool: ...
    def renew_leases(self, collector: str, ttl_s: float, now: float | None = None) -> int: ...
    def release_leases(self, collector: str) -> int: ...
    def expired_leases(self, collector: str, now: float | None = None) -> list[str]: ...


class QueuedStore:
    """The single-writer machinery and the ops, shared by both stores; a subclass gives the
    connection (``self.con``, DB-API with ``?`` placeholders after :meth:`_sql`), its error classes
    and the few statements that differ. ``on_new_alarm(vehicle, epoch, seq, body)`` runs on the
    writer thread after a newly stored alarm event is committed (the collector fetches raw windows
    from it)."""

    url = ""
    db_errors: tuple[type[BaseException], ...] = (sqlite3.Error,)  # a failed transaction
    item_errors: tuple[type[BaseException], ...] = ()  # a malformed item the database itself refused

    def _init_queue(self, live_estimate_interval_s: float, health_interval_s: float, on_new_alarm, clock) -> None:
        self.live_estimate_interval_s = float(live_estimate_interval_s)
        self.health_interval_s = float(health_interval_s)
        self.on_new_alarm = on_new_alarm
        self.clock = clock
        self._q: queue.Queue = queue.Queue()
        self._last_live: dict[tuple, float] = {}
        self._last_health: dict[str, float] = {}
        self._epochs_known: set[tuple[str, str]] = set()  # (vehicle, epoch) with a row in epochs (writer thread)
        self.counts = {"records_new": 0, "records_dup": 0, "alarms_new": 0, "alarms_dup": 0, "snapshots_new": 0,
                       "estimate_rows": 0, "health_rows": 0, "raw_windows": 0, "bad": 0, "transactions": 0,
                       "epochs_new": 0}
        self._thread = threading.Thread(target=self._run, name="depot-writer", daemon=True)
        self._thread.start()

    # -- dialect hooks -------------------------------------------------------------------------
    def _sql(self, sql: str) -> str:
        return sql

    def _x(self, sql: str, params=()):
        return self.con.execute(self._sql(sql), params)

    def _xmany(self, sql: str, rows) -> None:
        self.con.executemany(self._sql(sql), rows)

    def _blob(self, data: bytes):
        return sqlite3.Binary(data)

    def _end_op(self) -> None:
        """An op's statements are all issued (PostgreSQL: its buffered estimate rows go in)."""

    def _before_rows(self, table: str, times) -> None:
        """Called before rows of a time-ordered table are inserted (PostgreSQL: their partitions)."""

    def _drop_pending(self) -> None:
        """An op failed: forget rows it buffered."""

    def _begin(self) -> None:
        """Open the writer's transaction (one per batch of queued ops)."""
        self._x("BEGIN")

    def _after_failure(self) -> None:
        """A transaction failed (rolled back): forget what it wrote."""
        self._epochs_known.clear()

    def _close_connection(self) -> None:
        self.con.close()

    # -- caller side ---------------------------------------------------------------------------
    def submit(self, op: str, *args) -> None:
        self._q.put((op, args))

    @property
    def backlog(self) -> int:
        return self._q.qsize()

    def flush(self, timeout: float = 60.0) -> bool:
        done = threading.Event()
        self._q.put(("_flush", (done,)))
        return done.wait(timeout)

    def close(self, timeout: float = 60.0) -> None:
        self.flush(timeout)
        self._q.put(("_stop", ()))
        self._thread.join(timeout)

    def live_alarm(self, payload: dict, received_utc: float) -> None:
        self.submit("live_alarm", payload, received_utc)

    def outbox_page(self, vehicle: str, page: dict, received_utc: float) -> None:
        self.submit("outbox_page", vehicle, page, received_utc)

    def catchup_done(self, vehicle: str, received_utc: float, epoch: str | None = None) -> None:
        self.submit("catchup_done", vehicle, received_utc, epoch)

    def estimates(self, payload: dict, received_utc: float) -> None:
        self.submit("estimates", payload, received_utc)

    def health(self, payload: dict, received_utc: float) -> None:
        self.submit("health", payload, received_utc)

    def active(self, payload: dict, received_utc: float) -> None:
        self.submit("active", payload, received_utc)

    def raw(self, vehicle: str, epoch: str, alarm_seq: int, meta: dict, data: bytes, received_utc: float) -> None:
        self.submit("raw", vehicle, epoch, alarm_seq, meta, data, received_utc)

    def close_request(self, vehicle: str, epoch: str, alarm_id: str, action: str, note: str, utc: float) -> None:
        self.submit("close_request", vehicle, epoch, alarm_id, action, note, utc)

    def close_sent(self, vehicle: str, epoch: str, alarm_id: str, utc: float) -> None:
        self.submit("close_sent", vehicle, epoch, alarm_id, utc)

    def reader(self) -> "DepotReader":
        raise NotImplementedError

    # leases: one collector per SQLite file, so it holds every vehicle (PostgreSQL: a table)
    def hold_lease(self, vehicle: str, collector: str, ttl_s: float, now: float | None = None) -> bool:
        return True

    def renew_leases(self, collector: str, ttl_s: float, now: float | None = None) -> int:
        return 0

    def release_leases(self, collector: str) -> int:
        return 0

    def expired_leases(self, collector: str, now: float | None = None) -> list[str]:
        return []

    def watermarks(self) -> dict[tuple[str, str], int]:
        """{(vehicle, epoch): outbox_next} (read on the caller's thread through its own connection)."""
        with self.reader() as r:
            return {(x["vehicle"], x["epoch"]): int(x["outbox_next"])
                    for x in r.rows("SELECT vehicle, epoch, outbox_next FROM epochs")}

    def current_epochs(self) -> dict[str, str]:
        """{vehicle: the epoch it was last heard in}."""
        with self.reader() as r:
            return {x["vehicle"]: x["epoch"] or "" for x in r.rows("SELECT vehicle, epoch FROM vehicles")}

    def unconfirmed_closes(self, vehicle: str, epoch: str) -> list[dict]:
        """The close requests of (vehicle, epoch) the vehicle has not confirmed by a ``closed`` event."""
        with self.reader() as r:
            return r.rows("SELECT alarm_id, action, note FROM closes WHERE vehicle=? AND epoch=? AND "
                          "confirmed_seq IS NULL", (vehicle, epoch))

    def epoch_of_alarm(self, vehicle: str, alarm_id: str) -> str | None:
        with self.reader() as r:
            return r.epoch_of_alarm(vehicle, alarm_id)

    # -- writer thread -------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            items = [self._q.get()]
            while len(items) < 2000:
                try:
                    items.append(self._q.get_nowait())
                except queue.Empty:
                    break
            waiters, stop, new_alarms = [], False, []
            try:
                self._begin()
                for op, args in items:
                    if op == "_flush":
                        waiters.append(args[0])
                    elif op == "_stop":
                        stop = True
                    else:
                        # one savepoint per item: a malformed item leaves no half-written rows
                        # (a record row without its alarm would hide the outbox copy for ever)
                        self._x("SAVEPOINT item")
                        mark = len(new_alarms)
                        try:
                            getattr(self, "_op_" + op)(*args, new_alarms=new_alarms)
                            self._end_op()
                            self._x("RELEASE item")
                        except (KeyError, TypeError, ValueError, AttributeError, *self.item_errors) as e:
                            self._drop_pending()
                            self._x("ROLLBACK TO item")
                            self._x("RELEASE item")
                            del new_alarms[mark:]
                            self._after_failure()
                            self.counts["bad"] += 1
                            log.warning("dropped malformed %s: %s: %s", op, type(e).__name__, e)
                self._x("COMMIT")
                self.counts["transactions"] += 1
            except self.db_errors as e:
                self._after_failure()  # rows inserted in the failed transaction are gone
                log.error("depot store write failed: %s", e)
                try:
                    self._x("ROLLBACK")
                except self.db_errors:
                    pass
                new_alarms = []
            if self.on_new_alarm is not None:
                for v, epoch, seq, body in new_alarms:
                    try:
                        self.on_new_alarm(v, epoch, seq, body)
                    except Exception:  # noqa: BLE001 - a callback must not kill the writer
                        log.exception("on_new_alarm failed")
            for w in waiters:
                w.set()
            if stop:
                self._close_connection()
                return

    def _seen(self, env: dict, received: float, current: bool = True) -> tuple[str, str]:
        """The vehicle and epoch of a payload, both recorded (a new epoch with when it was first
        heard; ``current``: the vehicle's epoch now, as a live payload and a page's own say)."""
        v = str(env["vehicle"])
        epoch = protocol.epoch_of(env)
        self._x(
            "INSERT INTO vehicles (vehicle, first_seen_utc, last_seen_utc, software_version, config_hash, schema, epoch) "
            "VALUES (?,?,?,?,?,?,?) ON CONFLICT(vehicle) DO UPDATE SET last_seen_utc=excluded.last_seen_utc, "
            "software_version=COALESCE(excluded.software_version, vehicles.software_version), "
            "config_hash=COALESCE(excluded.config_hash, vehicles.config_hash), "
            "schema=COALESCE(excluded.schema, vehicles.schema)"
            + (", epoch=excluded.epoch" if current else ""),
            (v, received, received, env.get("software_version"), env.get("config_hash"), env.get("schema"), epoch))
        self._epoch_seen(v, epoch, received)
        return v, epoch

    def _epoch_seen(self, v: str, epoch: str, received: float, touch: bool = False) -> None:
        """Record (vehicle, epoch) when first heard; ``touch``: its last-heard time too."""
        if (v, epoch) not in self._epochs_known:
            cur = self._x("INSERT OR IGNORE INTO epochs (vehicle, epoch, first_seen_utc, last_seen_utc) "
                                   "VALUES (?,?,?,?)", (v, epoch, received, received))
            self.counts["epochs_new"] += cur.rowcount
            self._epochs_known.add((v, epoch))  # a rolled-back transaction leaves no row: see _run
        elif touch:
            self._x("UPDATE epochs SET last_seen_utc=? WHERE vehicle=? AND epoch=?", (received, v, epoch))

    def _record(self, v: str, epoch: str, seq: int, kind: str, key: str | None, created, sample_index,
                received: float, via: str) -> bool:
        cur = self._x("INSERT OR IGNORE INTO records VALUES (?,?,?,?,?,?,?,?,?)",
                               (v, epoch, int(seq), kind, key, _f(created), sample_index, received, via))
        new = cur.rowcount == 1
        self.counts["records_new" if new else "records_dup"] += 1
        return new

    def _page_records(self, v: str, epoch: str, recs: list[dict], received: float) -> list[bool]:
        """Insert a page's records (exactly once each); whether each one was new."""
        return [self._record(v, epoch, int(r["seq"]), r["kind"], r.get("key"), r.get("created_utc"),
                             r.get("sample_index"), received, "outbox") for r in recs]

    def _alarm(self, v: str, epoch: str, seq: int, payload: dict, created, received: float, via: str,
               new_alarms: list) -> None:
        body = payload["event"]
        a = body["alarm"]
        last = a.get("last_seen") or {}
        utc = best_utc(last.get("utc"), payload.get("utc"), created, received)
        cur = self._x(
            "INSERT OR IGNORE INTO alarm_events VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (v, epoch, int(seq), a.get("id"), body.get("event"), body.get("sequence"), a.get("kind"), a.get("severity"),
             a.get("condition"), a.get("state"), a.get("bogie"), _j(a.get("components")), a.get("advice"),
             _f(a.get("estimate")), _f(a.get("reference")), _f(a.get("ratio")), last.get("sample_index"), utc,
             _j(last.get("position")), received, via, json.dumps(payload, separators=(",", ":"))))
        if cur.rowcount != 1:
            self.counts["alarms_dup"] += 1
            return
        self.counts["alarms_new"] += 1
        first = a.get("first_seen") or {}
        self._x(
            "INSERT INTO alarms VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?) ON CONFLICT(vehicle, epoch, alarm_id) DO UPDATE SET "
            "state=excluded.state, severity=excluded.severity, components=excluded.components, "
            "condition=excluded.condition, advice=excluded.advice, last_seq=excluded.last_seq, "
            "last_utc=excluded.last_utc, payload=excluded.payload WHERE excluded.last_seq > alarms.last_seq",
            (v, epoch, a.get("id"), a.get("state"), a.get("severity"), a.get("kind"), a.get("bogie"),
             _j(a.get("components")), a.get("condition"), a.get("advice"), int(seq), best_utc(first.get("utc"), utc),
             utc, _j(a)))
        if body.get("event") == "closed":
            self._x("UPDATE closes SET confirmed_seq=? WHERE vehicle=? AND epoch=? AND alarm_id=?",
                             (int(seq), v, epoch, a.get("id")))
        new_alarms.append((v, epoch, int(seq), body))

    def _estimate_rows(self, v: str, items, utc, source: str, bogie=None, module=None) -> None:
        rows = []
        for e in items:
            rows.append((v, e.get("bogie", bogie), e.get("module", module), e["name"], e.get("quantity"), utc,
                         e.get("sample_index"), _f(e.get("estimate")), _f(e.get("std")), _f(e.get("reference")),
                         _f(e.get("ratio")), int(bool(e.get("settled"))), int(bool(e.get("identifiable"))),
                         int(bool(e.get("frozen"))), e.get("unit"), _j(e.get("elements")), source))
        self._before_rows("estimates", [utc])
        self._xmany("INSERT INTO estimates VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?,?)", rows)
        self.counts["estimate_rows"] += len(rows)

    # ops (writer thread)
    def _op_live_alarm(self, payload: dict, received: float, new_alarms: list) -> None:
        v, epoch = self._seen(payload, received)
        seq = int(payload["seq"])
        if self._record(v, epoch, seq, "alarm", "alarms/events", None, payload.get("sample_index"), received, "live"):
            self._alarm(v, epoch, seq, payload, None, received, "live", new_alarms)

    def _op_outbox_page(self, vehicle: str, page: dict, received: float, new_alarms: list) -> None:
        """Store a page's records and move its epoch's watermark to the page's ``next`` (same
        transaction). The records are of the page's ``page_epoch`` (a schema-1 page: ``""``)."""
        self._seen({"vehicle": vehicle, **{k: page.get(k) for k in ("software_version", "config_hash", "schema",
                                                                     "epoch")}}, received)
        epoch = protocol.epoch_of({"epoch": page.get("page_epoch", page.get("epoch", ""))})
        self._epoch_seen(vehicle, epoch, received)
        recs = page["records"]
        for r, new in zip(recs, self._page_records(vehicle, epoch, recs, received)):
            seq, kind, payload = int(r["seq"]), r["kind"], r["payload"]
            if not new:
                continue
            if kind == "alarm":
                self._alarm(vehicle, epoch, seq, payload, r.get("created_utc"), received, "outbox", new_alarms)
            elif kind == "snapshot":
                self.counts["snapshots_new"] += 1
                utc = best_utc(payload.get("utc"), r.get("created_utc"), received)
                self._estimate_rows(vehicle, payload.get("estimates") or (), utc, "snapshot")
        self._x("UPDATE epochs SET outbox_next=MAX(outbox_next, ?), last_catchup_utc=? WHERE vehicle=? "
                         "AND epoch=?", (int(page["next"]), received, vehicle, epoch))
        self._x("UPDATE vehicles SET last_catchup_utc=? WHERE vehicle=?", (received, vehicle))

    def _op_catchup_done(self, vehicle: str, received: float, epoch: str | None = None, *, new_alarms: list) -> None:
        self._x("UPDATE vehicles SET catchups=catchups+1, last_catchup_utc=? WHERE vehicle=?", (received, vehicle))
        if epoch is not None:
            self._x("UPDATE epochs SET catchups=catchups+1, last_catchup_utc=? WHERE vehicle=? AND epoch=?",
                             (received, vehicle, epoch))

    def _op_epoch_reason(self, vehicle: str, epoch: str, reason: str, new_alarms: list) -> None:
        """Why the vehicle computer started ``epoch`` (its health says so)."""
        self._x("UPDATE epochs SET reason=? WHERE vehicle=? AND epoch=? AND reason IS NULL",
                         (reason, vehicle, epoch))

    def _op_estimates(self, payload: dict, received: float, new_alarms: list) -> None:
        v, _ = self._seen(payload, received)
        utc = best_utc(payload.get("utc"), received)
        items = payload.get("estimates") or ()
        bogie, module = payload.get("bogie"), payload.get("module")
        self._xmany(
            "INSERT OR REPLACE INTO estimates_latest VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
            [(v, e.get("bogie", bogie), e.get("module", module), e["name"], utc, e.get("sample_index"),
              _f(e.get("estimate")), _f(e.get("std")), _f(e.get("reference")), _f(e.get("ratio")),
              int(bool(e.get("settled"))), int(bool(e.get("identifiable"))), int(bool(e.get("frozen")))) for e in items])
        # thinned on the vehicle's clock (its sample clock in a replay), so a replay at any speed
        # keeps the same rows; a clock that went back (another recording) starts the thinning again
        k, t = (v, bogie, module), utc if utc is not None else received
        last = self._last_live.get(k)
        if last is None or not 0 <= t - last < self.live_estimate_interval_s:
            self._last_live[k] = t
            self._estimate_rows(v, items, utc, "live", bogie, module)

    def _op_health(self, payload: dict, received: float, new_alarms: list) -> None:
        v, epoch = self._seen(payload, received)
        self._epoch_seen(v, epoch, received, touch=True)
        reason = (payload.get("outbox") or {}).get("epoch_reason")
        if isinstance(reason, str) and reason:
            self._op_epoch_reason(v, epoch, reason, new_alarms)
        text = json.dumps(payload, separators=(",", ":"))
        self._x("UPDATE vehicles SET last_health=? WHERE vehicle=?", (text, v))
        if received - self._last_health.get(v, -1e18) < self.health_interval_s:
            return
        self._last_health[v] = received
        ob = payload.get("outbox") or {}
        utc = best_utc(payload.get("utc"), received)
        self._before_rows("health", [utc])
        self._x("INSERT INTO health VALUES (?,?,?,?,?,?,?,?,?,?)",
                         (v, utc, received, _f(payload.get("uptime_s")),
                          _f(payload.get("frame_rate_hz")), _f(payload.get("cpu_pct")),
                          payload.get("processing_errors"), ob.get("queue_depth"), _j(payload.get("sensors")), text))
        self.counts["health_rows"] += 1

    def _op_active(self, payload: dict, received: float, new_alarms: list) -> None:
        v, _ = self._seen(payload, received)
        self._x("UPDATE vehicles SET active_alarms=? WHERE vehicle=?", (_j(payload.get("alarms")), v))

    def _op_raw(self, vehicle: str, epoch: str, alarm_seq: int, meta: dict, data: bytes, received: float,
                new_alarms: list) -> None:
        self._before_rows("raw_windows", [received])
        cur = self._x("INSERT OR IGNORE INTO raw_windows VALUES (?,?,?,?,?,?)",
                               (vehicle, epoch, int(alarm_seq), json.dumps(meta), self._blob(data), received))
        self.counts["raw_windows"] += cur.rowcount

    def _op_close_request(self, vehicle: str, epoch: str, alarm_id: str, action: str, note: str, utc: float,
                          new_alarms: list) -> None:
        self._x("INSERT INTO closes (vehicle, epoch, alarm_id, action, note, requested_utc) VALUES (?,?,?,?,?,?) "
                         "ON CONFLICT(vehicle, epoch, alarm_id) DO UPDATE SET action=excluded.action, "
                         "note=excluded.note, requested_utc=excluded.requested_utc",
                         (vehicle, epoch, alarm_id, action, note, utc))

    def _op_close_sent(self, vehicle: str, epoch: str, alarm_id: str, utc: float, new_alarms: list) -> None:
        self._x("UPDATE closes SET sent_count=sent_count+1, last_sent_utc=? WHERE vehicle=? AND epoch=? "
                         "AND alarm_id=?", (utc, vehicle, epoch, alarm_id))



class Store(QueuedStore):
    """The SQLite store (WAL, the embedded default): one file, one writer thread."""

    dialect = "sqlite"

    def __init__(self, path: str | Path, live_estimate_interval_s: float = 10.0, health_interval_s: float = 10.0,
                 on_new_alarm=None, clock=time.time):
        self.path = Path(path)
        self.url = str(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.con = connect(self.path)
        self._init_queue(live_estimate_interval_s, health_interval_s, on_new_alarm, clock)

    def reader(self) -> "SQLiteReader":
        return SQLiteReader(self.path)


SQLiteStore = Store


class DepotReader:
    """Read access to a depot store for the report and the close command: ``rows(sql, params)``
    with ``?`` placeholders and SQL common to SQLite and PostgreSQL, rows as dicts. A context
    manager (closes its connection)."""

    dialect = "sqlite"
    insertion_order = "rowid"  # the column that orders rows of one table as they were inserted

    def rows(self, sql: str, params=()) -> list[dict]:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def has_column(self, table: str, column: str) -> bool:
        raise NotImplementedError

    def epoch_of_alarm(self, vehicle: str, alarm_id: str) -> str | None:
        """The epoch a close of ``alarm_id`` means: of the alarms of that id the vehicle has had,
        the one of its current epoch, else the one heard of last; else (an alarm the depot has not
        stored) the vehicle's current epoch; None if the depot knows nothing of the vehicle. Alarm
        ids repeat when a vehicle computer's state is lost, and only the current epoch's alarm can
        still be closed."""
        if not self.has_column("alarms", "epoch"):  # a database before epochs: everything is epoch ""
            return ""
        got = self.rows(
            "SELECT a.epoch AS epoch FROM alarms a LEFT JOIN vehicles v ON v.vehicle=a.vehicle WHERE a.vehicle=? AND "
            "a.alarm_id=? ORDER BY (a.epoch = COALESCE(v.epoch, '')) DESC, a.last_utc DESC LIMIT 1",
            (vehicle, alarm_id))
        if not got:
            got = self.rows("SELECT COALESCE(epoch, '') AS epoch FROM vehicles WHERE vehicle=?", (vehicle,))
        return None if not got else got[0]["epoch"]


class SQLiteReader(DepotReader):
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.con = connect(self.path, readonly=True)

    def rows(self, sql: str, params=()) -> list[dict]:
        return [dict(r) for r in self.con.execute(sql, params).fetchall()]

    def has_column(self, table: str, column: str) -> bool:
        return column in _columns(self.con, table)

    def close(self) -> None:
        self.con.close()


# -- selecting a store by URL -----------------------------------------------------------------
DB_HELP = ("the depot database: a SQLite file (a path, or sqlite:///ABSOLUTE/PATH) or a PostgreSQL server "
           "(postgresql://USER@HOST:PORT/DBNAME, or postgresql:///DBNAME?host=/SOCKET/DIR)")


def redact(url: str) -> str:
    """The URL without its password (for messages and logs)."""
    import re

    return re.sub(r"(://[^:/@]+):[^@/]*@", r"\1:***@", str(url))


def parse_db(db: str | Path) -> tuple[str, str]:
    """``(kind, target)``: ``("sqlite", path)`` for a plain path or ``sqlite:///path``,
    ``("postgresql", url)`` for ``postgresql://`` or ``postgres://``. Anything else with a
    ``scheme://`` is a :class:`LocomonError` naming the forms understood."""
    from ..errors import LocomonError

    text = str(db)
    if "://" not in text:
        if not text.strip():
            raise LocomonError(f"--db {text!r}: empty; {DB_HELP}")
        return "sqlite", text
    scheme, _, rest = text.partition("://")
    scheme = scheme.lower()
    if scheme == "sqlite":
        if not rest.startswith("/") or rest == "/":
            raise LocomonError(f"--db {text}: a SQLite URL is sqlite:///ABSOLUTE/PATH (three slashes and the "
                               "path); a relative path is given as a plain path")
        return "sqlite", rest
    if scheme in ("postgresql", "postgres"):
        return "postgresql", "postgresql://" + rest
    raise LocomonError(f"--db {redact(text)}: unknown database scheme {scheme!r}; {DB_HELP}")


def open_store(db: str | Path, **kw) -> DepotStore:
    """The store ``db`` names (:func:`parse_db`); ``kw`` as :class:`Store`'s. A PostgreSQL store
    needs the ``[postgresql]`` extra (psycopg); a missing one, a server that refuses or a schema it
    cannot migrate is a :class:`LocomonError`."""
    kind, target = parse_db(db)
    if kind == "sqlite":
        return Store(target, **kw)
    from .pgstore import PostgresStore

    return PostgresStore(target, **kw)


def open_reader(db: str | Path) -> DepotReader:
    """Read access to the store ``db`` names (a SQLite file must exist: :class:`LocomonError`)."""
    from ..errors import LocomonError

    kind, target = parse_db(db)
    if kind == "sqlite":
        if not Path(target).is_file():
            raise LocomonError(f"--db {db}: no such file")
        try:
            return SQLiteReader(target)
        except sqlite3.Error as e:
            raise LocomonError(f"--db {db}: cannot read it as a SQLite database ({e})") from None
    from .pgstore import PostgresReader

    return PostgresReader(target)


def epoch_of_alarm(db: str | Path, vehicle: str, alarm_id: str) -> str | None:
    """:meth:`DepotReader.epoch_of_alarm` of the store ``db`` names; None if a SQLite file does
    not exist yet."""
    kind, target = parse_db(db)
    if kind == "sqlite" and not Path(target).is_file():
        return None
    if kind == "postgresql":
        from .pgstore import PostgresReader

        with PostgresReader(target, create=True) as r:  # the close command writes to it next
            return r.epoch_of_alarm(vehicle, alarm_id)
    with open_reader(db) as r:
        return r.epoch_of_alarm(vehicle, alarm_id)
