"""The depot's PostgreSQL store: the SQLite store's tables, keys and ops on a server (psycopg 3).

    store = PostgresStore("postgresql://locomon@depot-db/locomon")
    store = open_store("postgresql:///locomon?host=/run/postgresql")   # a Unix socket

Same contract as :class:`~locomon_edge.depot.store.Store` (:class:`~.store.DepotStore`): one writer
thread applies the queued ops in transactions with one savepoint per op; the exactly-once key
``(vehicle, epoch, seq)`` is the primary key of ``records`` and a new record is one whose
``INSERT ... ON CONFLICT DO NOTHING`` inserted a row (so several collectors writing one database
never store a record twice); a page's records and its epoch's watermark commit together. The
statements are the SQLite store's, translated (:func:`pg_sql`: ``?`` to ``%s``, ``INSERT OR
IGNORE`` to ``ON CONFLICT DO NOTHING``, ``MAX(a, b)`` to ``GREATEST``); estimate rows go in by one
``COPY`` per op (a page: all its snapshots), other row sets by a pipelined ``executemany``.

Connections come from a :class:`psycopg_pool.ConnectionPool` (the writer holds one; reads borrow
one). The schema is created and upgraded by the versioned SQL files in
``locomon_edge/depot/migrations/postgresql/`` (``NNNN_name.sql``), applied in order, each in one
transaction under an advisory lock (several collectors starting at once apply each file once) and
recorded in ``schema_migrations``. A database with a migration newer than this code is refused.

Partitions: ``estimates`` and ``health`` (by ``utc``) and ``raw_windows`` (by ``received_utc``) are
range-partitioned by calendar month (UTC); the writer creates a month's partition
(``estimates_y2026m12``) in its transaction before the month's first row, and the current and next
month's when the store opens. Times outside 2001..2100 (or none) go to the DEFAULT partition.

Only the depot imports this module (the ``[postgresql]`` extra); the daemon never does.
"""

from __future__ import annotations

import datetime as dt
import functools
import logging
import re
import time
from importlib import resources

from ..errors import LocomonError
from .store import DepotReader, QueuedStore, redact

log = logging.getLogger(__name__)

PARTITIONED = {"estimates": "utc", "health": "utc", "raw_windows": "received_utc"}  # table: its time column
_MIGRATION_LOCK = 0x4C4F434F  # pg_advisory_xact_lock key of the migrations ("LOCO")
_WRITER_LOCK = 0x57524954  # pg_advisory_xact_lock key of the collectors' write transactions ("WRIT")
_LATEST_COLS = ("utc", "sample_index", "estimate", "std", "reference", "ratio", "settled", "identifiable", "frozen")
_PART_NAME = re.compile(r"^(?P<table>[a-z_]+)_y(?P<y>\d{4})m(?P<m>\d{2})$")
YEAR_MIN, YEAR_MAX = 2001, 2100  # a partition per month of these years; other times: DEFAULT


def _psycopg():
    try:
        import psycopg
    except ImportError:
        raise LocomonError("a postgresql:// database needs psycopg: pip install 'locomon_edge[postgresql]'") from None
    return psycopg


@functools.lru_cache(maxsize=None)
def pg_sql(sql: str) -> str:
    """A statement of the SQLite store as PostgreSQL takes it (the statements are written so that
    these few rewrites are all that differs; none contains a literal ``?`` or ``%``)."""
    s = sql.strip()
    if s.startswith("INSERT OR IGNORE INTO "):
        s = "INSERT INTO " + s[len("INSERT OR IGNORE INTO "):] + " ON CONFLICT DO NOTHING"
    elif s.startswith("INSERT OR REPLACE INTO estimates_latest "):
        s = ("INSERT INTO estimates_latest " + s[len("INSERT OR REPLACE INTO estimates_latest "):]
             + " ON CONFLICT (vehicle, bogie, module, name) DO UPDATE SET "
             + ", ".join(f"{c}=excluded.{c}" for c in _LATEST_COLS))
    s = s.replace("MAX(outbox_next, ?)", "GREATEST(outbox_next, ?)")
    return s.replace("?", "%s")


def month_of(utc) -> tuple[int, int] | None:
    """(year, month) of a Unix time in UTC; None outside :data:`YEAR_MIN`..:data:`YEAR_MAX`."""
    try:
        t = dt.datetime.fromtimestamp(float(utc), dt.timezone.utc)
    except (TypeError, ValueError, OverflowError, OSError):
        return None
    return (t.year, t.month) if YEAR_MIN <= t.year <= YEAR_MAX else None


