"""The depot collector: subscribes to every vehicle, stores everything once, catches up outboxes.

    col = Collector(session, store, prefix="locomon")
    col.start(); ...; col.stop()

Live: one subscriber on ``<prefix>/*/**``; its callback (a Zenoh thread) decodes the JSON and hands
it to the store's writer queue, nothing else. Malformed payloads are counted and dropped.

Epochs: sequence numbers and alarm ids are unique within (vehicle, epoch) only
(:mod:`locomon_edge.protocol`, "Identity"), so everything here is kept per (vehicle, epoch): the
watermark, the last live sequence, the raw windows to fetch. A payload of an epoch not heard before
(the vehicle computer's state was lost) is logged and starts a catch-up of that epoch from 0.

Catch-up: a vehicle is asked which epochs its outbox holds (``outbox?from=<huge>;epochs=1``); each
one's records are read from that epoch's watermark (``epochs.outbox_next``) page by page
(``<prefix>/<v>/outbox?from=N;epoch=E``) until ``more`` is false, then acknowledged on
``outbox/ack`` (``{"upto", "epoch"}``) once the pages are committed, so records of an earlier epoch
still in the outbox are fetched too. A catch-up is scheduled when a vehicle is first heard of, when
it is heard again after ``stale_s`` of silence (link or router back, daemon restarted), when its
daemon's uptime goes backwards, when its epoch changes, when a live alarm's sequence number skips,
and for every vehicle answering the
periodic discovery query ``<prefix>/*/outbox?from=<huge>`` (every ``poll_s``; this also collects
the snapshots, which only travel through the outbox). Workers run catch-ups of different vehicles
in parallel, one at a time per vehicle.

Several collectors on one PostgreSQL database: each stores every live alarm message it hears (the
exactly-once key keeps one row; an alarm reaches the database through whichever collector is
quicker), but a vehicle's live estimates and health only while no other collector holds its lease
(they are dropped before decoding: the holder stores them, so the database and the collectors do
that work once, not once per collector), and catches a vehicle up only while it holds that vehicle's lease
(``vehicle_leases``: :meth:`~.store.DepotStore.hold_lease`, taken at each catch-up, renewed every
``lease_s / 3``, released on a clean stop). A collector that dies hands its vehicles over within
``lease_s`` plus ``lease_s / 3`` (default 30 + 10 s): every renewal round also looks for leases
another collector let expire and catches those vehicles up at once (if they are in its share).
With SQLite (one collector per file) the lease is always held.

Raw windows: after a newly stored ``raised`` event, ``<prefix>/<v>/raw/<seq>?epoch=E`` is fetched
(retried while the vehicle has not captured it yet). Close requests of the vehicle's current epoch
not yet confirmed by a ``closed`` event are re-sent when their vehicle is heard again.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor

from .. import protocol
from .store import DepotStore

log = logging.getLogger(__name__)

DISCOVERY_FROM = 2**62


def close_code(action_text: str) -> str:
    """Map the maintenance action text to the vehicle's close action code (diagnosis CLOSE_ACTIONS)."""
    t = action_text.lower()
    if "sensor" in t and ("replac" in t or "renew" in t or "changed" in t):
        return "sensor_replaced"
    if "replac" in t or "renew" in t or "changed" in t or "exchang" in t:
        return "replaced"
    if "repair" in t or "overhaul" in t:
        return "repaired"
    if "adjust" in t or "shim" in t:
        return "adjusted"
    if "no fault" in t or "nff" in t or "no defect" in t:
        return "inspected_no_fault"
    return "other"


def close_payload(alarm_id: str, vehicle: str, action_text: str, code: str | None = None, now: float | None = None,
                  epoch: str = "") -> dict:
    """The close of alarm (vehicle, ``epoch``, ``alarm_id``); the vehicle ignores one of another epoch."""
    return {"schema": protocol.PAYLOAD_SCHEMA, "kind": protocol.PAYLOAD_ALARM_CLOSE, "vehicle": vehicle, "epoch": epoch,
            "alarm_id": alarm_id, "action": code or close_code(action_text), "note": action_text,
            "utc": time.time() if now is None else now, "by": "depot"}


def default_collector_id() -> str:
    """``HOST-PID-RANDOM``: unique per collector process."""
    import os
    import socket
    import uuid

    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


