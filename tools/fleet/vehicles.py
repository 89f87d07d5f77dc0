"""Lightweight simulated vehicles for the depot: the daemon's Zenoh interface without its core
(the test load of ``tools/fleet_sim.py`` and of the depot tests).

Each :class:`SimVehicle` has its own Zenoh session (or its declarations on one shared by many:
:meth:`SimVehicle.attach`) and speaks exactly what the daemon speaks
(``locomon_edge/shell/runtime.py``): estimates per bogie and module and a health heartbeat
(``publish_tick``), alarm events built by the real :class:`~locomon_edge.diagnosis.alarms.AlarmBook`
and put into an in-memory outbox with a sequence number *before* they are published
(``raise_alarms``), estimate snapshots that only go into the outbox, and the outbox queryable
(``outbox?from=N;limit=M``, paginated, the daemon's ``outbox_page`` envelope), the raw-window
queryable and the ``outbox/ack`` / ``alarms/ack`` / ``alarms/close`` subscribers.
The estimate set is the real core's (names, elements, references) from the config.
"""

from __future__ import annotations

import json
import random
import threading
import time

from locomon_edge import protocol
from locomon_edge.zsession import open_checked, session_config

SOFTWARE_VERSION = "fleet-sim"
# placeholders of a pre-rendered tick (values no real payload carries)
_SI_MARK = -918273645546372819
_UTC_MARK = -1.2345678901234567e-300
_SEQ_MARK = -827364554637281901


def estimate_template(cfg) -> list[dict]:
    """The core's estimate list (as the daemon publishes it) for this config."""
    from locomon_edge.core import MonitoringCore
    from locomon_edge.protocol import estimate_dict

    return [estimate_dict(e) for e in MonitoringCore(cfg).estimates()]


