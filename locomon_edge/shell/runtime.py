"""The daemon's asyncio runtime (see :mod:`locomon_edge.shell.daemon` for the command)."""

from __future__ import annotations

import asyncio
import copy
import ctypes
import ctypes.util
import gc
import json
import logging
import os
import resource
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numba import njit

from .. import __version__
from .. import protocol
from ..frames.batch import bus_number
from ..protocol import estimate_dict, implausible_frames
from ..ticks import BlockGrid, TickAssembler, TickBlock, split_at_diagnosis_instants
from .checkpoint import read_checkpoint, restore_decision, write_checkpoint
from .memory import drop_clean_library_pages
from .outbox import Outbox
from .processing import Processing
from .sdnotify import Notifier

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


@njit(cache=True)
def _count(v, scale):
    """The frame's int16 count of value ``v``: clip(rint(v / scale), -32767, 32767); -32768 when
    ``v`` is not finite (not available)."""
    c = v / scale
    if not np.isfinite(c):
        return np.int16(-32768)
    c = np.rint(c)
    if c > 32767.0:
        c = 32767.0
    elif c < -32767.0:
        c = -32767.0
    return np.int16(c)


@njit(cache=True)
def _ring_add(counts, index, scale, sample_index, block_values):
    """counts[i % n] = the int16 counts of block_values[i], index[i % n] = i, for the block's last
    n samples (n = the ring's length)."""
    n = counts.shape[0]
    k = sample_index.shape[0]
    for r in range(max(0, k - n), k):
        i = sample_index[r]
        s = i % n
        index[s] = i
        for j in range(counts.shape[1]):
            counts[s, j] = _count(block_values[r, j], scale[j])


@njit(cache=True)
def _ring_window(counts, index, first, last):
    """(indices, int16 counts) of the samples first..last held in the ring."""
    n = counts.shape[0]
    nc = counts.shape[1]
    k = 0
    for i in range(first, last + 1):
        if index[i % n] == i:
            k += 1
    idx = np.empty(k, np.int64)
    out = np.empty((k, nc), np.int16)
    r = 0
    for i in range(first, last + 1):
        s = i % n
        if index[s] != i:
            continue
        idx[r] = i
        out[r] = counts[s]
        r += 1
    return idx, out


