"""The daemon's asyncio runtime (see :mod:`locomon_edge.shell.daemon` for the command).

Two clocks. What describes the vehicle follows the *sample clock* (the frames' sample index,
``can.sample_rate_hz``): the diagnosis, the estimate snapshots written to the outbox every
``outbox.snapshot_interval_s`` of samples and, in a replay, the estimates published every
``daemon.publish_interval_ms`` of samples, so a replay at ``--speed max`` leaves the outbox and
the depot the same records, at the same sample indices, as one at real time. On a bus the sample
clock runs with the wall clock; there the estimates are published on the wall clock, so the cab
keeps hearing from a vehicle whose bus is silent. What describes the process (health heartbeat,
checkpoints, the watchdog) follows the wall clock.

The operator's log (INFO, stderr, journald): every alarm event (raised, escalated, updated,
cleared, acknowledged, closed; id, severity, bogie, components), Zenoh links up and down, the
buses (:mod:`.sources`), the checkpoint restored or the fresh start and why, and a health line
every ``--health-log-s`` (frames, drops, CPU, latency; in a replay, seconds of samples) and at exit.
"""

from __future__ import annotations

import asyncio
import contextlib
import ctypes
import ctypes.util
import json
import logging
import os
import resource
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import __version__, protocol
from ..errors import EXIT_PARTIAL_DATA, LocomonError
from ..frames import RecordingDamaged
from ..diagnosis.alarms import SEVERITY_RANK
from ..pipeline import build
from ..pipeline.driver import FramePipeline
from ..pipeline.processing import Processing
from ..pipeline.raw_ring import RawRing
from ..protocol import estimate_dict, implausible_frames, monitored_bogies, sensor_residual
from . import epoch as epochs
from .checkpoint import read_checkpoint, restore_decision, write_checkpoint
from .handlers import QueryExecutor, ZenohHandlers
from .outbox import Outbox
from .process import drop_clean_library_pages, freeze_start_up_objects
from .sdnotify import Notifier
from .sources import FrameSource, opened

log = logging.getLogger("locomon_edge.daemon")
ALARM_PERSIST_TIMEOUT_S = 0.5  # longest an alarm event waits for the outbox's commit before it is published


@dataclass
class Options:
    replay: str | None = None
    speed: float | None = 1.0  # None = as fast as possible
    listen: list[str] | None = None
    connect: list[str] | None = None
    buses: dict[str, str] = field(default_factory=dict)
    fresh: bool = False
    core_factory: object = None  # tests: a callable(config) -> core
    health_log_s: float = 300.0  # a health line in the log this often (replay: of samples); 0 = only at exit
    link_warn_s: float = 10.0  # warn when no router or peer of the connect endpoints is reached this long


def clock_synchronised() -> bool | None:
    """The kernel's NTP state (adjtimex != TIME_ERROR); None if it cannot be asked."""

    class Timex(ctypes.Structure):
        _fields_ = [("modes", ctypes.c_uint), ("pad", ctypes.c_long * 40)]

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        tx = Timex()
        state = libc.adjtimex(ctypes.byref(tx))
    except (OSError, AttributeError):
        return None
    return None if state < 0 else state != 5  # TIME_ERROR = 5: clock not synchronised