def vehicle_epoch(session, prefix: str, vehicle: str, timeout_s: float = 5.0) -> str | None:
    """The epoch the vehicle computer runs under now (asked of its outbox); None if it did not
    answer."""
    for r in session.get(protocol.outbox_selector(prefix, vehicle, DISCOVERY_FROM), timeout=timeout_s):
        if r.ok is not None:
            try:
                return protocol.epoch_of(json.loads(r.ok.payload.to_bytes()))
            except (ValueError, TypeError, AttributeError):
                continue
    return None


class Collector:
    def __init__(self, session, store: DepotStore, prefix: str = protocol.DEFAULT_PREFIX, poll_s: float = 30.0,
                 stale_s: float = 5.0, page_limit: int | None = None, workers: int = 4, fetch_raw: bool = True,
                 raw_retry_s: float = 5.0, raw_max_tries: int = 60, query_timeout_s: float = 10.0,
                 max_backlog: int = 20_000, vehicles: str = "*", collector_id: str | None = None,
                 lease_s: float = 30.0):
        self.session = session
        self.store = store
        store.on_new_alarm = self._on_new_alarm
        self.prefix = prefix.strip("/")
        self.vehicles = vehicles  # key-expression chunk: this collector's share of the fleet
        self.collector_id = collector_id or default_collector_id()
        self.lease_s = float(lease_s)
        self.poll_s = float(poll_s)
        self.stale_s = float(stale_s)
        self.page_limit = page_limit
        self.fetch_raw = fetch_raw
        self.raw_retry_s = raw_retry_s
        self.raw_max_tries = raw_max_tries
        self.query_timeout_s = query_timeout_s
        self.max_backlog = max_backlog
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="catchup")
        self._running: set[str] = set()  # catch-up in progress
        self._again: set[str] = set()  # asked again while running
        self._last_heard: dict[str, float] = {}
        self._uptime: dict[str, float] = {}
        self._live_seq: dict[tuple[str, str], int] = {}  # (v, epoch) -> highest live alarm seq
        self._mark: dict[tuple[str, str], int] = store.watermarks()  # (v, epoch) -> outbox_next
        self._epoch: dict[str, str] = store.current_epochs()  # v -> the epoch it was last heard in
        self._raw_pending: dict[tuple[str, str, int], list] = {}  # (v, epoch, seq) -> [due, tries]
        self._leased_elsewhere: set[str] = set()  # another collector held the lease at our last try
        self._stop = threading.Event()
        self._sub = None
        self._threads: list[threading.Thread] = []
        self.stats = {"messages": 0, "malformed": 0, "catchups": 0, "catchup_pages": 0, "catchup_records": 0,
                      "catchup_failures": 0, "raw_fetched": 0, "raw_given_up": 0, "closes_sent": 0,
                      "epoch_changes": 0, "last_catchup_done": None, "catchups_leased_elsewhere": 0,
                      "leases_taken_over": 0, "live_left_to_lease_holder": 0}

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        self._sub = self.session.declare_subscriber(protocol.fleet(self.prefix, self.vehicles), self._on_sample)
        for target, name in ((self._poll_loop, "discovery"), (self._raw_loop, "raw-fetch"),
                             (self._lease_loop, "leases")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        for v in sorted({v for v, _ in self._mark}):  # vehicles known from earlier runs
            self.request_catchup(v)

    def stop(self) -> None:
        self._stop.set()
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self._sub = None
        self._pool.shutdown(wait=True, cancel_futures=True)
        for t in self._threads:
            t.join(5.0)
        try:
            self.store.release_leases(self.collector_id)  # the other collectors take over at once
        except Exception as e:  # noqa: BLE001 - they take over when the leases expire
            log.warning("leases not released: %s", e)

    # -- live ----------------------------------------------------------------------------------------
    def _on_sample(self, sample) -> None:
        """Zenoh thread: decode and hand over; never blocks on the disk."""
        now = time.time()
        got = protocol.split(self.prefix, sample.key_expr)
        if got is None:
            return
        vehicle, suffix = got
        if suffix in (protocol.OUTBOX_ACK, protocol.ALARM_ACK, protocol.ALARM_CLOSE):
            return  # commands to the vehicle (ours or the cab's)
        if vehicle in self._leased_elsewhere and suffix != protocol.ALARM_EVENTS:
            self.stats["live_left_to_lease_holder"] += 1
            self._last_heard[vehicle] = now  # heard: silence is what starts a catch-up, and it was not silent
            return
        self.stats["messages"] += 1
        try:
            payload = json.loads(sample.payload.to_bytes())
            if not isinstance(payload, dict):
                raise ValueError("payload is not a JSON object")
            payload.setdefault("vehicle", vehicle)
            if payload["vehicle"] != vehicle:
                raise ValueError(f"payload of vehicle {payload['vehicle']!r} on the key of {vehicle!r}")
            epoch = protocol.epoch_of(payload)
        except (ValueError, UnicodeDecodeError) as e:
            self.stats["malformed"] += 1
            log.warning("malformed payload on %s: %s", sample.key_expr, e)
            return
        catch = False
        was = self._epoch.get(vehicle)
        if was != epoch:
            self._epoch[vehicle] = epoch
            catch = True
            if was is not None:
                self.stats["epoch_changes"] += 1
                log.warning("vehicle %s: new epoch %s (was %s): its vehicle computer's state was reset; its "
                            "alarm ids and sequence numbers start again, kept apart from the old ones", vehicle,
                            epoch or '""', was or '""')
        if suffix.startswith(protocol.ESTIMATES + "/"):
            self.store.estimates(payload, now)
        elif suffix == protocol.ALARM_EVENTS:
            if not isinstance(payload.get("seq"), int) or not isinstance(payload.get("event"), dict):
                self.stats["malformed"] += 1
                return
            self.store.live_alarm(payload, now)
            prev = self._live_seq.get((vehicle, epoch))
            seq = payload["seq"]
            if prev is not None and seq > prev + 1 and seq > self._mark.get((vehicle, epoch), 0):
                catch = True  # something between went missing (or was a snapshot): read the outbox
            self._live_seq[(vehicle, epoch)] = max(seq, prev or 0)
        elif suffix == protocol.HEALTH:
            self.store.health(payload, now)
            up = payload.get("uptime_s")
            if isinstance(up, (int, float)):
                if up < self._uptime.get(vehicle, -1.0):
                    catch = True  # the daemon restarted
                self._uptime[vehicle] = float(up)
        elif suffix == protocol.ALARMS_ACTIVE:
            self.store.active(payload, now)
        last = self._last_heard.get(vehicle)
        self._last_heard[vehicle] = now
        if last is None or now - last > self.stale_s:
            catch = True
        if catch:
            self.request_catchup(vehicle)

    # -- catch-up ------------------------------------------------------------------------------------
    def request_catchup(self, vehicle: str) -> None:
        with self._lock:
            if vehicle in self._running:
                self._again.add(vehicle)
                return
            self._running.add(vehicle)
        try:
            self._pool.submit(self._catchup_worker, vehicle)
        except RuntimeError:  # shutting down
            with self._lock:
                self._running.discard(vehicle)

    def _catchup_worker(self, vehicle: str) -> None:
        try:
            if not self.store.hold_lease(vehicle, self.collector_id, self.lease_s):
                self.stats["catchups_leased_elsewhere"] += 1  # another collector catches it up
                self._leased_elsewhere.add(vehicle)  # and stores its live estimates and health
                return
            self._leased_elsewhere.discard(vehicle)
            self._resend_closes(vehicle)
            while not self._stop.is_set():
                self.catch_up(vehicle)
                with self._lock:
                    if vehicle not in self._again:
                        break
                    self._again.discard(vehicle)
        except Exception:  # noqa: BLE001 - a worker logs and lets the next trigger retry
            self.stats["catchup_failures"] += 1
            log.exception("catch-up of %s failed", vehicle)
        finally:
            with self._lock:
                self._running.discard(vehicle)

    def _query(self, selector: str) -> list:
        return list(self.session.get(selector, timeout=self.query_timeout_s))

    def _epochs_to_read(self, vehicle: str) -> list[str | None] | None:
        """The epochs of the vehicle's outbox with records past their watermark, oldest first (the
        current one last, always); [None] for a vehicle that names no epochs (schema 1: read its
        outbox as it is); None if the outbox did not answer."""
        page = self._page(vehicle, protocol.outbox_selector(self.prefix, vehicle, DISCOVERY_FROM, epochs=True))
        if page is None:
            return None
        held = page.get("epochs")
        if not isinstance(held, dict):
            return [None]
        current = protocol.epoch_of(page)
        todo = []
        for e, info in sorted(held.items(), key=lambda kv: ((kv[1] or {}).get("last") or 0)):
            last = (info or {}).get("last")
            if e != current and (last is None or last < self._mark.get((vehicle, e), 0)):
                continue  # nothing the depot lacks
            if e != current:
                todo.append(e)
        return todo + [current]

    def _page(self, vehicle: str, selector: str) -> dict | None:
        """One outbox page (None, logged, when no reply or only errors and malformed ones)."""
        replies = self._query(selector)
        for r in replies:
            if r.ok is None:
                log.warning("outbox query of %s failed: %s", vehicle, r.err.payload.to_bytes()[:200])
                continue
            try:
                page = json.loads(r.ok.payload.to_bytes())
                page["records"], page["next"]  # noqa: B018 - shape check
                protocol.epoch_of(page)
                protocol.epoch_of({"epoch": page.get("page_epoch", "")})
                return page
            except (ValueError, KeyError, TypeError) as e:
                self.stats["malformed"] += 1
                log.warning("malformed outbox page from %s: %s", vehicle, e)
        if not replies:
            log.info("outbox of %s not reachable (%s)", vehicle, selector)
        else:
            self.stats["catchup_failures"] += 1
        return None

    def catch_up(self, vehicle: str) -> bool:
        """Read every epoch of the vehicle's outbox from its watermark to its end; True if it
        reached the end of each."""
        epochs = self._epochs_to_read(vehicle)
        if epochs is None:
            return False
        for epoch in epochs:
            if not self._catch_up_epoch(vehicle, epoch):
                return False
        self.stats["catchups"] += 1
        self.stats["last_catchup_done"] = time.time()
        return True

    def _catch_up_epoch(self, vehicle: str, epoch: str | None) -> bool:
        """Read one epoch (None: whatever a schema-1 vehicle serves, epoch "") from its watermark."""
        mark_key = (vehicle, epoch or "")
        frm = self._mark.get(mark_key, 0)
        got_any = False
        while not self._stop.is_set():
            while self.store.backlog > self.max_backlog and not self._stop.is_set():
                time.sleep(0.05)
            page = self._page(vehicle, protocol.outbox_selector(self.prefix, vehicle, frm, self.page_limit, epoch))
            if page is None:
                return False
            if epoch is not None and page.get("page_epoch", epoch) != epoch:
                self.stats["malformed"] += 1
                log.warning("outbox of %s answered epoch %r for epoch %r", vehicle, page.get("page_epoch"), epoch)
                return False
            page.setdefault("page_epoch", epoch or "")
            nxt = int(page["next"])
            self.store.outbox_page(vehicle, page, time.time())
            self.stats["catchup_pages"] += 1
            self.stats["catchup_records"] += len(page["records"])
            got_any = got_any or bool(page["records"])
            self._mark[mark_key] = max(frm, nxt)
            if not page.get("more") or nxt <= frm:
                break
            frm = nxt
        if self._stop.is_set():
            return False
        self.store.catchup_done(vehicle, time.time(), epoch or "")
        if got_any and self.store.flush():
            self._put(protocol.key(self.prefix, vehicle, protocol.OUTBOX_ACK),
                      {"upto": self._mark[mark_key] - 1, "epoch": epoch or ""})
        return True

    def _poll_loop(self) -> None:
        while not self._stop.wait(self.poll_s):
            try:
                replies = self._query(f"{self.prefix}/{self.vehicles}/{protocol.OUTBOX}?from={DISCOVERY_FROM}")
            except Exception as e:  # noqa: BLE001 - session closing
                log.debug("discovery failed: %s", e)
                continue
            for r in replies:
                if r.ok is None:
                    continue
                got = protocol.split(self.prefix, r.ok.key_expr)
                if got is not None:
                    self.request_catchup(got[0])

    def _lease_loop(self) -> None:
        """Renew this collector's leases every third of their length (a collector that dies
        stops renewing: its vehicles go to another one within ``lease_s`` plus that one's next
        trigger, the discovery poll at the latest)."""
        while not self._stop.wait(self.lease_s / 3.0):
            try:
                self.store.renew_leases(self.collector_id, self.lease_s)
                orphans = self.store.expired_leases(self.collector_id)
            except Exception as e:  # noqa: BLE001 - the next round retries
                log.warning("lease renewal failed: %s", e)
                continue
            for v in orphans:  # a dead collector's vehicles: taken over now, not at the next poll
                if v in self._last_heard or v in self._epoch:  # heard of: in this collector's share
                    self.stats["leases_taken_over"] += 1
                    self.request_catchup(v)

    def _put(self, key: str, obj: dict) -> None:
        import zenoh

        try:
            self.session.put(key, protocol.dumps(obj), encoding=zenoh.Encoding.APPLICATION_JSON,
                             congestion_control=zenoh.CongestionControl.DROP)
        except Exception as e:  # noqa: BLE001
            log.warning("put %s failed: %s", key, e)

    # -- raw windows and closes ----------------------------------------------------------------------
    def _on_new_alarm(self, vehicle: str, epoch: str, seq: int, body: dict) -> None:
        if self.fetch_raw and body.get("event") == "raised":
            with self._lock:
                self._raw_pending[(vehicle, epoch, seq)] = [time.time(), 0]

    def _raw_loop(self) -> None:
        while not self._stop.wait(0.2):
            now = time.time()
            with self._lock:
                due = [k for k, (t, _) in self._raw_pending.items() if t <= now][:50]
            for vehicle, epoch, seq in due:
                if self._stop.is_set():
                    return
                try:
                    replies = self._query(protocol.raw_selector(self.prefix, vehicle, seq, epoch or None))
                except Exception:  # noqa: BLE001
                    replies = []
                ok = next((r.ok for r in replies if r.ok is not None), None)
                with self._lock:
                    item = self._raw_pending.get((vehicle, epoch, seq))
                    if item is None:
                        continue
                    if ok is not None:
                        del self._raw_pending[(vehicle, epoch, seq)]
                    else:
                        item[0], item[1] = now + self.raw_retry_s, item[1] + 1
                        if item[1] >= self.raw_max_tries:
                            del self._raw_pending[(vehicle, epoch, seq)]
                            self.stats["raw_given_up"] += 1
                        continue
                try:
                    meta = json.loads(ok.attachment.to_bytes()) if ok.attachment is not None else {}
                except ValueError:
                    meta = {"attachment": "malformed"}
                self.store.raw(vehicle, epoch, seq, meta, ok.payload.to_bytes(), time.time())
                self.stats["raw_fetched"] += 1

    def _resend_closes(self, vehicle: str) -> None:
        epoch = self._epoch.get(vehicle)
        if epoch is None:
            return  # not heard yet: the closes wait for its epoch
        try:
            rows = self.store.unconfirmed_closes(vehicle, epoch)
        except Exception as e:  # noqa: BLE001 - the db may not exist yet on a first start
            log.debug("closes not readable: %s", e)
            return
        for r in rows:
            self.send_close(vehicle, r["alarm_id"], r["note"] or "", r["action"], epoch)

    def send_close(self, vehicle: str, alarm_id: str, action_text: str, code: str | None = None,
                   epoch: str | None = None) -> dict:
        """Send the close of (vehicle, ``epoch``, alarm_id); ``epoch`` None: the one the depot holds
        that alarm under (:meth:`~locomon_edge.depot.store.DepotStore.epoch_of_alarm`), else the vehicle's current."""
        if epoch is None:
            epoch = self.store.epoch_of_alarm(vehicle, alarm_id)
            epoch = self._epoch.get(vehicle, "") if epoch is None else epoch
        payload = close_payload(alarm_id, vehicle, action_text, code, epoch=epoch)
        self._put(protocol.key(self.prefix, vehicle, protocol.ALARM_CLOSE), payload)
        self.store.close_sent(vehicle, epoch, alarm_id, time.time())
        self.stats["closes_sent"] += 1
        return payload

    def idle(self) -> bool:
        """No catch-up running and the store's queue empty (tests, benchmarks)."""
        with self._lock:
            busy = bool(self._running)
        return not busy and self.store.backlog == 0