class SimVehicle:
    def __init__(self, vehicle: str, template: list[dict], prefix: str = protocol.DEFAULT_PREFIX, page_size: int = 200,
                 config_hash: str = "sim", seed: int = 0, raw_bytes: int = 1024):
        from locomon_edge.diagnosis.alarms import AlarmBook

        self.vehicle = vehicle
        self.prefix = prefix.strip("/")
        self.page_size = int(page_size)
        self.config_hash = config_hash
        self.template = template
        self.rng = random.Random(seed)
        self.book = AlarmBook(vehicle, SOFTWARE_VERSION, config_hash)
        self.epoch = protocol.new_epoch()  # one state, for the whole simulated life
        self.next_seq = 1
        self.records: list[str] = []  # JSON text of each outbox record, in seq order (seq = index + 1)
        self.kinds: list[str] = []
        self.alarm_seqs: list[int] = []
        self.raw_bytes = raw_bytes
        self.sample_index = 0
        self.t_start = time.monotonic()
        self.session = None
        self._declared: list = []
        self._pubs: dict[str, object] = {}
        self._lock = threading.Lock()
        self.acked_upto = 0
        self.acks: list[dict] = []
        self.closes: list[dict] = []
        self.queries = 0
        self._tick_texts: list[tuple[str, str]] | None = None
        self._snap_text: str | None = None
        self.direct_callbacks = False
        self._own_session = False

    # -- session -------------------------------------------------------------------------------
    def connect(self, connect: list[str], mode: str = "peer", listen: list[str] | None = None) -> None:
        """A Zenoh session of this vehicle's own (as a real vehicle computer has), its interface declared on it."""
        conf = session_config(mode, listen=listen, connect=connect)
        # no shared-memory segment per session (zenoh's default: 16 MB each in /dev/shm, mapped
        # by the routers too; a thousand of them on one machine took 16 GB)
        conf.insert_json5("transport/shared_memory/enabled", "false")
        self.attach(open_checked(conf))
        self._own_session = True

    def attach(self, session, dispatch=None) -> None:
        """Declare this vehicle's queryables and subscribers on ``session`` (shared with other
        vehicles when the caller multiplexes them: the key expressions are this vehicle's, so the
        depot cannot tell). ``dispatch``: how a callback reaches zenoh (a callable wrapping the
        handler); default a plain Python callback, which zenoh-python serves from a thread of its
        own (5 threads a vehicle)."""
        self._own_session = False
        self.session = session
        s = session
        wrap = dispatch or self._default_dispatch()
        self._declared = [
            s.declare_queryable(self.key(protocol.OUTBOX), wrap(self._on_outbox), complete=True),
            s.declare_queryable(self.key(protocol.RAW + "/*"), wrap(self._on_raw), complete=True),
            s.declare_subscriber(self.key(protocol.OUTBOX_ACK), wrap(self._on_ack)),
            s.declare_subscriber(self.key(protocol.ALARM_ACK),
                                 wrap(lambda smp: self.acks.append(json.loads(smp.payload.to_bytes())))),
            s.declare_subscriber(self.key(protocol.ALARM_CLOSE), wrap(self._on_close)),
        ]

    def _default_dispatch(self):
        from zenoh.handlers import Callback

        # direct callbacks run on zenoh's few threads; with hundreds of sessions a process then
        # answered its outbox queries too late (timeouts), so they are opt-in
        return (lambda fn: Callback(fn, indirect=False)) if self.direct_callbacks else (lambda fn: fn)

    def disconnect(self) -> None:
        """Undeclare this vehicle's interface (it is out of reach); its own session is closed, a
        shared one stays open for the other vehicles."""
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._declared, self._pubs = [], {}
        if self.session is not None:
            if self._own_session:
                self.session.close()
            self.session = None

    def key(self, suffix: str) -> str:
        return protocol.key(self.prefix, self.vehicle, suffix)

    def envelope(self, kind: str, **body) -> dict:
        return protocol.envelope(kind, SOFTWARE_VERSION, self.config_hash, self.vehicle, epoch=self.epoch, **body)

    def _put(self, suffix: str, obj: dict) -> None:
        self._put_bytes(suffix, protocol.dumps(obj))

    def _put_bytes(self, suffix: str, data: bytes) -> None:
        import zenoh

        if self.session is None:
            return
        k = self.key(suffix)
        pub = self._pubs.get(k)
        if pub is None:
            pub = self.session.declare_publisher(k, encoding=zenoh.Encoding.APPLICATION_JSON,
                                                 congestion_control=zenoh.CongestionControl.DROP)
            self._pubs[k] = pub
            self._declared.append(pub)
        pub.put(data)

    # -- content -----------------------------------------------------------------------------------
    def estimates(self) -> list[dict]:
        out = []
        for e in self.template:
            e = dict(e)
            ref = e["reference"] or 1.0
            e["estimate"] = ref * (1.0 + 0.03 * self.rng.gauss(0.0, 1.0)) if e["reference"] else 0.01 * self.rng.gauss(0, 1)
            e["std"] = abs(0.02 * ref)
            e["ratio"] = e["estimate"] / e["reference"] if e["reference"] else None
            e["settled"] = True
            e["frozen"] = False
            e["sample_index"] = self.sample_index
            out.append(e)
        return out

    def _append(self, kind: str, key: str, payload: dict, created_utc: float) -> int:
        with self._lock:
            seq = self.next_seq
            self.next_seq += 1
            payload["seq"] = seq
            rec = {"seq": seq, "kind": kind, "key": key, "created_utc": created_utc, "sample_index": self.sample_index,
                   "payload": payload}
            self.records.append(json.dumps(rec, separators=(",", ":")))
            self.kinds.append(kind)
            if kind == protocol.KIND_ALARM:
                self.alarm_seqs.append(seq)
        return seq

    def publish_tick(self, utc: float | None = None, refresh: bool = True) -> int:
        """One second of the daemon's live output: estimates per bogie/module, then health; the
        number of messages put.

        ``refresh`` False re-sends the last estimate values with this tick's ``utc`` and
        ``sample_index`` from a pre-rendered JSON text (the same bytes the full path would give
        for those values): a fleet emulator then spends microseconds, not a millisecond, per
        vehicle and second, so the depot side is what a fleet benchmark measures.
        """
        utc = time.time() if utc is None else utc
        self.sample_index += 1000
        if refresh or self._tick_texts is None:
            groups: dict[tuple[str, str], list] = {}
            for e in self.estimates():
                e["sample_index"] = _SI_MARK
                groups.setdefault((e["bogie"], e["module"]), []).append(e)
            self._tick_texts = []
            for (bogie, module), items in sorted(groups.items()):
                text = json.dumps(self.envelope("estimates", bogie=bogie, module=module, estimates=items,
                                                sample_index=_SI_MARK, utc=_UTC_MARK, clock_synchronised=True),
                                  separators=(",", ":"))
                text = text.replace("%", "%%").replace(str(_SI_MARK), "%(si)d").replace(repr(_UTC_MARK), "%(utc)r")
                self._tick_texts.append((f"{protocol.ESTIMATES}/{bogie}/{module}", text))
        values = {"si": self.sample_index, "utc": utc}
        for suffix, text in self._tick_texts:
            self._put_bytes(suffix, (text % values).encode())
        self._put(protocol.HEALTH, self.envelope(
            "health", uptime_s=round(time.monotonic() - self.t_start, 3), utc=utc, clock_synchronised=True,
            source="sim", frame_rate_hz=2000.0, cpu_pct=12.0, sample_index=self.sample_index, processing_errors=0,
            sensors={}, outbox={"queue_depth": 0, "next_seq": self.next_seq}))
        return len(self._tick_texts) + 1

    def snapshot(self, utc: float, refresh: bool = True) -> int:
        """An estimate snapshot into the outbox only (as the daemon does every 60 s).

        ``refresh`` False: the last snapshot's estimate values again, from a pre-rendered record
        text (as :meth:`publish_tick`), so a day of outbox fills in a second, not a minute."""
        if refresh or self._snap_text is None:
            items = self.estimates()
            for e in items:
                e["sample_index"] = _SI_MARK
            payload = self.envelope("snapshot", estimates=items, sample_index=_SI_MARK, utc=_UTC_MARK)
            payload["seq"] = _SEQ_MARK
            rec = {"seq": _SEQ_MARK, "kind": protocol.KIND_SNAPSHOT, "key": protocol.ESTIMATES, "created_utc": _UTC_MARK,
                   "sample_index": _SI_MARK, "payload": payload}
            text = json.dumps(rec, separators=(",", ":")).replace("%", "%%")
            self._snap_text = (text.replace(str(_SEQ_MARK), "%(seq)d").replace(str(_SI_MARK), "%(si)d")
                               .replace(repr(_UTC_MARK), "%(utc)r"))
        with self._lock:
            seq = self.next_seq
            self.next_seq += 1
            self.records.append(self._snap_text % {"seq": seq, "si": self.sample_index, "utc": utc})
            self.kinds.append(protocol.KIND_SNAPSHOT)
        return seq

    def raise_alarms(self, n: int, utc: float | None = None, publish: bool = True) -> list[int]:
        """``n`` alarm events (raised) through the real AlarmBook: outbox first, then live."""
        from locomon_edge.diagnosis.alarms import Seen

        utc = time.time() if utc is None else utc
        seqs = []
        for i in range(n):
            e = self.template[i % len(self.template)]
            ev = self.book.raise_alarm(
                Seen(self.sample_index, utc, {"route_km": round(100 + 0.1 * i, 3)}), bogie=e["bogie"],
                components=tuple(e["elements"]), kind="suspension", severity="maintenance", condition="degraded",
                advice="simulated: inspect at the next depot visit", quantity=e["quantity"],
                parameters=(f"{e['bogie']}.{e['module']}.{e['name']}",), estimate=0.5 * (e["reference"] or 1.0),
                std=0.02 * (e["reference"] or 1.0), reference=e["reference"] or 1.0, ratio=0.5,
                source=f"sim.{i}")
            payload = self.envelope("alarm_event", event=ev.to_dict(), sample_index=self.sample_index, utc=utc)
            seqs.append(self._append(protocol.KIND_ALARM, protocol.ALARM_EVENTS, payload, utc))
            if publish:
                self._put(protocol.ALARM_EVENTS, payload)
        return seqs

    def offline_day(self, hours: float, snapshot_interval_s: float, n_alarms: int, t_end: float | None = None) -> None:
        """Fill the outbox as a vehicle out of reach does: snapshots and alarms, nothing published."""
        t_end = time.time() if t_end is None else t_end
        t0 = t_end - hours * 3600.0
        n_snap = int(hours * 3600.0 / snapshot_interval_s)
        alarm_at = {int(n_snap * (k + 0.5) / max(n_alarms, 1)) for k in range(n_alarms)} if n_alarms else set()
        per = max(1, n_alarms // max(len(alarm_at), 1))
        done = 0
        for i in range(n_snap):
            t = t0 + i * snapshot_interval_s
            self.sample_index += int(snapshot_interval_s * 1000)
            self.snapshot(t, refresh=i % 60 == 0)  # new values every hour of snapshots
            if i in alarm_at and done < n_alarms:
                k = min(per, n_alarms - done)
                self.raise_alarms(k, utc=t, publish=False)
                done += k
        if done < n_alarms:
            self.raise_alarms(n_alarms - done, utc=t_end, publish=False)

    # -- queryables (Zenoh threads) ------------------------------------------------------------------
    def _on_outbox(self, query) -> None:
        try:
            self.queries += 1
            p = query.parameters
            frm = max(1, int(p.get("from") or 0))
            limit = min(int(p.get("limit") or self.page_size), self.page_size)
            with self._lock:
                recs = self.records[frm - 1 : frm - 1 + limit] if frm <= len(self.records) else []
                total = len(self.records)
            nxt = frm + len(recs) if recs else frm
            more = nxt <= total
            if protocol.epoch_param(p.get("epoch")) not in (None, self.epoch):
                recs, nxt, more = [], frm, False  # an epoch this vehicle never had
            extra = {"epochs": {self.epoch: {"first": 1 if total else None, "last": total or None,
                                             "records": total}}} if p.get("epochs") else {}
            env = self.envelope("outbox_page", next=nxt, more=more, page_epoch=self.epoch, **extra, records=[])
            head = json.dumps(env, separators=(",", ":"))[:-len("[]}")]
            query.reply(self.key(protocol.OUTBOX), (head + "[" + ",".join(recs) + "]}").encode())
        except Exception as e:  # noqa: BLE001
            query.reply_err(f"bad outbox query: {e}".encode())
        finally:
            query.drop()

    def _on_raw(self, query) -> None:
        try:
            seq = int(str(query.key_expr).rsplit("/", 1)[-1])
            if seq not in set(self.alarm_seqs):
                query.reply_err(f"no raw window for alarm {seq}".encode())
            else:
                meta = {"alarm_seq": seq, "format": "sim", "rate_hz": 1000.0, "complete": True}
                query.reply(self.key(f"{protocol.RAW}/{seq}"), bytes(self.raw_bytes), attachment=json.dumps(meta).encode())
        finally:
            query.drop()

    def _on_close(self, sample) -> None:
        """What the daemon should do with a depot close: record it once (a repeat is a no-op) and
        publish the ``closed`` event (outbox first); the reset request is in the event."""
        from locomon_edge.diagnosis.alarms import CLOSED, Seen

        try:
            msg = json.loads(sample.payload.to_bytes())
            alarm_id, action, note = str(msg["alarm_id"]), str(msg["action"]), str(msg.get("note", ""))
        except (ValueError, KeyError, TypeError):
            return
        self.closes.append(msg)
        with self._lock:
            a = self.book.alarms.get(alarm_id)
            if a is None or a.state == CLOSED:
                return
            ev = self.book.close(alarm_id, action, note, Seen(self.sample_index, time.time()), ("yaw",))
        payload = self.envelope("alarm_event", event=ev.to_dict(), sample_index=self.sample_index, utc=time.time())
        self._append(protocol.KIND_ALARM, protocol.ALARM_EVENTS, payload, time.time())
        self._put(protocol.ALARM_EVENTS, payload)

    def _on_ack(self, sample) -> None:
        try:
            self.acked_upto = max(self.acked_upto, int(json.loads(sample.payload.to_bytes())["upto"]))
        except (ValueError, KeyError, TypeError):
            pass