class Daemon:
    def __init__(self, cfg, shell, opts: Options):
        self.cfg = cfg
        self.shell = shell
        self.opts = opts
        self.vehicle = cfg.vehicle
        self.vid = cfg.vehicle.id
        self.rate = float(cfg.can.sample_rate_hz)
        self.processing_failed = asyncio.Event()  # set when processing keeps failing (a critical end)
        self._main: asyncio.Task | None = None  # the task serving (run): what SIGTERM/SIGINT cancels
        self._signalled = False
        self.notifier = Notifier.from_env()
        self.sources: list[FrameSource] = []  # built in run(): the buses, or the recording replayed
        self.source_kind = "replay" if opts.replay else "socketcan"
        self.link = None
        self.outbox = None
        self.queries: QueryExecutor | None = None  # answers the Zenoh queries (outbox pages, raw windows)
        self.fatal: str | None = None
        self.processing_errors = 0
        self.consecutive_errors = 0
        self.restore_info = {"restored": False, "reason": "not tried"}
        self._checkpoint_meta: dict | None = None  # of the restored checkpoint (its epoch: shell/epoch.py)
        self.last_checkpoint_utc = None
        self._latencies: list[float] = []  # per block: its earliest frame's arrival -> core stepped
        self._latencies_last: list[float] = []  # per block: its last tick's arrival -> core stepped
        self._frames_since = 0
        self._pending_raw: list[tuple[int, int, int]] = []  # (alarm seq, first, last sample)
        self._last_active_json = None
        self.first_estimate_published_at = None
        self._first_key: str | None = None
        # the recording a replay plays (see replay_identity): a checkpoint of it resumes after its sample
        self._replay_id = None
        self.pipeline: FramePipeline | None = None  # built by build()
        self.raw: RawRing | None = None  # the last seconds of samples, for raw windows (build())
        self._scale: np.ndarray | None = None  # m/s^2 per count of every channel (build())
        self.t_start = time.monotonic()
        self._clock_sync: bool | None = False
        self._loop_lag = 0.0
        self._health_t, self._health_cpu = self.t_start, sum(os.times()[:2])
        # sample-clock schedules (sample index of the next snapshot / publication / health line)
        self._next_snapshot_si: int | None = None
        self._next_publish_si: int | None = None
        self._next_health_log_si: int | None = None
        self._first_si: int | None = None  # the first sample processed (where those schedules start)
        self._severity: dict[str, str] = {}  # alarm id -> severity last logged (escalations)
        self._alarm_counts: dict[str, int] = {}  # event -> count since start (the exit line)
        self._log_t, self._log_cpu = self.t_start, sum(os.times()[:2])
        self._log_frames = 0  # assembler frames at the last health line
        self._log_si: int | None = None  # sample index at the last health line (first: the first diagnosis)
        self._log_drops: dict[str, int] = {}
        self._log_lat_max = 0.0  # worst block latency since the last health line (s)
        self._log_lat_sum, self._log_lat_n = 0.0, 0
        self._no_link_since: float | None = None
        self._no_link_warned = False

    # -- building -----------------------------------------------------------------------------
    def build(self) -> None:
        """The frame pipeline, the raw-window ring and what they need; no bus, Zenoh session,
        outbox or event loop (so an in-process test can drive :meth:`on_frames` after it)."""
        cfg, d = self.cfg, self.shell.daemon
        self.pipeline = FramePipeline(self._new_processing(), build.assembler(cfg), build.grid(cfg),
                                      on_block=self._on_block, on_diagnosis=self._on_diagnosis)
        self._scale = np.concatenate([self.assembler.codec.layouts[b.name].scale for b in self.vehicle.bogies])
        self.raw = RawRing(self.n_channels, int((d.raw_window_s + 5) * self.rate), self._scale)

    @property
    def assembler(self):
        """The pipeline's tick assembler."""
        return self.pipeline.assembler

    @property
    def n_channels(self) -> int:
        """Acceleration channels of every bogie, the columns of a tick block."""
        return self.assembler.n_channels

    def _new_processing(self) -> Processing:
        factory = self.opts.core_factory
        return build.processing(self.cfg, factory(self.cfg) if factory is not None else None)

    @property
    def processing(self) -> Processing:
        """The pipeline's core, sensor monitor and diagnosis."""
        return self.pipeline.processing

    @processing.setter
    def processing(self, proc: Processing) -> None:
        self.pipeline.processing = proc

    def _warm_up(self) -> float:
        """Build the chain (if not built) and compile or load every numba kernel before READY=1; a
        cold cache is logged, "compiling kernels (first start only)" and each kernel group's
        progress (shell/prime_cache.py, the same warm-up as ``locomon-edge prime-cache``)."""
        from .prime_cache import warm_up

        return warm_up(self, replay=bool(self.opts.replay), say=log.info, status=self.notifier.status)

    def _restore(self) -> None:
        """Load the checkpoint into the chain if it fits this config and core; else start fresh
        and say why (``restore_info``, in health)."""
        got = self._read_checkpoint()
        if got is None:
            return
        state, meta = got
        why = restore_decision(meta, self.cfg.config_hash)
        if why is None:
            try:
                self.processing.load_state_dict(state)
            except Exception as e:  # noqa: BLE001 - any mismatch means: start fresh, say why
                why = f"checkpoint does not fit this core ({type(e).__name__}: {e})"
                self.processing = self._new_processing()
        if why is None:
            self.restore_info = {"restored": True, "reason": None, "sample_index": meta.get("sample_index"),
                                 "written_utc": meta.get("written_utc")}
            log.info("restored checkpoint of sample %s (written %s UTC, software %s)", meta.get("sample_index"),
                     _utc_text(meta.get("written_utc")), meta.get("software_version"))
            self._checkpoint_meta = meta
            self._plan_continuation(meta)
        else:
            self.restore_info = {"restored": False, "reason": why}
            log.warning("starting fresh: %s", why)

    def _read_checkpoint(self) -> tuple[dict, dict] | None:
        """(state, meta) of the checkpoint in the state directory; None (and why in
        ``restore_info``) for ``--fresh``, no checkpoint or one that cannot be read."""
        state_dir = self.shell.daemon.state_dir
        if self.opts.fresh:
            self.restore_info = {"restored": False, "reason": "--fresh"}
            log.info("starting fresh: --fresh given (the checkpoint in %s is ignored)", state_dir)
            return None
        try:
            got = read_checkpoint(state_dir)
        except ValueError as e:
            self.restore_info = {"restored": False, "reason": str(e)}
            log.warning("starting fresh: %s", e)
            return None
        if got is None:
            self.restore_info = {"restored": False, "reason": "no checkpoint"}
            log.info("starting fresh: no checkpoint in %s", state_dir)
        return got

    @staticmethod
    def replay_identity(path) -> dict:
        """What names a recording in a checkpoint: resolved path, size and modification time."""
        p = Path(path).resolve()
        st = p.stat()
        return {"path": str(p), "size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)}

    def _plan_continuation(self, meta: dict) -> None:
        """After a restored checkpoint of sample S the stream continues after S: a replay of the
        checkpoint's own recording resumes after S, anything else continues the sample index
        (:meth:`FramePipeline.plan_continuation <locomon_edge.pipeline.driver.FramePipeline.plan_continuation>`)."""
        si = meta.get("sample_index")
        if si is None or int(si) < 0:
            return
        same = self._replay_id is not None and meta.get("replay") == self._replay_id
        self.pipeline.plan_continuation(int(si), meta.get("written_utc"), same)

    def _reconcile_alarms(self, book) -> int:
        """The outbox is the record of what the depot was told. Alarm events in it that are newer
        than the restored checkpoint (sequence >= the book's next one: raised, updated, cleared
        between the checkpoint and the cut; every event when there is no checkpoint) are applied
        to the alarm book, so a fault raised before the cut is not raised again under a new id
        after it. A resumed replay captures again the raw windows the cut lost (from the samples
        after the checkpoint). Returns the number of events applied."""
        from ..diagnosis.alarms import Alarm

        n0 = book.next_sequence
        applied = 0
        for rec in self.outbox.records((protocol.KIND_ALARM,)):
            ev = (rec.get("payload") or {}).get("event") or {}
            seq = int(ev.get("sequence") or 0)
            if seq < n0 or not ev.get("alarm"):
                continue
            try:
                alarm = Alarm.from_dict(ev["alarm"])
            except (KeyError, TypeError, ValueError) as e:
                log.warning("outbox alarm record %s not applied: %s", rec.get("seq"), e)
                continue
            book.alarms[alarm.id] = alarm
            book.next_sequence = max(book.next_sequence, seq + 1)
            applied += 1
            if ev.get("event") == "raised":
                self._recapture_if_lost(int(rec["seq"]), alarm)
        if applied:
            log.info("%d alarm events newer than the %s applied from the outbox", applied,
                     "checkpoint" if self.restore_info.get("restored") else "(missing) checkpoint")
        return applied

    def _recapture_if_lost(self, seq: int, alarm) -> None:
        """A resumed replay plays again the samples after the checkpoint: the raw window of alarm
        record ``seq`` is captured again if the cut lost it and it reaches past the checkpoint."""
        resume_after = self.pipeline.resume_after
        if resume_after is None:
            return
        d = self.shell.daemon
        first = int(alarm.last_seen.sample_index) - int(d.raw_pre_trigger_s * self.rate)
        last = first + int(d.raw_window_s * self.rate) - 1
        if last > resume_after and self.outbox.read_raw_window(seq) is None:
            self._pending_raw.append((seq, first, last))

    def _resume_alarm_numbering(self) -> None:
        """Alarm ids and event sequence numbers never repeat on a vehicle: after a power cut the
        checkpoint may predate the last alarms (or be missing), but the outbox has them. Unless
        the start is ``--fresh`` (a deliberate new start), the alarm book also takes the state
        of the alarms the outbox knows (:meth:`_reconcile_alarms`)."""
        book = getattr(self.processing.diagnoser, "book", None)
        if book is not None and self.restore_info.get("reason") != "--fresh":
            self._reconcile_alarms(book)
        for a in (book.alarms.values() if book is not None else ()):
            if a.active:  # a rise in its severity after the restart is logged as an escalation
                self._severity[a.id] = a.severity
        if book is None:
            return
        last = self.outbox.last_payload(protocol.KIND_ALARM) or {}  # the high-water mark outlives evicted records
        seq = max(int((last.get("event") or {}).get("sequence") or 0), self.outbox.alarm_sequence_next() - 1)
        if seq >= book.next_sequence:
            log.info("alarm numbering resumes after %d (from the outbox)", seq)
            book.next_sequence = seq + 1

    # -- envelope and time ----------------------------------------------------------------------
    @property
    def epoch(self) -> str:
        """This start's epoch (the outbox's, :mod:`.epoch`); "" before the outbox is open."""
        return self.outbox.epoch if self.outbox is not None else ""

    def envelope(self, kind: str, **body) -> dict:
        return protocol.envelope(kind, __version__, self.cfg.config_hash, self.vid, epoch=self.epoch, **body)

    def utc_of(self, sample_index: int) -> float | None:
        return self.pipeline.utc_of(sample_index)

    # -- the 1 kHz path ---------------------------------------------------------------------------
    def on_frames(self, batch, expected_bogie, arrival: tuple[float, float] | None = None) -> None:
        """Handler of every source (loop thread): assemble, step the core, diagnose on sample time.

        ``arrival`` = (a0, k): frame i arrived at ``a0 + k * timestamp[i]`` (``time.monotonic``;
        see :mod:`.sources`); None = now. The latency of a block is measured from its earliest
        frame's arrival to the core state that includes it (``latency_ms`` in health)."""
        if arrival is None:
            arrival = (time.monotonic(), 0.0)
        self._frames_since += len(batch)
        try:
            self.pipeline.push(batch, expected_bogie, arrival, time.time())
            if self._pending_raw:
                self._capture_raw()
            if self.first_estimate_published_at is None and self.link is not None and self.processing.sample_index >= 0:
                self._publish_first_estimates()
            self.consecutive_errors = 0
        except Exception:  # noqa: BLE001 - supervised: count, log, and give up if it persists
            self.processing_errors += 1
            self.consecutive_errors += 1
            log.exception("processing failed (%d in a row)", self.consecutive_errors)
            if self.consecutive_errors >= 50:
                self.fatal = "processing keeps failing"
                self.processing_failed.set()

    def _on_block(self, blk, first: int, last: int) -> None:
        """The pipeline stepped the core on ``blk`` (samples first..last): keep its samples for raw
        windows and, for blocks of frames that arrived (not the end-of-recording tail), the latency."""
        self.raw.add(blk)
        if self._first_si is None:
            self._first_si = first
        if self.pipeline.flushing:
            return
        now = time.monotonic()
        a, a_last = self.assembler.arrival_span(first, last)
        if a < now + 1.0:  # inf: no frame in the block (bridged only)
            self._latencies.append(now - a)
            self._log_lat_max = max(self._log_lat_max, now - a)
            self._log_lat_sum += now - a
            self._log_lat_n += 1
            if a_last < now + 1.0:
                self._latencies_last.append(now - a_last)

    def _on_diagnosis(self, events: list) -> None:
        """The pipeline diagnosed: publish the alarm events (outbox first) and the active alarms;
        then what runs on the sample clock (the diagnosis instants are the same samples at any
        replay speed): the snapshot, in a replay the estimates, and in a replay the health line."""
        for ev in events:
            self._publish_event(ev)
        if events:
            self._publish_active()
        si = self.processing.sample_index
        if self._log_si is None:
            self._log_si = si  # the health line's first period starts at the first diagnosis
        if self._sample_due("_next_snapshot_si", si, self.shell.outbox.snapshot_interval_s):
            self.snapshot()
        if self.opts.replay and self.link is not None:
            if self._sample_due("_next_publish_si", si, self.shell.daemon.publish_interval_ms / 1000):
                self.publish_estimates()
            if self.opts.health_log_s > 0 and self._sample_due("_next_health_log_si", si, self.opts.health_log_s):
                self.log_health()

    def _sample_due(self, attr: str, si: int, period_s: float) -> bool:
        """True when sample ``si`` has reached the next multiple of ``period_s`` of samples held in
        ``attr`` (which then moves on to the multiple after ``si``). The schedule starts at the
        first sample processed, so the first one is due one period of samples after it."""
        n = max(1, int(round(period_s * self.rate)))
        nxt = getattr(self, attr)
        if nxt is None:
            base = self._first_si if self._first_si is not None else si
            nxt = (base // n + 1) * n
            setattr(self, attr, nxt)
        if si < nxt:
            return False
        setattr(self, attr, (si // n + 1) * n)
        return True

    def _publish_event(self, ev) -> None:
        body = ev.to_dict() if hasattr(ev, "to_dict") else dict(ev)
        self._log_alarm_event(body)
        payload = self.envelope(protocol.PAYLOAD_ALARM_EVENT, event=body, sample_index=self.processing.sample_index,
                                utc=self.utc_of(self.processing.sample_index))
        seq = self.outbox.append(protocol.KIND_ALARM, protocol.ALARM_EVENTS, payload, self.processing.sample_index)
        if self.link is not None:
            # on disk before anyone hears of it: a power cut between the two must not leave the depot
            # with an event the outbox lost (the restarted daemon would raise it again). Alarm events
            # are rare; the wait is one SQLite commit, bounded so a stuck disk cannot stop the cab.
            if not self.outbox.flush(timeout=ALARM_PERSIST_TIMEOUT_S):
                log.warning("alarm event %d published before the outbox confirmed it (writer slow)", seq)
            self.link.put(protocol.ALARM_EVENTS, payload)
        if body.get("event") == "raised":
            d = self.shell.daemon
            trig = int(body.get("alarm", {}).get("last_seen", {}).get("sample_index", self.processing.sample_index))
            first = trig - int(d.raw_pre_trigger_s * self.rate)
            last = first + int(d.raw_window_s * self.rate) - 1
            self._pending_raw.append((seq, first, last))

    def _log_alarm_event(self, body: dict) -> None:
        """One line per alarm event, for the operator: what happened to which alarm (id), how bad
        (severity, and the previous one when it rose) and where (bogie, components)."""
        a = body.get("alarm") or {}
        event, aid, sev = str(body.get("event")), a.get("id"), a.get("severity")
        before = self._severity.get(aid)
        if event == "updated" and before is not None and SEVERITY_RANK.get(sev, 9) < SEVERITY_RANK.get(before, 9):
            event = "escalated"
        self._alarm_counts[event] = self._alarm_counts.get(event, 0) + 1
        if event in ("cleared", "closed"):
            self._severity.pop(aid, None)
        else:
            self._severity[aid] = sev
        extra = ""
        if event == "escalated":
            extra = f" (was {before})"
        elif event == "closed":
            closed = a.get("closed") or {}
            extra = f" action={closed.get('action')}" + (f" note={closed.get('note')!r}" if closed.get("note") else "")
        comps = ",".join(a.get("components") or ()) or "-"
        seen = (a.get("last_seen") or {}).get("sample_index")
        log.info("alarm %s: %s severity=%s%s kind=%s bogie=%s components=%s condition=%s sample=%s",
                 event, aid, sev, extra, a.get("kind"), a.get("bogie") or "-", comps, a.get("condition"),
                 seen if seen is not None else self.processing.sample_index)

    def _publish_active(self) -> None:
        active = [a.to_dict() if hasattr(a, "to_dict") else a for a in self.processing.alarms()]
        text = json.dumps(active, sort_keys=True, default=str)
        if text == self._last_active_json:
            return
        self._last_active_json = text
        if self.link is not None:
            self.link.put(protocol.ALARMS_ACTIVE, self.envelope(protocol.PAYLOAD_ALARMS_ACTIVE, alarms=active,
                                                         sample_index=self.processing.sample_index))

    def _capture_raw(self, force: bool = False) -> None:
        head = self.processing.sample_index
        keep = []
        windows: dict[tuple[int, int], tuple] = {}  # alarms raised together share one copy of their window
        for seq, first, last in self._pending_raw:
            if head < last and not force:
                keep.append((seq, first, last))
                continue
            if (first, last) not in windows:
                # one window (3.5 MB) at a time in the outbox writer, unless the ring is about to
                # overwrite this one: four alarms raised together lifted the peak RSS by 14 MB
                if (windows or getattr(self.outbox, "raw_in_flight", 0)) and not force \
                        and head - first < self.raw.n - 2 * self.rate:
                    keep.append((seq, first, last))
                    continue
                windows[(first, last)] = self.raw.window(first, last)  # int16 counts; -32768 = n/a
            idx, counts = windows[(first, last)]
            meta = {"alarm_seq": seq, "first_sample": first, "last_sample": last, "rate_hz": self.rate,
                    "channels": [c.name for c in self.vehicle.channels_all], "format": "npz",
                    "arrays": {"sample_index": "int64 (n,)", "counts": "int16 (n, channels), -32768 = n/a",
                               "scale_m_s2": "float64 (channels,), value = counts * scale"},
                    "complete": bool(len(idx) == last - first + 1)}
            self.outbox.add_raw_window(seq, first, meta, {"sample_index": idx, "counts": counts,
                                                          "scale_m_s2": self._scale})
        self._pending_raw = keep

    # -- periodic tasks -----------------------------------------------------------------------
    def publish_estimates(self) -> int:
        ests = self.processing.estimates()
        si = self.processing.sample_index
        groups: dict[tuple[str, str], list] = {}
        for e in ests:
            groups.setdefault((e.bogie, e.module), []).append(estimate_dict(e))
        common = {"sample_index": si, "utc": self.utc_of(si), "clock_synchronised": self._clock_sync}
        for (bogie, module), items in sorted(groups.items()):
            self.link.put(protocol.estimates_suffix(bogie, module),
                          self.envelope(protocol.PAYLOAD_ESTIMATES, bogie=bogie, module=module, estimates=items, **common))
        if groups and self.first_estimate_published_at is None:
            self.first_estimate_published_at = time.monotonic()
            log.info("first estimates published %.3f s after start", self.first_estimate_published_at - self.t_start)
        return len(groups)

    def _publish_first_estimates(self) -> None:
        """The first estimates right after the first block, not a publish period later, as soon as a
        subscriber can receive them (a put before the peer's subscription has arrived is lost; the
        periodic task publishes anyway, so without subscribers nothing is held back)."""
        if self._first_key is None:
            ests = self.processing.estimates()
            if not ests:
                return
            self._first_key = protocol.estimates_suffix(ests[0].bogie, ests[0].module)
        if self.link.matched(self._first_key):
            self.publish_estimates()

    def snapshot(self) -> None:
        """The estimates now into the outbox (the depot's trends); on the sample clock (_on_diagnosis)."""
        if self.outbox is None:
            return
        ests = [estimate_dict(e) for e in self.processing.estimates()]
        if not ests:
            return
        si = self.processing.sample_index
        self.outbox.append(protocol.KIND_SNAPSHOT, protocol.ESTIMATES, self.envelope(protocol.PAYLOAD_SNAPSHOT, estimates=ests, sample_index=si,
                                                                  utc=self.utc_of(si)), si)

    def health(self) -> dict:
        now = time.monotonic()
        dt = max(now - self._health_t, 1e-6)
        cpu = os.times()
        cpu_s = cpu.user + cpu.system
        lat, lat_last = self._take_latencies()
        body = {
            "uptime_s": round(now - self.t_start, 3),
            "utc": time.time(),
            "clock_synchronised": self._clock_sync,
            "source": self.source_kind,
            "frame_rate_hz": round(self._frames_since / dt, 1),
            "cpu_pct": round(100.0 * (cpu_s - self._health_cpu) / dt, 2),
            "rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
            # per block since the last heartbeat: its earliest frame's arrival (replay: due time; bus:
            # socket first seen readable) to the core state that includes it (the block's worst frame)
            "latency_ms": lat,
            # the same from the arrival of the block's last tick
            "latency_last_sample_ms": lat_last,
            "loop_lag_ms": round(self._loop_lag * 1e3, 3),
            "assembler": self.assembler.health(),
            "implausible_frames": implausible_frames(self.processing.core),
            "buses": [],
            "sample_index": self.processing.sample_index,
            "bogies": monitored_bogies(self.vehicle),
            "processing_errors": self.processing_errors,
            "sensors": self.processing.sensor_states(),
            "sensor_residual": sensor_residual(self.processing.sensors),
            "outbox": self.outbox.stats() if self.outbox else None,
            "zenoh": {"puts": self.link.puts, "put_errors": self.link.put_errors,
                      "queries_refused": self.queries.refused if self.queries else 0} if self.link else None,
            "checkpoint": {"last_utc": self.last_checkpoint_utc, **self.restore_info},
        }
        for s in self.sources:
            s.add_health(body)
        self._frames_since = 0
        self._health_t = now
        self._health_cpu = cpu_s
        return self.envelope(protocol.PAYLOAD_HEALTH, **body)

    def _take_latencies(self) -> tuple[dict, dict]:
        """The block latencies since the last heartbeat, from the earliest and from the last frame
        (p50, p99, max, n in ms); the lists start again empty."""
        lat = np.array(self._latencies) * 1e3 if self._latencies else np.zeros(0)
        lat_last = np.array(self._latencies_last) * 1e3 if self._latencies_last else np.zeros(0)
        self._latencies, self._latencies_last = [], []
        return _stats_ms(lat), _stats_ms(lat_last)

    async def _every(self, period_s: float, fn, first_delay: float | None = None) -> None:
        await asyncio.sleep(period_s if first_delay is None else first_delay)
        while True:
            try:
                fn()
            except Exception:  # noqa: BLE001 - a transient task logs and goes on
                log.exception("periodic task %s failed", getattr(fn, "__name__", fn))
            await asyncio.sleep(period_s)

    def _health_tick(self) -> None:
        for s in self.sources:
            s.check()
        h = self.health()
        self.link.put(protocol.HEALTH, h)
        self.notifier.status(f"sample {self.processing.sample_index}, {h['frame_rate_hz']} frames/s, "
                             f"cpu {h['cpu_pct']} %")
        self._check_link()
        if not self.opts.replay and self.opts.health_log_s > 0 \
                and time.monotonic() - self._log_t >= self.opts.health_log_s:
            self.log_health()

    def _check_link(self) -> None:
        """Warn once per outage when connect endpoints are configured and no router or peer has
        been reached for ``link_warn_s`` (alarms then wait in the outbox); the link's own events
        log every link that comes up or goes down."""
        if self.link is None or not self.link.connect:
            return
        now = time.monotonic()
        if self.link.n_links():
            self._no_link_since, self._no_link_warned = None, False
            return
        if self._no_link_since is None:
            self._no_link_since = now
        if not self._no_link_warned and now - self._no_link_since >= self.opts.link_warn_s:
            self._no_link_warned = True
            log.warning("zenoh: no router or peer reached for %.0f s (connect %s); retrying, alarm events "
                        "wait in the outbox", now - self._no_link_since, ", ".join(self.link.connect))

    def log_health(self, final: bool = False) -> None:
        """The operator's health line: frames and drops since the last line, CPU, block latency,
        alarms active, outbox records written since start, Zenoh links."""
        now, cpu = time.monotonic(), sum(os.times()[:2])
        dt = max(now - self._log_t, 1e-6)
        asm = self.assembler.health()
        frames = int(asm.get("frames_total", 0))
        drops = {"bad frames": sum(int(v) for v in (asm.get("bad_frames") or {}).values()),
                 "lost ticks": sum(int(b.get("lost_ticks", 0)) for b in (asm.get("bogies") or {}).values())}
        body: dict = {}
        for src in self.sources:
            src.add_health(body)
        # frames the kernel dropped (SO_RXQ_OVFL): per bus entry or as {bus: count}; null = not known
        overflow = [b.get("can_rx_overflow") for b in body.get("buses", []) if isinstance(b, dict)]
        overflow += list((body.get("can_rx_overflow") or {}).values())
        if any(isinstance(v, int) for v in overflow):
            drops["kernel drops"] = sum(v for v in overflow if isinstance(v, int))
        parts = [f"{k} {v - self._log_drops.get(k, 0)}" for k, v in drops.items()]
        lat = (f"latency mean {1e3 * self._log_lat_sum / self._log_lat_n:.1f} ms max {1e3 * self._log_lat_max:.1f} ms"
               if self._log_lat_n else "latency -")
        ob = self.outbox.stats() if self.outbox else {}
        si = self.processing.sample_index
        span = f"{dt:.1f} s"
        if self.opts.replay:  # the period is one of samples: say both
            span = f"{max(0, si - (self._log_si or 0)) / self.rate:.0f} s of recording, {dt:.1f} s wall"
        log.info("health%s: sample %d, %d frames in %s (%s), cpu %.1f %%, %s, %d alarms active, "
                 "outbox %s records written, zenoh %d link(s)", " at exit" if final else "",
                 si, frames - self._log_frames, span, ", ".join(parts),
                 100.0 * (cpu - self._log_cpu) / dt, lat, len(self.processing.alarms()),
                 ob.get("written", "-"), self.link.n_links() if self.link else 0)
        self._log_t, self._log_cpu, self._log_frames, self._log_drops = now, cpu, frames, drops
        self._log_si = max(si, 0)
        self._log_lat_max, self._log_lat_sum, self._log_lat_n = 0.0, 0.0, 0

    async def _lag_monitor(self) -> None:
        period = 0.1
        while True:
            t = time.monotonic()
            await asyncio.sleep(period)
            self._loop_lag = max(0.0, time.monotonic() - t - period)

    async def checkpoint(self) -> None:
        state = self.processing.state_dict()  # consistent copy taken on the loop thread
        state = _copy_arrays(state)
        meta = {"config_hash": self.cfg.config_hash, "software_version": __version__,
                "sample_index": self.processing.sample_index, "utc": self.utc_of(self.processing.sample_index),
                "replay": self._replay_id}
        if self.outbox is not None:  # the sequence numbers handed out so far reach the disk first
            meta.update(epochs.checkpoint_meta(self.outbox))
            await asyncio.to_thread(self.outbox.flush)
        await asyncio.to_thread(write_checkpoint, self.shell.daemon.state_dir, state, meta)
        self.last_checkpoint_utc = time.time()

    async def _checkpoint_loop(self) -> None:
        while True:
            await asyncio.sleep(self.shell.daemon.checkpoint_interval_s)
            try:
                await self.checkpoint()
            except Exception:  # noqa: BLE001
                log.exception("checkpoint failed")

    def publish_alarm_event(self, ev) -> None:
        """An alarm event from outside the diagnosis (the cab's acknowledgement, the depot's close):
        published as the diagnosis's are, with the active alarms after it."""
        self._publish_event(ev)
        self._publish_active()

    # -- run ----------------------------------------------------------------------------------------
    def _make_sources(self) -> list[FrameSource]:
        """The frame sources: the recording to replay, or one SocketCAN bus a bogie."""
        from .sources import ReplaySource, SocketCanSource

        if self.opts.replay:
            return [ReplaySource(self.opts.replay, self.on_frames, build.bus_to_bogie(self.vehicle), self.opts.speed,
                                 with_arrival=True)]
        d = self.shell.daemon
        return [SocketCanSource(self.opts.buses.get(b.name, b.bus), i, self.on_frames, d.max_frames_per_read,
                                d.bus_timeout_ms / 1000, with_arrival=True)
                for i, b in enumerate(self.vehicle.bogies)]

    async def run(self) -> int:
        """Build, warm up and restore; open the outbox, the Zenoh link and the sources; serve until
        SIGTERM/SIGINT, the end of a recording or a fatal error. Everything opened is released on
        any exit path, newest first (one ``AsyncExitStack``): the tasks, the sources, the last
        estimates and health, the link, the last checkpoint, the outbox."""
        loop = asyncio.get_running_loop()
        self._start()
        async with contextlib.AsyncExitStack() as stack:
            try:
                await self._open(stack, loop)
                return await self._serve(stack)
            finally:
                self.notifier.stopping()  # before the stack releases anything

    def _start(self) -> None:
        """Everything before the first resource: the chain built, its kernels warm, the checkpoint
        restored (no bus, session or outbox is open yet)."""
        self.t_start = time.monotonic()
        self._clock_sync = False if self.opts.replay else clock_synchronised()
        self.notifier.status("compiling")
        if self.opts.replay:
            try:
                self._replay_id = self.replay_identity(self.opts.replay)
            except OSError:  # the replay source reports a missing file itself
                self._replay_id = None
        warm = self._warm_up()  # builds the chain first
        log.info("kernels ready in %.2f s", warm)
        freeze_start_up_objects()  # numba's start-up objects out of the collector, before the 1 kHz path
        # LLVM's code pages are needed only to compile or load kernels: out of RSS now (shell/process.py)
        log.info("%.0f MiB of LLVM code unmapped after warm-up", drop_clean_library_pages() / 2**20)
        self._restore()

    async def _open(self, stack: contextlib.AsyncExitStack, loop: asyncio.AbstractEventLoop) -> None:
        """Open the resources in the order they depend on each other, each registered on ``stack``
        so it is released in the reverse order."""
        from .zenoh_link import ZenohLink, zenoh_config

        d, z = self.shell.daemon, self.shell.zenoh
        stack.callback(self._stopped)
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, self._on_signal, sig.name)
            stack.callback(loop.remove_signal_handler, sig)
        d.state_dir.mkdir(parents=True, exist_ok=True)
        self.outbox = await stack.enter_async_context(Outbox(d.state_dir / self.shell.outbox.file, self.shell.outbox))
        book = getattr(self.processing.diagnoser, "book", None)
        if not epochs.settle(self.outbox, self._checkpoint_meta) and book is not None:
            book.reset()
        self._resume_alarm_numbering()
        stack.push_async_callback(self._last_checkpoint)  # needs the chain and the outbox, not the link
        conf = zenoh_config(z.config_file, self.opts.listen, self.opts.connect)
        self.link = stack.enter_context(ZenohLink(conf, f"{z.key_prefix}/{self.vid}", loop))
        self.queries = stack.enter_context(QueryExecutor())  # shut down before the link closes
        ZenohHandlers(self, self.queries).declare(self.link)
        stack.callback(self._last_publication)
        self._health_t, self._health_cpu = time.monotonic(), sum(os.times()[:2])
        self.sources = self._make_sources()
        for src in self.sources:
            stack.enter_context(opened(src, loop))
        self.notifier.ready(f"running ({self.source_kind})")
        log.info("ready in %.2f s (vehicle %s, %s)", time.monotonic() - self.t_start, self.vid,
                 ", ".join(s.describe() for s in self.sources))

    async def _serve(self, stack: contextlib.AsyncExitStack) -> int:
        """Run the task set until a signal cancels this (the main) task or a critical task ends.

        *Critical*: each source's ``run`` and the processing path (``processing_failed``, set when
        the core keeps failing). One that ends ends the daemon: normally at the end of a recording
        (exit 0), with a fatal message and exit 1 when it failed. *Transient*: the watchdog, the
        estimates, health and snapshot publication, the checkpoints and the loop-lag monitor; they
        log their errors and go on. Both sets are cancelled first on the way out."""
        transient = self._start_transient()
        critical = [asyncio.create_task(s.run(), name=f"source {s.describe()}") for s in self.sources]
        critical.append(asyncio.create_task(self.processing_failed.wait(), name="processing"))
        stack.push_async_callback(_cancel, transient + critical)
        self._main = asyncio.current_task()
        try:
            done, _ = await asyncio.wait(critical, return_when=asyncio.FIRST_COMPLETED)
        except asyncio.CancelledError:
            if not self._signalled:
                raise  # cancelled from outside: not ours to swallow
            self._main.uncancel()
            return 1 if self.fatal else 0
        finally:
            self._main = None
        return self._critical_ended(done)

    def _start_transient(self) -> list[asyncio.Task]:
        d = self.shell.daemon
        tasks = [
            asyncio.create_task(self.notifier.watchdog_loop(lambda: self.fatal is None), name="watchdog"),
            asyncio.create_task(self._every(d.health_interval_ms / 1000, self._health_tick), name="health"),
            asyncio.create_task(self._checkpoint_loop(), name="checkpoint"),
            asyncio.create_task(self._lag_monitor(), name="lag"),
        ]
        if not self.opts.replay:  # a replay publishes on the sample clock (_on_diagnosis)
            tasks.append(asyncio.create_task(self._every(d.publish_interval_ms / 1000, self.publish_estimates),
                                             name="estimates"))
        for t in tasks:
            t.add_done_callback(_log_transient_end)
        return tasks

    def _critical_ended(self, done: set[asyncio.Task]) -> int:
        """A critical task ended: a source that failed is fatal (a bad recording's ``LocomonError``
        goes up to the command's one-line message); the end of a recording flushes the chain. A
        recording damaged part-way (:class:`~locomon_edge.frames.RecordingDamaged`) ends like a
        whole one, with the damage logged and exit status 3 (``EXIT_PARTIAL_DATA``)."""
        for t in done:
            exc = None if t.cancelled() else t.exception()
            if isinstance(exc, RecordingDamaged):
                # what was read before the damage is good data: processed, published and
                # checkpointed like the end of a whole recording, and the exit says "partial"
                lost = exc.lost()
                log.error("damaged recording: %s; the %d frames before it were processed; lost after it: %s",
                          exc, exc.frames_read, ", ".join(f"{v} {k}" if v is not None else f"unknown {k}"
                                                          for k, v in lost.items()))
                self.pipeline.flush()
                return EXIT_PARTIAL_DATA
            if isinstance(exc, LocomonError):
                raise exc
            if exc is not None:
                self.fatal = f"{t.get_name()} failed ({type(exc).__name__}: {exc})"
                log.critical("fatal: %s", self.fatal, exc_info=exc)
                return 1
        if self.fatal:
            log.critical("fatal: %s; stopping", self.fatal)
            return 1
        if self.sources and all(s.done for s in self.sources):  # the end of the recording
            self.pipeline.flush()
        return 0

    def _on_signal(self, name: str) -> None:
        """SIGTERM/SIGINT: cancel the main task while it serves; once (a second signal during the
        shutdown is ignored, so it cannot cut the last checkpoint short)."""
        if self._main is None or self._signalled:
            return
        self._signalled = True
        log.info("%s: stopping", name)
        self._main.cancel()

    def _last_publication(self) -> None:
        """At exit, after the sources are closed: the last estimates and health, and the health
        line with the alarm events of the whole run."""
        try:
            self.publish_estimates()
            self.link.put(protocol.HEALTH, self.health())
        except Exception:  # noqa: BLE001
            log.exception("final publish failed")
        try:
            self.log_health(final=True)
            if self._alarm_counts:
                log.info("alarm events since start: %s",
                         ", ".join(f"{n} {ev}" for ev, n in sorted(self._alarm_counts.items())))
        except Exception:  # noqa: BLE001
            log.exception("final health line failed")

    async def _last_checkpoint(self) -> None:
        """At exit: the raw windows still pending, then a checkpoint of the last sample."""
        try:
            self._capture_raw(force=True)
            await self.checkpoint()
        except Exception:  # noqa: BLE001
            log.exception("final checkpoint failed")

    def _stopped(self) -> None:
        self.notifier.close()
        log.info("stopped")


def _log_transient_end(task: asyncio.Task) -> None:
    """A transient task that ended by an error (its own loop logs and goes on; this is the rest)."""
    if not task.cancelled() and task.exception() is not None:
        log.error("task %s ended: %s", task.get_name(), task.exception(), exc_info=task.exception())


async def _cancel(tasks: list[asyncio.Task]) -> None:
    """Cancel ``tasks`` and wait until each has ended (their errors are theirs to log)."""
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


def _utc_text(utc) -> str:
    """A Unix time as ISO 8601 (seconds) for the log; '?' when unknown."""
    try:
        return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(float(utc)))
    except (TypeError, ValueError, OverflowError):
        return "?"


def _stats_ms(lat: np.ndarray) -> dict:
    return {
        "p50": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
        "p99": round(float(np.percentile(lat, 99)), 3) if lat.size else None,
        "max": round(float(lat.max()), 3) if lat.size else None,
        "n": int(lat.size),
    }


def _copy_arrays(obj):
    if isinstance(obj, np.ndarray):
        return obj.copy()
    if isinstance(obj, dict):
        return {k: _copy_arrays(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_copy_arrays(v) for v in obj)
    return obj