def _counts_numpy(values: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """The plain-numpy twin of :func:`_count` over an array (rows x channels)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        v = values / scale
    fin = np.isfinite(v)
    return np.where(fin, np.clip(np.rint(np.where(fin, v, 0.0)), -32767, 32767), -32768).astype(np.int16)


class RawRing:
    """The last ``ticks`` samples of every channel by sample index, for alarm raw windows.

    Kept as the frames' int16 counts (value = counts x scale, -32768 = not available): half the
    memory of float32 (3.8 MiB for 35 s of 54 channels) and a window is a plain copy. One kernel
    call a block on the 1 kHz path (~20 us a numpy call there when the caches went cold between
    10 ms slices)."""

    def __init__(self, n_channels: int, ticks: int, scale: np.ndarray | None = None):
        self.counts = np.full((ticks, n_channels), -32768, np.int16)
        self.index = np.full(ticks, -1, np.int64)
        self.scale = np.ones(n_channels) if scale is None else np.asarray(scale, np.float64)
        self.n = ticks

    def add(self, block: TickBlock) -> None:
        """Keep the block's samples."""
        if block.values.dtype == np.float64 and block.sample_index.dtype == np.int64:
            _ring_add(self.counts, self.index, self.scale, block.sample_index, block.values)
        else:
            self.add_numpy(block)

    def add_numpy(self, block: TickBlock) -> None:
        """The plain-numpy twin of :meth:`add`."""
        idx = block.sample_index[-self.n :]
        k = len(idx)
        if k == 0:
            return
        slots = idx % self.n
        self.counts[slots] = _counts_numpy(np.asarray(block.values[-self.n :], np.float64), self.scale)
        self.index[slots] = idx

    def window(self, first: int, last: int) -> tuple[np.ndarray, np.ndarray]:
        """(sample_index, int16 counts) of the samples of [first, last] still in the ring (one
        kernel pass: no event-loop stall at an alarm capture)."""
        if last < first:
            return np.zeros(0, np.int64), np.empty((0, self.counts.shape[1]), np.int16)
        return _ring_window(self.counts, self.index, int(first), int(last))

    def window_numpy(self, first: int, last: int) -> tuple[np.ndarray, np.ndarray]:
        """The plain-numpy twin of :meth:`window`."""
        want = np.arange(first, last + 1)
        slots = want % self.n
        ok = self.index[slots] == want
        return want[ok], self.counts[slots[ok]]


class Daemon:
    def __init__(self, cfg, shell, opts: Options):
        self.cfg = cfg
        self.shell = shell
        self.opts = opts
        self.vehicle = cfg.vehicle
        self.vid = cfg.vehicle.id
        self.rate = float(cfg.can.sample_rate_hz)
        self.stop_event: asyncio.Event | None = None
        self.notifier = Notifier.from_env()
        self.sources = []
        self.replay = None
        self.link = None
        self.outbox = None
        self.fatal: str | None = None
        self.processing_errors = 0
        self.consecutive_errors = 0
        self.restore_info = {"restored": False, "reason": "not tried"}
        self.last_checkpoint_utc = None
        self._latencies: list[float] = []  # per block: its earliest frame's arrival -> core stepped
        self._latencies_last: list[float] = []  # per block: its last tick's arrival -> core stepped
        self._frames_since = 0
        self._pending_raw: list[tuple[int, int, int]] = []  # (alarm seq, first, last sample)
        self._last_active_json = None
        self.first_estimate_published_at = None
        self._first_key: str | None = None
        # continuing after a restart (see _plan_continuation): the replay of the checkpoint's own
        # recording drops the ticks up to its sample index; live frames get an index offset
        self._replay_id = None
        self._resume_after: int | None = None
        self._index_floor: tuple[int, float | None] | None = None
        self._index_offset = 0
        self._first_block = True

    # -- building -----------------------------------------------------------------------------
    def _build(self) -> None:
        cfg, d = self.cfg, self.shell.daemon
        self.assembler = TickAssembler.from_config(cfg)
        self.grid = BlockGrid.from_config(cfg)
        self.codec = self.assembler.codec
        factory = self.opts.core_factory
        core = factory(cfg) if factory is not None else None
        self.processing = Processing(cfg, core=core)
        self.n_channels = self.assembler.n_channels
        self._scale = np.concatenate([self.codec.layouts[b.name].scale for b in self.vehicle.bogies])
        self.raw = RawRing(self.n_channels, int((d.raw_window_s + 5) * self.rate), self._scale)

    def _warm_up(self) -> float:
        """Compile or load every numba kernel on throwaway objects before READY=1."""
        t0 = time.perf_counter()
        self.assembler.warm_up()
        factory = self.opts.core_factory
        if factory is not None:
            probe = Processing(self.cfg, core=factory(self.cfg))
        else:  # a deep copy of the fresh chain (40 ms) instead of building a second one (0.3 s); the
            # kernels are module-level, so the copy warms the ones the real chain calls
            probe = copy.deepcopy(self.processing)
        n, nb = 64, len(self.vehicle.bogies)
        block = TickBlock(np.arange(n, dtype=np.int64), np.zeros((n, self.n_channels)),
                          np.ones((n, nb), bool), np.zeros((n, nb), np.uint8), True)
        probe.step(block)
        probe.estimates()
        probe.diagnose()
        ring = RawRing(self.n_channels, 8, self._scale)  # its kernels
        ring.add(block)
        ring.window(0, 3)
        return time.perf_counter() - t0

    def _restore(self) -> None:
        state_dir = self.shell.daemon.state_dir
        if self.opts.fresh:
            self.restore_info = {"restored": False, "reason": "--fresh"}
            return
        try:
            got = read_checkpoint(state_dir)
        except ValueError as e:
            self.restore_info = {"restored": False, "reason": str(e)}
            log.warning("starting fresh: %s", e)
            return
        if got is None:
            self.restore_info = {"restored": False, "reason": "no checkpoint"}
            log.info("starting fresh: no checkpoint in %s", state_dir)
            return
        state, meta = got
        why = restore_decision(meta, self.cfg.config_hash)
        if why is None:
            try:
                self.processing.load_state_dict(state)
            except Exception as e:  # noqa: BLE001 - any mismatch means: start fresh, say why
                why = f"checkpoint does not fit this core ({type(e).__name__}: {e})"
                factory = self.opts.core_factory
                self.processing = Processing(self.cfg, core=factory(self.cfg) if factory is not None else None)
        if why is None:
            self.restore_info = {"restored": True, "reason": None, "sample_index": meta.get("sample_index"),
                                 "written_utc": meta.get("written_utc")}
            log.info("restored checkpoint of sample %s", meta.get("sample_index"))
            self._plan_continuation(meta)
        else:
            self.restore_info = {"restored": False, "reason": why}
            log.warning("starting fresh: %s", why)

    @staticmethod
    def replay_identity(path) -> dict:
        """What names a recording in a checkpoint: resolved path, size and modification time."""
        p = Path(path).resolve()
        st = p.stat()
        return {"path": str(p), "size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)}

    def _plan_continuation(self, meta: dict) -> None:
        """After a restored checkpoint of sample S the stream continues after S.

        Replay of the recording the checkpoint was made from (same path, size, mtime): the ticks up
        to S are dropped (they are in the restored state) and, when the first kept tick is S + 1,
        the block is not a reset, so the filters continue from their checkpointed state: a run
        killed and restarted any number of times ends where an uninterrupted one does. Live (or
        another recording): the 16-bit counters restart the assembler's index near 0, so the
        first frame's index is moved by a multiple of 2^16 to the one nearest to S plus the
        downtime (system clock; at least S + 1): indices never go back after a power cut."""
        si = meta.get("sample_index")
        if si is None or int(si) < 0:
            return
        si = int(si)
        # the diagnosis instants go on from S (Processing starts counting at its first block)
        self.processing.sample_index = si
        self.processing.due()
        if self._replay_id is not None and meta.get("replay") == self._replay_id:
            self._resume_after = si
            log.info("replay resumes after sample %d (the checkpoint's)", si)
        else:
            self._index_floor = (si, meta.get("written_utc"))

    def _choose_index_offset(self, head: int) -> None:
        floor, written = self._index_floor
        self._index_floor = None
        gap = 1
        if written is not None:
            gap = max(1, int(round((time.time() - float(written)) * self.rate)))
        want = floor + gap
        off = int(round((want - head) / 65536.0)) * 65536
        while head + off <= floor:
            off += 65536
        self._index_offset = off
        log.info("sample index continues after %d: counters offset by %d (%d x 2^16)", floor, off, off // 65536)

    def _continue_index(self, blocks: list) -> list:
        """Apply the restart continuation (see :meth:`_plan_continuation`) to assembled blocks."""
        out = []
        for b in blocks:
            first_ever, self._first_block = self._first_block, False
            if self._index_offset:
                b = TickBlock(b.sample_index + self._index_offset, b.values, b.valid, b.status, b.reset)
            if self._resume_after is not None:
                s = self._resume_after
                keep = b.sample_index > s
                if not keep.any():
                    continue
                k0 = int(np.argmax(keep))
                reset = b.reset
                if k0 > 0 or first_ever:  # the block's reset flag is about a start already processed (or ours)
                    reset = int(b.sample_index[k0]) != s + 1
                b = TickBlock(b.sample_index[k0:], b.values[k0:], b.valid[k0:], b.status[k0:], bool(reset))
                self._resume_after = None
            out.append(b)
        return out

    def _reconcile_alarms(self, book) -> int:
        """The outbox is the record of what the depot was told. Alarm events in it that are newer
        than the restored checkpoint (sequence >= the book's next one: raised, updated, cleared
        between the checkpoint and the cut; every event when there is no checkpoint) are applied
        to the alarm book, so a fault raised before the cut is not raised again under a new id
        after it. A resumed replay captures again the raw windows the cut lost (from the samples
        after the checkpoint). Returns the number of events applied."""
        from ..diagnosis.alarms import Alarm

        n0 = book.next_sequence
        frm, applied = 0, 0
        while True:
            page = self.outbox.read_page(frm, None, (protocol.KIND_ALARM,))
            for rec in page["records"]:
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
                if ev.get("event") == "raised" and self._resume_after is not None:
                    d = self.shell.daemon
                    first = int(alarm.last_seen.sample_index) - int(d.raw_pre_trigger_s * self.rate)
                    last = first + int(d.raw_window_s * self.rate) - 1
                    if last > self._resume_after and self.outbox.read_raw_window(int(rec["seq"])) is None:
                        self._pending_raw.append((int(rec["seq"]), first, last))
            if not page["more"]:
                break
            frm = page["next"]
        if applied:
            log.info("%d alarm events newer than the %s applied from the outbox", applied,
                     "checkpoint" if self.restore_info.get("restored") else "(missing) checkpoint")
        return applied

    def _resume_alarm_numbering(self) -> None:
        """Alarm ids and event sequence numbers never repeat on a vehicle: after a power cut the
        checkpoint may predate the last alarms (or be missing), but the outbox has them. Unless
        the start is ``--fresh`` (a deliberate new start), the alarm book also takes the state
        of the alarms the outbox knows (:meth:`_reconcile_alarms`)."""
        book = getattr(self.processing.diagnoser, "book", None)
        if book is not None and self.restore_info.get("reason") != "--fresh":
            self._reconcile_alarms(book)
        last = self.outbox.last_payload(protocol.KIND_ALARM)
        if book is None or not last:
            return
        seq = int((last.get("event") or {}).get("sequence") or 0)
        if seq >= book.next_sequence:
            log.info("alarm numbering resumes after %d (from the outbox)", seq)
            book.next_sequence = seq + 1

    # -- envelope and time ----------------------------------------------------------------------
    def envelope(self, kind: str, **body) -> dict:
        return protocol.envelope(kind, __version__, self.cfg.config_hash, self.vid, **body)

    def utc_of(self, sample_index: int) -> float | None:
        if self._utc_anchor is None:
            return None
        idx0, t0 = self._utc_anchor
        return t0 + (sample_index - idx0) / self.rate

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
            asm = self.assembler
            blocks = asm.push(batch, expected_bogie, arrival)
            head = asm.pushed_head if len(batch) else asm.head_index
            if head is not None:
                if self._index_floor is not None:
                    self._choose_index_offset(head)
                head += self._index_offset
                if self._utc_anchor is None:
                    self._utc_anchor = (head, float(batch.timestamp.max()))
            if blocks and (self._resume_after is not None or self._index_offset):
                blocks = self._continue_index(blocks)
            blocks = self.grid.push(blocks)
            if blocks:
                proc, lat, lat_last = self.processing, self._latencies, self._latencies_last
                for blk, first, last in self._at_diagnosis_instants(blocks):
                    if blk.reset:
                        self._utc_anchor = (head, float(batch.timestamp.max()))
                    proc.step(blk)
                    self.raw.add(blk)
                    now = time.monotonic()
                    a, a_last = asm.arrival_span(first, last)
                    if a < now + 1.0:  # inf: no frame in the block (bridged only)
                        lat.append(now - a)
                        if a_last < now + 1.0:
                            lat_last.append(now - a_last)
                    if proc.due():
                        self._diagnose()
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
                self.stop_event.set()

    def _at_diagnosis_instants(self, blocks):
        """Blocks cut at the diagnosis instants, so that a block merged from several grid cells
        (a backlog, a max-speed replay) is diagnosed at the same samples as live frames are. A
        block that cannot hold an instant before its last tick (instant m lies in
        [m * interval, m * interval + grid - 1]) is passed as it is. Yields (block, first index,
        last index)."""
        iv, gr = self.processing.interval, self.grid.ticks
        out = []
        for blk in blocks:
            idx = blk.sample_index
            first, last = int(idx[0]), int(idx[-1])
            if iv <= 0 or (last - 1) // iv < -(-(first - gr + 1) // iv):
                out.append((blk, first, last))
            else:
                out.extend((b, int(b.sample_index[0]), int(b.sample_index[-1]))
                           for b in split_at_diagnosis_instants(blk, iv, gr))
        return out

    def _diagnose(self) -> None:
        si = self.processing.sample_index
        events = self.processing.diagnose(utc=self.utc_of(si))
        for ev in events:
            self._publish_event(ev)
        if events:
            self._publish_active()

    def _publish_event(self, ev) -> None:
        body = ev.to_dict() if hasattr(ev, "to_dict") else dict(ev)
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
        lat = np.array(self._latencies) * 1e3 if self._latencies else np.zeros(0)
        lat_last = np.array(self._latencies_last) * 1e3 if self._latencies_last else np.zeros(0)
        self._latencies, self._latencies_last = [], []
        body = {
            "uptime_s": round(now - self.t_start, 3),
            "utc": time.time(),
            "clock_synchronised": self._clock_sync,
            "source": "replay" if self.opts.replay else "socketcan",
            "frame_rate_hz": round(self._frames_since / dt, 1),
            "cpu_pct": round(100.0 * (cpu_s - self._health_cpu) / dt, 2),
            "rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
            # per block since the last heartbeat: its earliest frame's arrival (replay: due time; bus:
            # socket first seen readable) to the core state that includes it (the block's worst frame)
            "latency_ms": _stats_ms(lat),
            # the same from the arrival of the block's last tick (the figure before 2026-12-13)
            "latency_last_sample_ms": _stats_ms(lat_last),
            "loop_lag_ms": round(self._loop_lag * 1e3, 3),
            "assembler": self.assembler.health(),
            "implausible_frames": implausible_frames(self.processing.core),
            "buses": [s.health() for s in self.sources],
            "sample_index": self.processing.sample_index,
            "processing_errors": self.processing_errors,
            "sensors": self.processing.sensor_states(),
            "outbox": self.outbox.stats() if self.outbox else None,
            "zenoh": {"puts": self.link.puts, "put_errors": self.link.put_errors} if self.link else None,
            "checkpoint": {"last_utc": self.last_checkpoint_utc, **self.restore_info},
        }
        if self.replay is not None:
            body["replay"] = {"frames": self.replay.frames, "lag_s": round(self.replay.lag_s, 3),
                              "done": self.replay.done}
        self._frames_since = 0
        self._health_t = now
        self._health_cpu = cpu_s
        return self.envelope(protocol.PAYLOAD_HEALTH, **body)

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
        await asyncio.to_thread(write_checkpoint, self.shell.daemon.state_dir, state, meta)
        self.last_checkpoint_utc = time.time()

    async def _checkpoint_loop(self) -> None:
        while True:
            await asyncio.sleep(self.shell.daemon.checkpoint_interval_s)
            try:
                await self.checkpoint()
            except Exception:  # noqa: BLE001
                log.exception("checkpoint failed")

    # -- Zenoh queries and commands ---------------------------------------------------------
    def _on_outbox_query(self, query) -> None:
        asyncio.get_running_loop().run_in_executor(None, self._answer_outbox, query)

    def _answer_outbox(self, query) -> None:
        try:
            params = query.parameters
            frm = int(params.get("from") or 0)
            limit = int(params.get("limit") or self.shell.outbox.page_size)
            kinds = tuple(k for k in (params.get("kind") or "").split(",") if k) or None
            page = self.outbox.read_page(frm, limit, kinds)
            query.reply(self.link.key(protocol.OUTBOX),
                        json.dumps(self.envelope(protocol.PAYLOAD_OUTBOX_PAGE, **page), separators=(",", ":")).encode())
        except Exception as e:  # noqa: BLE001 - a bad query gets an error reply, never a crash
            try:
                query.reply_err(f"bad outbox query: {e}".encode())
            except Exception:  # noqa: BLE001
                pass
        finally:
            query.drop()

    def _on_raw_query(self, query) -> None:
        asyncio.get_running_loop().run_in_executor(None, self._answer_raw, query)

    def _answer_raw(self, query) -> None:
        try:
            seq = int(str(query.key_expr).rsplit("/", 1)[-1])
            got = self.outbox.read_raw_window(seq)
            if got is None:
                query.reply_err(f"no raw window for alarm {seq}".encode())
            else:
                meta, data = got
                query.reply(self.link.key(protocol.raw_suffix(seq)), data, attachment=json.dumps(meta).encode())
        except Exception as e:  # noqa: BLE001
            try:
                query.reply_err(f"bad raw query: {e}".encode())
            except Exception:  # noqa: BLE001
                pass
        finally:
            query.drop()

    def _on_outbox_ack(self, sample) -> None:
        try:
            upto = int(json.loads(sample.payload.to_bytes())["upto"])
        except (ValueError, KeyError, TypeError) as e:
            log.warning("ignoring bad outbox ack: %s", e)
            return
        self.outbox.ack(upto)

    def _on_alarm_ack(self, sample) -> None:
        try:
            alarm_id = str(json.loads(sample.payload.to_bytes())["alarm_id"])
        except (ValueError, KeyError, TypeError) as e:
            log.warning("ignoring bad alarm acknowledgement: %s", e)
            return
        ev = self.processing.acknowledge(alarm_id, utc=time.time())
        if ev is not None:
            self._publish_event(ev)
            self._publish_active()

    def _on_alarm_close(self, sample) -> None:
        try:
            body = json.loads(sample.payload.to_bytes())
            alarm_id, action = str(body["alarm_id"]), str(body["action"])
            note = str(body.get("note", ""))
        except (ValueError, KeyError, TypeError) as e:
            log.warning("ignoring bad alarm close: %s", e)
            return
        ev = self.processing.close(alarm_id, action, note, utc=time.time())
        if ev is not None:
            self._publish_event(ev)
            self._publish_active()

    # -- run ----------------------------------------------------------------------------------------
    async def run(self) -> int:
        from .sources import ReplaySource, SocketCanSource
        from .zenoh_link import ZenohLink, zenoh_config

        loop = asyncio.get_running_loop()
        self.t_start = time.monotonic()
        self.stop_event = asyncio.Event()
        self._utc_anchor = None
        self._loop_lag = 0.0
        self._clock_sync = False if self.opts.replay else clock_synchronised()
        self.notifier.status("compiling")
        if self.opts.replay:
            try:
                self._replay_id = self.replay_identity(self.opts.replay)
            except OSError:  # the replay source reports a missing file itself
                self._replay_id = None
        self._build()
        warm = self._warm_up()
        log.info("kernels ready in %.2f s", warm)
        gc.collect()
        gc.freeze()  # numba's ~100k start-up objects out of the collector: no 50-ms gen-2 passes on the 1 kHz path
        # LLVM's code pages (66 MiB) are needed only to compile or load kernels: out of RSS now (shell/memory.py)
        log.info("%.0f MiB of LLVM code unmapped after warm-up", drop_clean_library_pages() / 2**20)
        self._restore()
        d, z = self.shell.daemon, self.shell.zenoh
        d.state_dir.mkdir(parents=True, exist_ok=True)
        self.outbox = Outbox(d.state_dir / self.shell.outbox.file, self.shell.outbox)
        self._resume_alarm_numbering()
        tasks: list[asyncio.Task] = []
        try:
            conf = zenoh_config(z.config_file, self.opts.listen, self.opts.connect)
            self.link = ZenohLink(conf, f"{z.key_prefix}/{self.vid}", loop)
            self.link.declare_queryable(protocol.OUTBOX, self._on_outbox_query)
            self.link.declare_queryable(protocol.RAW_ANY, self._on_raw_query)
            self.link.declare_subscriber(protocol.OUTBOX_ACK, self._on_outbox_ack)
            self.link.declare_subscriber(protocol.ALARM_ACK, self._on_alarm_ack)
            self.link.declare_subscriber(protocol.ALARM_CLOSE, self._on_alarm_close)
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.add_signal_handler(sig, self.stop_event.set)
            self._health_t, self._health_cpu = time.monotonic(), sum(os.times()[:2])
            if self.opts.replay:
                bus_to_bogie = {bus_number(b.bus): i for i, b in enumerate(self.vehicle.bogies)}
                self.replay = ReplaySource(self.opts.replay, self.on_frames, bus_to_bogie, self.opts.speed,
                                           with_arrival=True)
            else:
                for i, b in enumerate(self.vehicle.bogies):
                    iface = self.opts.buses.get(b.name, b.bus)
                    src = SocketCanSource(iface, i, self.on_frames, d.max_frames_per_read, d.bus_timeout_ms / 1000,
                                          with_arrival=True)
                    src.open(loop)
                    self.sources.append(src)
            self.notifier.ready(f"running ({'replay' if self.replay else 'socketcan'})")
            log.info("ready in %.2f s (vehicle %s, %s)", time.monotonic() - self.t_start, self.vid,
                     f"replay {self.opts.replay}" if self.replay else ", ".join(s.iface for s in self.sources))
            tasks = [
                asyncio.create_task(self.notifier.watchdog_loop(lambda: self.fatal is None), name="watchdog"),
                asyncio.create_task(self._every(d.publish_interval_ms / 1000, self.publish_estimates), name="estimates"),
                asyncio.create_task(self._every(d.health_interval_ms / 1000, self._health_tick), name="health"),
                asyncio.create_task(self._every(self.shell.outbox.snapshot_interval_s, self.snapshot), name="snapshot"),
                asyncio.create_task(self._checkpoint_loop(), name="checkpoint"),
                asyncio.create_task(self._lag_monitor(), name="lag"),
            ]
            stop_wait = asyncio.create_task(self.stop_event.wait())
            waits = [stop_wait]
            if self.replay is not None:
                replay_task = asyncio.create_task(self.replay.run(), name="replay")
                waits.append(replay_task)
            done, _ = await asyncio.wait(waits, return_when=asyncio.FIRST_COMPLETED)
            for t in done:
                if t is not stop_wait and t.exception() is not None:
                    raise t.exception()
            if self.replay is not None and self.replay.done:
                tail = self.assembler.flush()
                if self._resume_after is not None or self._index_offset:
                    tail = self._continue_index(tail)
                for blk, _, _ in self._at_diagnosis_instants(self.grid.push(tail) + self.grid.flush()):
                    self.processing.step(blk)
                    self.raw.add(blk)
                    if self.processing.due():
                        self._diagnose()
                self._diagnose()
            return 1 if self.fatal else 0
        finally:
            self.notifier.stopping()
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            for s in self.sources:
                s.close()
            try:
                if self.link is not None:
                    self.publish_estimates()
                    self.link.put(protocol.HEALTH, self.health())
            except Exception:  # noqa: BLE001
                log.exception("final publish failed")
            try:
                self._capture_raw(force=True)
                await self.checkpoint()
            except Exception:  # noqa: BLE001
                log.exception("final checkpoint failed")
            if self.outbox is not None:
                await asyncio.to_thread(self.outbox.close)
            if self.link is not None:
                self.link.close()
            self.notifier.close()
            log.info("stopped")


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