def month_bounds(year: int, month: int) -> tuple[float, float]:
    """[start, end) of a calendar month in Unix seconds (UTC)."""
    lo = dt.datetime(year, month, 1, tzinfo=dt.timezone.utc)
    hi = dt.datetime(year + (month == 12), month % 12 + 1, 1, tzinfo=dt.timezone.utc)
    return lo.timestamp(), hi.timestamp()


def partition_name(table: str, year: int, month: int) -> str:
    return f"{table}_y{year:04d}m{month:02d}"


def connect(url: str, **kw):
    """One autocommit connection; a server that refuses (or a bad URL) is one :class:`LocomonError`."""
    psycopg = _psycopg()
    try:
        return psycopg.connect(url, autocommit=True, connect_timeout=10, **kw)
    except psycopg.Error as e:
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise LocomonError(f"--db {redact(url)}: cannot connect to PostgreSQL: {first}") from None
    except ValueError as e:  # psycopg.conninfo parse errors may come as ProgrammingError or ValueError
        raise LocomonError(f"--db {redact(url)}: not a PostgreSQL URL ({e})") from None


def migrations() -> list[tuple[int, str, str]]:
    """[(version, file name, SQL)] of the shipped migrations, in version order."""
    root = resources.files("locomon_edge.depot") / "migrations" / "postgresql"
    out = []
    for f in root.iterdir():
        m = re.match(r"^(\d{4})_[a-z0-9_]+\.sql$", f.name)
        if m:
            out.append((int(m.group(1)), f.name, f.read_text(encoding="utf-8")))
    out.sort()
    if [v for v, _, _ in out] != list(range(1, len(out) + 1)):
        raise LocomonError(f"depot migrations are not numbered 0001.. without gaps: {[n for _, n, _ in out]}")
    return out


def migrate(con) -> list[str]:
    """Apply the migrations not yet in ``schema_migrations``, in order, each in its own
    transaction under an advisory lock; returns the names applied."""
    applied = []
    with con.transaction():
        con.execute("SELECT pg_advisory_xact_lock(%s)", (_MIGRATION_LOCK,))
        con.execute("CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, name TEXT NOT NULL, "
                    "applied_utc DOUBLE PRECISION NOT NULL)")
        done = {r[0] for r in con.execute("SELECT version FROM schema_migrations")}
    known = migrations()
    if done and max(done) > known[-1][0]:
        raise LocomonError(f"the depot database has schema migration {max(done)}, newer than this locomon_edge "
                           f"knows ({known[-1][0]}): upgrade locomon_edge")
    for version, name, sql in known:
        if version in done:
            continue
        with con.transaction():
            con.execute("SELECT pg_advisory_xact_lock(%s)", (_MIGRATION_LOCK,))
            if con.execute("SELECT 1 FROM schema_migrations WHERE version=%s", (version,)).fetchone():
                continue  # another collector applied it meanwhile
            con.execute(sql)
            con.execute("INSERT INTO schema_migrations VALUES (%s, %s, %s)", (version, name, time.time()))
        log.warning("depot database: applied schema migration %s", name)
        applied.append(name)
    return applied


class PostgresStore(QueuedStore):
    """The PostgreSQL store (:mod:`locomon_edge.depot.pgstore`)."""

    dialect = "postgresql"

    def __init__(self, url: str, live_estimate_interval_s: float = 10.0, health_interval_s: float = 10.0,
                 on_new_alarm=None, clock=time.time, pool_size: int = 8):
        psycopg = _psycopg()
        try:
            from psycopg_pool import ConnectionPool
        except ImportError:
            raise LocomonError("a postgresql:// database needs psycopg-pool: "
                               "pip install 'locomon_edge[postgresql]'") from None
        self.url = url
        self._psycopg = psycopg
        self.db_errors = (psycopg.Error,)
        # refused by the database itself for one op's values: that op is dropped, the batch kept
        self.item_errors = (psycopg.errors.DataError, psycopg.errors.IntegrityError)
        self._parts: set[tuple[str, int, int]] = set()
        self._pending_estimates: list[tuple] = []  # estimate rows of the op being applied (writer thread)
        first = connect(url)  # the clear error if the server refuses, before a pool retries quietly
        try:
            migrate(first)
        except psycopg.Error as e:
            raise LocomonError(f"--db {redact(url)}: cannot create or upgrade the depot schema: "
                               f"{(str(e).strip().splitlines() or [type(e).__name__])[0]}") from None
        finally:
            first.close()
        self.pool = ConnectionPool(url, min_size=1, max_size=max(2, int(pool_size)), open=True, timeout=30.0,
                                   kwargs={"autocommit": True}, name="depot")
        self.con = self.pool.getconn()
        now = clock()
        months = {month_of(now), month_of(now + 32 * 86400.0)} - {None}
        self.con.execute("BEGIN")
        # two collectors starting at once: CREATE TABLE IF NOT EXISTS is not safe against a
        # concurrent create (one of them fails on the catalog's unique index), so one at a time
        self.con.execute("SELECT pg_advisory_xact_lock(%s)", (_MIGRATION_LOCK,))
        for table in PARTITIONED:
            for y, m in sorted(months):
                self._create_partition(table, y, m)
        self.con.execute("COMMIT")
        self._init_queue(live_estimate_interval_s, health_interval_s, on_new_alarm, clock)

    # -- dialect hooks -------------------------------------------------------------------------
    def _begin(self) -> None:
        """BEGIN, then wait for the other collectors' write transactions to end: several
        collectors store the same live messages in different orders, and two batches updating
        the same vehicle rows and inserting the same (vehicle, epoch, seq) keys in opposite orders
        deadlock (PostgreSQL then aborts one batch after ``deadlock_timeout``, every op of it lost).
        One writer transaction at a time across the database costs little: they share the server's
        disk and CPU anyway, and a batch holds the lock for milliseconds to a second."""
        self.con.execute("BEGIN")
        self.con.execute("SELECT pg_advisory_xact_lock(%s)", (_WRITER_LOCK,))

    def _sql(self, sql: str) -> str:
        return pg_sql(sql)

    def _blob(self, data: bytes):
        return bytes(data)

    def _xmany(self, sql: str, rows) -> None:
        if sql.startswith("INSERT INTO estimates VALUES"):  # the bulk of a catch-up: one COPY per op
            self._pending_estimates.extend(rows)
            return
        with self.con.cursor() as cur:
            cur.executemany(pg_sql(sql), rows)

    def _page_records(self, v: str, epoch: str, recs: list[dict], received: float) -> list[bool]:
        """One ``INSERT ... SELECT FROM unnest(...) ON CONFLICT DO NOTHING RETURNING seq`` for the
        whole page (one round trip); a seq twice in a page is new once."""
        from .store import _f

        cols = list(zip(*[(v, epoch, int(r["seq"]), r["kind"], r.get("key"), _f(r.get("created_utc")),
                           r.get("sample_index"), received, "outbox") for r in recs])) or [()] * 9
        cur = self.con.execute(
            "INSERT INTO records SELECT * FROM unnest(%s::text[], %s::text[], %s::bigint[], %s::text[], %s::text[], "
            "%s::float8[], %s::bigint[], %s::float8[], %s::text[]) ON CONFLICT DO NOTHING RETURNING seq",
            [list(c) for c in cols])
        fresh = {row[0] for row in cur.fetchall()}
        out = []
        for r in recs:
            seq = int(r["seq"])
            out.append(seq in fresh)
            fresh.discard(seq)
        n_new = sum(out)
        self.counts["records_new"] += n_new
        self.counts["records_dup"] += len(out) - n_new
        return out

    def _end_op(self) -> None:
        rows, self._pending_estimates = self._pending_estimates, []
        if rows:
            with self.con.cursor() as cur, cur.copy("COPY estimates FROM STDIN") as cp:
                for r in rows:
                    cp.write_row(r)

    def _drop_pending(self) -> None:
        self._pending_estimates = []

    def _after_failure(self) -> None:
        super()._after_failure()
        self._parts.clear()  # partitions created in the rolled-back transaction are gone
        if self.con.closed or self.con.broken:
            log.warning("depot database connection lost: taking a new one")
            try:
                self.pool.putconn(self.con)
            except Exception:  # noqa: BLE001 - a broken connection is discarded by the pool
                pass
            self.con = self.pool.getconn()

    def _close_connection(self) -> None:
        self.pool.putconn(self.con)
        self.pool.close()

    def _create_partition(self, table: str, year: int, month: int) -> None:
        lo, hi = month_bounds(year, month)
        name = partition_name(table, year, month)
        # IF NOT EXISTS: another collector (or an earlier run) may have made it
        self.con.execute(f"CREATE TABLE IF NOT EXISTS {name} PARTITION OF {table} FOR VALUES FROM ({lo!r}) TO ({hi!r})")
        self._parts.add((table, year, month))

    def _before_rows(self, table: str, times) -> None:
        for t in times:
            ym = month_of(t)
            if ym is None or (table, *ym) in self._parts:
                continue
            self.con.execute("SAVEPOINT part")
            try:
                self._create_partition(table, *ym)
            except self._psycopg.Error as e:  # made by another collector between its check and ours
                self.con.execute("ROLLBACK TO part")
                log.info("partition %s: %s", partition_name(table, *ym), e)
                self._parts.add((table, *ym))
            self.con.execute("RELEASE part")

    def _op_raw(self, vehicle: str, epoch: str, alarm_seq: int, meta: dict, data: bytes, received: float,
                new_alarms: list) -> None:
        import json

        self._before_rows("raw_windows", [received])
        cur = self.con.execute(
            "INSERT INTO raw_windows SELECT * FROM (VALUES (%s::text, %s::text, %s::bigint, %s::text, %s::bytea, "
            "%s::double precision)) AS n WHERE NOT EXISTS (SELECT 1 FROM raw_windows r WHERE r.vehicle=%s AND "
            "r.epoch=%s AND r.alarm_seq=%s)",
            (vehicle, epoch, int(alarm_seq), json.dumps(meta), bytes(data), received, vehicle, epoch, int(alarm_seq)))
        self.counts["raw_windows"] += cur.rowcount

    # -- leases (several collectors on one database) ---------------------------------------
    def hold_lease(self, vehicle: str, collector: str, ttl_s: float, now: float | None = None) -> bool:
        """Take or renew the catch-up lease of ``vehicle`` for ``collector`` until ``now + ttl_s``;
        True if ``collector`` holds it now (it held it, or nobody did, or the holder's expired).
        One atomic upsert: two collectors asking at once get one holder."""
        now = time.time() if now is None else float(now)
        with self.pool.connection() as con:
            got = con.execute(
                "INSERT INTO vehicle_leases AS l VALUES (%s, %s, %s, %s) ON CONFLICT (vehicle) DO UPDATE SET "
                "collector=excluded.collector, expires_utc=excluded.expires_utc, taken_utc=CASE WHEN "
                "l.collector=excluded.collector THEN l.taken_utc ELSE excluded.taken_utc END "
                "WHERE l.collector=excluded.collector OR l.expires_utc < %s RETURNING collector",
                (vehicle, collector, now + float(ttl_s), now, now)).fetchone()
        return got is not None

    def renew_leases(self, collector: str, ttl_s: float, now: float | None = None) -> int:
        """Extend every unexpired lease ``collector`` holds; how many."""
        now = time.time() if now is None else float(now)
        with self.pool.connection() as con:
            return con.execute("UPDATE vehicle_leases SET expires_utc=%s WHERE collector=%s AND expires_utc >= %s",
                               (now + float(ttl_s), collector, now)).rowcount

    def release_leases(self, collector: str) -> int:
        """Give up ``collector``'s leases (a clean stop: the others take over at once)."""
        with self.pool.connection() as con:
            return con.execute("DELETE FROM vehicle_leases WHERE collector=%s", (collector,)).rowcount

    def expired_leases(self, collector: str, now: float | None = None) -> list[str]:
        """Vehicles whose lease another collector let expire (it died or stopped renewing):
        ``collector`` then catches them up at once instead of at its next discovery poll."""
        now = time.time() if now is None else float(now)
        with self.pool.connection() as con:
            rows = con.execute("SELECT vehicle FROM vehicle_leases WHERE collector<>%s AND expires_utc < %s "
                               "ORDER BY vehicle", (collector, now)).fetchall()
        return [r[0] for r in rows]

    def reader(self) -> "PostgresReader":
        return PostgresReader(self.url, pool=None if self.pool.closed else self.pool)


class PostgresReader(DepotReader):
    """Read access (the report, the close command, the collector's start): its own connection, or
    one borrowed from a store's pool."""

    dialect = "postgresql"
    insertion_order = "ord"

    def __init__(self, url: str, pool=None, create: bool = False):
        """``create``: create or upgrade the schema first (a command that writes next); else a
        database without the depot's tables is a :class:`LocomonError`."""
        from psycopg.rows import dict_row

        self.url, self._pool = url, pool
        self.con = pool.getconn() if pool is not None else connect(url)
        self._dict_row = dict_row
        if pool is None:
            if create:
                migrate(self.con)
            elif self.con.execute("SELECT to_regclass('vehicles')").fetchone()[0] is None:
                self.con.close()
                raise LocomonError(f"--db {redact(url)}: no depot tables in this database (the collector "
                                   "creates them)")

    def rows(self, sql: str, params=()) -> list[dict]:
        with self.con.cursor(row_factory=self._dict_row) as cur:
            cur.execute(pg_sql(sql), params)
            return cur.fetchall()

    def has_column(self, table: str, column: str) -> bool:
        return bool(self.con.execute("SELECT 1 FROM information_schema.columns WHERE table_schema=current_schema() "
                                     "AND table_name=%s AND column_name=%s", (table, column)).fetchone())

    def close(self) -> None:
        if self._pool is not None:
            self._pool.putconn(self.con)
        else:
            self.con.close()
