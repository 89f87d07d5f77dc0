"""Frame fuzzing: random and mutated CAN frames interleaved with a valid recording, through the
daemon's own path (raw SocketCAN structs -> FrameBatch -> TickAssembler -> BlockGrid -> Processing).

    python tools/fuzz_frames.py RECORDING.blf [--junk 1000000] [--seed 1] [--json OUT.json]

Two runs besides the clean one, both seeded:

- **rejected junk** (``reject_kinds``): frames that must fail the framing, length or CRC checks
  (error and remote frames, unknown and extended ids, wrong length, classic CAN with a right id,
  right frame on the wrong bus, random payloads, bit flips of valid frames). Every one must be
  counted by reason in ``TickAssembler.health()["bad_frames"]`` (what the daemon publishes in
  health) and the estimates and alarm events must equal the clean run's exactly.
- **implausible** (``implausible_kinds``): well-formed frames with a valid CRC whose content is
  wrong (counter jumps, duplicates, saturated and absurd values, "not available" codes,
  concentrator-fault status). Reported: what the assembler counted, what the core's plausibility
  check counted by reason (the health topic's ``implausible_frames``:
  :func:`locomon_edge.shell.runtime.implausible_frames`), the largest estimate change against the
  clean run, and which sensor or suspension alarms they caused.

The junk is built as ``struct can(fd)_frame`` buffers (72 bytes FD, 16 bytes classic, mixed) and
parsed by :func:`locomon_edge.shell.sources.parse_raw_frames`, the live reader's parser.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from locomon_edge.frames import FLAG_ERROR, FLAG_EXTENDED, FLAG_REMOTE, FrameBatch
from locomon_edge.frames import CRC_OFFSET, RAW_FULL_SCALE, RAW_NOT_AVAILABLE, Status, frame_crc

REJECT_KINDS = {
    # kind: the reason the assembler must count it under
    "error_frame": "error_frame",
    "remote_frame": "remote_frame",
    "unknown_id": "unknown_id",
    "extended_id": "unknown_id",
    "short_fd": "length",
    "classic": "length",
    "wrong_bus": "wrong_bus",
    "random_payload": "crc",
    "bit_flip": "crc",
    "crc_of_other_id": "crc",
}
IMPLAUSIBLE_KINDS = ("counter_jump", "duplicate", "saturated", "absurd", "not_available", "concentrator_fault")

CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000


# ----------------------------------------------------------------------------------------
# the daemon's chain, synchronous


@dataclass
class RunResult:
    estimates: list
    events: list = field(default_factory=list)
    health: dict = field(default_factory=dict)
    sensor_faults: dict = field(default_factory=dict)
    seconds: float = 0.0
    frames: int = 0
    processing: object = None

    def estimate_table(self) -> dict:
        return {(e.bogie, e.module, e.name): e for e in self.estimates}

    def alarm_keys(self) -> list:
        out = []
        for ev in self.events:
            d = ev.to_dict() if hasattr(ev, "to_dict") else dict(ev)
            a = d.get("alarm", {})
            out.append((d.get("event"), a.get("kind"), tuple(a.get("components") or ()), a.get("condition")))
        return out


class Chain:
    """The daemon's chain without the loop (:class:`~locomon_edge.pipeline.FramePipeline` built as
    the daemon builds it): assembler -> grid -> cuts at the diagnosis instants -> processing,
    diagnosis on sample time."""

    def __init__(self, cfg, diagnose: bool = True, processing=None):
        from locomon_edge.pipeline import build

        self.cfg = cfg
        self.processing = processing or build.processing(cfg, diagnose=diagnose)
        self.pipeline = build.pipeline(cfg, self.processing, on_block=self._stepped)
        self.assembler = self.pipeline.assembler
        self.grid = self.pipeline.grid
        self.bus_to_bogie = build.bus_to_bogie(cfg.vehicle)
        self.events = self.pipeline.events
        self.blocks = 0
        self.resets = 0
        self.on_block = None  # optional callback(block) after each step

    def expected(self, channel: np.ndarray) -> np.ndarray:
        from locomon_edge.pipeline import expected_bogie

        return expected_bogie(channel, self.bus_to_bogie)

    def _stepped(self, blk, first: int, last: int) -> None:
        self.blocks += 1
        self.resets += int(blk.reset)
        if self.on_block is not None:
            self.on_block(blk)

    def push(self, batch: FrameBatch) -> None:
        self.pipeline.push(batch, self.expected(batch.channel))

    def finish(self) -> None:
        self.pipeline.flush()

    def result(self, seconds: float = 0.0, frames: int = 0) -> RunResult:
        rep = self.processing.report
        return RunResult(self.processing.estimates(), list(self.events), self.assembler.health(),
                         dict(rep.faults) if rep is not None else {}, seconds, frames, self.processing)


def run_chain(cfg, batch: FrameBatch, batch_size: int = 512, diagnose: bool = True, edges=None) -> RunResult:
    """Feed ``batch`` (arrival order) in slices of ``batch_size`` frames, as the replay source
    does, or cut at ``edges`` (frame positions where a new slice starts)."""
    chain = Chain(cfg, diagnose=diagnose)
    t0 = time.perf_counter()
    if edges is None:
        edges = np.arange(batch_size, len(batch), batch_size)
    bounds = [0, *[int(e) for e in edges], len(batch)]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b > a:
            chain.push(batch.take(slice(a, b)))
    chain.finish()
    return chain.result(time.perf_counter() - t0, len(batch))


# ----------------------------------------------------------------------------------------
# junk


def _raw_structs(can_id: np.ndarray, length: np.ndarray, data: np.ndarray) -> np.ndarray:
    """(n, 72) uint8 ``struct canfd_frame`` buffers (classic frames use the first 16 bytes)."""
    n = len(can_id)
    buf = np.zeros((n, 72), np.uint8)
    buf[:, 0:4] = np.asarray(can_id, "<u4").reshape(n, 1).view(np.uint8)
    buf[:, 4] = length
    buf[:, 8:72] = data
    return buf


def parse_structs(buf: np.ndarray, sizes: np.ndarray, t: np.ndarray, bus: np.ndarray) -> FrameBatch:
    """The live reader's parser over many frames, then per-frame time and bus."""
    from locomon_edge.shell.sources import parse_raw_frames

    b = parse_raw_frames(buf, sizes, 0.0, 0)
    b.timestamp = np.asarray(t, np.float64)
    b.channel = np.asarray(bus, np.int16)
    return b


def _with_crc(data: np.ndarray, data_id: np.ndarray) -> np.ndarray:
    out = data.copy()
    for fid in np.unique(data_id):
        m = data_id == fid
        crc = frame_crc(out[m], int(fid))
        out[m, CRC_OFFSET : CRC_OFFSET + 2] = crc.astype("<u2").reshape(-1, 1).view(np.uint8)
    return out


def _crc_ok(data: np.ndarray, data_id: np.ndarray) -> np.ndarray:
    ok = np.zeros(len(data), bool)
    for fid in np.unique(data_id):
        m = data_id == fid
        carried = data[m, CRC_OFFSET : CRC_OFFSET + 2].copy().view("<u2").reshape(-1)
        ok[m] = carried == frame_crc(data[m], int(fid))
    return ok


def make_junk(valid: FrameBatch, n: int, kinds, rng: np.random.Generator, frame_ids, bus_of_id, n_channels,
              src=None):
    """``n`` junk frames of the given kinds (round robin by random draw), each built from a random
    valid frame where it mutates one. Returns (FrameBatch, kind index per frame, kind names).

    Frames of the CRC kinds whose mutation happens to keep a valid CRC (1 in 65,536) are re-drawn
    as random payloads until they fail it, so every "rejected" frame really is rejectable."""
    kinds = list(kinds)
    kind = rng.integers(0, len(kinds), n)
    src = rng.integers(0, len(valid), n) if src is None else np.asarray(src)
    data = valid.data[src].copy()
    fid = valid.arbitration_id[src].astype(np.int64)
    bus = valid.channel[src].astype(np.int64)
    t = valid.timestamp[src].copy()
    can_id = fid.astype(np.uint32).copy()
    length = np.full(n, 64, np.uint8)
    size = np.full(n, 72, np.int64)
    ids = np.asarray(frame_ids, np.int64)
    other = {int(a): int(b) for a, b in zip(ids, ids[::-1])}
    for k, name in enumerate(kinds):
        m = kind == k
        c = int(m.sum())
        if not c:
            continue
        if name == "error_frame":
            can_id[m] = CAN_ERR_FLAG | rng.integers(1, 0x800, c).astype(np.uint32)
            length[m] = 8
            size[m] = 16
        elif name == "remote_frame":
            can_id[m] = CAN_RTR_FLAG | fid[m].astype(np.uint32)
            length[m] = rng.integers(0, 9, c)
            size[m] = 16
        elif name == "unknown_id":
            x = rng.integers(0, 0x800, c)
            x = np.where(np.isin(x, ids), x ^ 0x1, x)
            can_id[m] = x.astype(np.uint32)
            fd = rng.random(c) < 0.5
            length[m] = np.where(fd, rng.choice([0, 8, 12, 16, 20, 24, 32, 48, 64], c), rng.integers(0, 9, c))
            size[m] = np.where(fd, 72, 16)
            data[m] = rng.integers(0, 256, (c, 64), dtype=np.uint8)
        elif name == "extended_id":
            can_id[m] = CAN_EFF_FLAG | fid[m].astype(np.uint32)  # same number, 29-bit format
        elif name == "short_fd":
            length[m] = rng.choice([0, 8, 12, 16, 20, 24, 32, 48], c)
        elif name == "classic":
            length[m] = 8
            size[m] = 16
        elif name == "wrong_bus":
            bus[m] = np.array([bus_of_id[other[int(f)]] for f in fid[m]])
        elif name == "random_payload":
            data[m] = rng.integers(0, 256, (c, 64), dtype=np.uint8)
        elif name == "bit_flip":
            rows = np.flatnonzero(m)
            nflip = rng.integers(1, 9, c)
            for r, nf in zip(rows, nflip):
                pos = rng.integers(0, 64 * 8, nf)
                np.bitwise_xor.at(data[r], pos // 8, (1 << (pos % 8)).astype(np.uint8))
        elif name == "crc_of_other_id":  # a valid frame replayed under the other bogie's id
            can_id[m] = np.array([other[int(f)] for f in fid[m]], np.uint32)
            bus[m] = np.array([bus_of_id[other[int(f)]] for f in fid[m]])
        elif name == "counter_jump":
            ctr = rng.integers(0, 65536, c).astype("<u2")
            data[m, 0:2] = ctr.reshape(c, 1).view(np.uint8)
            data[m] = _with_crc(data[m], fid[m])
        elif name == "duplicate":
            pass  # an exact copy of a valid frame, at its own time
        elif name in ("saturated", "absurd", "not_available"):
            nc = n_channels
            if name == "saturated":
                raw = rng.choice([-RAW_FULL_SCALE, RAW_FULL_SCALE], (c, nc)).astype("<i2")
                data[m, 2] |= np.uint8(Status.CHANNEL_SATURATED)
            elif name == "absurd":
                raw = rng.integers(-RAW_FULL_SCALE, RAW_FULL_SCALE + 1, (c, nc)).astype("<i2")
            else:
                raw = np.full((c, nc), RAW_NOT_AVAILABLE, "<i2")
            block = data[m]
            block[:, 3 : 3 + 2 * nc] = raw.view(np.uint8).reshape(c, -1)
            data[m] = _with_crc(block, fid[m])
        elif name == "concentrator_fault":
            data[m, 2] |= np.uint8(Status.CONCENTRATOR_FAULT)
            data[m] = _with_crc(data[m], fid[m])
        else:
            raise ValueError(f"unknown junk kind {name!r}")
    # the CRC kinds must really fail their CRC (1 in 65,536 mutations keeps it)
    crc_kinds = [k for k, name in enumerate(kinds) if name in ("random_payload", "bit_flip", "crc_of_other_id")]
    if crc_kinds:
        check_id = np.where(np.isin(kind, crc_kinds), can_id & 0x7FF, -1)
        for _ in range(10):
            m = np.isin(kind, crc_kinds)
            m[m] = _crc_ok(data[m], check_id[m])
            if not m.any():
                break
            data[m] = rng.integers(0, 256, (int(m.sum()), 64), dtype=np.uint8)
    # zero what a reader would not deliver past the frame's length
    data[np.arange(64)[None, :] >= np.where(size == 72, length, np.minimum(length, 8))[:, None]] = 0
    buf = _raw_structs(can_id, length, data)
    return parse_structs(buf, size, t, bus), kind, kinds


def interleave(valid: FrameBatch, junk: FrameBatch, rng: np.random.Generator, batch_size: int = 512):
    """Junk frames at random positions of the valid stream (the valid frames keep their order);
    each junk frame takes the arrival time of the valid frame it precedes. Returns the stream and
    the slice edges that keep every slice's valid frames those of the clean run's slices of
    ``batch_size`` (so a rejected frame cannot change how the valid ones are grouped)."""
    n, m = len(valid), len(junk)
    pos = np.sort(rng.integers(0, n + 1, m))
    is_junk = np.zeros(n + m, bool)
    slots = pos + np.arange(m)
    is_junk[slots] = True
    order = np.empty(n + m, np.int64)
    order[~is_junk] = np.arange(n)
    order[is_junk] = n + np.arange(m)
    out = FrameBatch.concat([valid, junk]).take(order)
    ts = np.asarray(out.timestamp, np.float64).copy()
    ts[slots] = valid.timestamp[np.minimum(pos, n - 1)]
    out.timestamp = ts
    valid_pos = np.flatnonzero(~is_junk)
    edges = valid_pos[np.arange(batch_size, n, batch_size)]
    return out, edges


def replace_frames(valid: FrameBatch, kind: str, n: int, rng: np.random.Generator, frame_ids, bus_of_id,
                   n_channels) -> FrameBatch:
    """The valid stream with ``n`` frames of an implausible ``kind``: content kinds replace the
    frame in place (a faulty concentrator or an injecting device winning arbitration), duplicates
    follow their original within 20 frames, counter jumps land at random places."""
    from locomon_edge.frames import FrameBatch as FB

    if kind in ("saturated", "absurd", "not_available", "concentrator_fault"):
        idx = np.sort(rng.choice(len(valid), n, replace=False))
        sub = valid.take(idx)
        junk, _, _ = make_junk(sub, n, [kind], rng, frame_ids, bus_of_id, n_channels, src=np.arange(n))
        data = valid.data.copy()
        data[idx] = junk.data
        return FB(valid.timestamp, valid.channel, valid.arbitration_id, valid.is_fd, valid.dlc, data, valid.flags)
    if kind == "duplicate":
        src = np.sort(rng.choice(len(valid), n, replace=False))
        junk, _, _ = make_junk(valid, n, [kind], rng, frame_ids, bus_of_id, n_channels, src=src)
        at = np.minimum(src + 1 + rng.integers(0, 20, n), len(valid))
        order_key = np.concatenate([np.arange(len(valid)) * 2.0, at * 2.0 - 1.0])
        both = FB.concat([valid, junk]).take(np.argsort(order_key, kind="stable"))
        return both
    junk, _, _ = make_junk(valid, n, [kind], rng, frame_ids, bus_of_id, n_channels)
    return interleave(valid, junk, rng)[0]


# ----------------------------------------------------------------------------------------
# comparison and report


def compare(clean: RunResult, other: RunResult) -> dict:
    """Largest relative change of the estimates (over every settled identifiable estimate) and
    whether everything is bit-identical."""
    a, b = clean.estimate_table(), other.estimate_table()
    identical = a.keys() == b.keys() and all(
        (a[k].estimate == b[k].estimate or (np.isnan(a[k].estimate) and np.isnan(b[k].estimate)))
        and (a[k].std == b[k].std or (np.isnan(a[k].std) and np.isnan(b[k].std)))
        and a[k].settled == b[k].settled and a[k].frozen == b[k].frozen
        for k in a)
    worst, worst_key = 0.0, None
    for k, e in a.items():
        if k not in b or not (e.settled and e.identifiable):
            continue
        ref = abs(e.reference)
        if not ref:  # a combination whose nominal is 0 (e.g. left minus right): no percentage
            continue
        d = abs(b[k].estimate - e.estimate) / ref
        if not np.isfinite(d):
            d = float("inf")
        if d > worst:
            worst, worst_key = d, k
    return {"identical": bool(identical and clean.alarm_keys() == other.alarm_keys()),
            "estimates_identical": bool(identical),
            "events_identical": clean.alarm_keys() == other.alarm_keys(),
            "max_change_pct_of_nominal": round(100.0 * worst, 4),
            "max_change_at": ".".join(worst_key) if worst_key else None}


def fuzz(recording: Path, n_junk: int, seed: int, cfg=None, implausible_fraction: float = 0.01,
         log=print) -> dict:
    """The full fuzz campaign (see the module docstring); returns the report dict."""
    from locomon_edge.frames import read_frames
    from locomon_edge.config import load_config

    cfg = cfg or load_config()
    valid = read_frames(recording)
    rng = np.random.default_rng(seed)
    from locomon_edge.frames import bus_number, load_codec

    codec = load_codec(cfg.can.dbc_path, cfg.vehicle, cfg.can.messages)
    frame_ids = [codec.layouts[b.name].frame_id for b in cfg.vehicle.bogies]

    bus_of_id = {fid: bus_number(b.bus) for fid, b in zip(frame_ids, cfg.vehicle.bogies)}
    n_ch = max(len(cfg.vehicle.frame_channels(b.name)) for b in cfg.vehicle.bogies)

    from locomon_edge.protocol import implausible_frames

    log(f"clean run: {len(valid)} valid frames from {recording}")
    clean = run_chain(cfg, valid)
    imp0 = implausible_frames(clean.processing.core)

    def implausible_since_clean(r) -> dict:
        """The health topic's implausible_frames of run ``r`` minus the clean run's."""
        imp = implausible_frames(r.processing.core)
        return {"total": imp["total"] - imp0["total"],
                "by_reason": {k: v - imp0["by_reason"].get(k, 0) for k, v in imp["by_reason"].items()}}
    log(f"  {clean.seconds:.1f} s, bad frames {sum(clean.health['bad_frames'].values())}")

    report = {"recording": str(recording), "valid_frames": len(valid), "seed": seed,
              "clean": {"seconds": round(clean.seconds, 2), "health": clean.health, "implausible_frames": imp0,
                        "sensor_faults": clean.sensor_faults, "alarms": clean.alarm_keys()}}

    # rejected junk
    junk, kind, names = make_junk(valid, n_junk, REJECT_KINDS, rng, frame_ids, bus_of_id, n_ch)
    stream, edges = interleave(valid, junk, rng)
    log(f"rejected-junk run: {len(junk)} junk frames ({', '.join(names)}), {len(stream)} in all")
    res = run_chain(cfg, stream, edges=edges)
    expect: dict[str, int] = {}
    per_kind = {}
    for k, name in enumerate(names):
        c = int((kind == k).sum())
        per_kind[name] = c
        reason = REJECT_KINDS[name]
        expect[reason] = expect.get(reason, 0) + c
    got = {r: res.health["bad_frames"][r] - clean.health["bad_frames"][r] for r in res.health["bad_frames"]}
    cmp = compare(clean, res)
    report["rejected"] = {
        "junk_frames": int(len(junk)), "per_kind": per_kind, "expected_by_reason": expect,
        "counted_by_reason": got,
        "all_counted": all(got.get(r, 0) == c for r, c in expect.items()) and sum(got.values()) == len(junk),
        "implausible_frames": implausible_since_clean(res)["total"],  # rejected junk never reaches the core
        "classic_frames": int((~junk.is_fd).sum()), "fd_frames": int(junk.is_fd.sum()),
        "seconds": round(res.seconds, 2), "frames_per_s": round(len(stream) / res.seconds),
        **cmp,
    }
    log(f"  {res.seconds:.1f} s ({len(stream) / res.seconds:,.0f} frames/s); counted {got}; "
        f"identical estimates and alarms: {cmp['identical']}")

    # implausible (well-formed) frames, per kind, each a separate run against the clean one
    n_imp = max(1, int(round(implausible_fraction * len(valid))))
    report["implausible"] = {}
    for name in IMPLAUSIBLE_KINDS:
        r = run_chain(cfg, replace_frames(valid, name, n_imp, rng, frame_ids, bus_of_id, n_ch))
        h, h0 = r.health, clean.health
        counted = {k: h[k] - h0[k] for k in ("duplicates", "out_of_order", "late", "counter_jumps", "resets")}
        counted["frames_faulted"] = sum(v["frames_faulted"] - h0["bogies"][b]["frames_faulted"]
                                        for b, v in h["bogies"].items())
        counted["bad_frames"] = sum(h["bad_frames"].values()) - sum(h0["bad_frames"].values())
        new_alarms = [a for a in r.alarm_keys() if a not in clean.alarm_keys()]
        imp = implausible_since_clean(r)
        counted["implausible_frames"] = imp["total"]
        counted["implausible_by_reason"] = imp["by_reason"]
        a, b = clean.estimate_table(), r.estimate_table()
        strong = [k for k, e in a.items() if e.settled and e.identifiable and e.reference
                  and np.isfinite(e.std) and e.std < 0.005 * abs(e.reference)]
        worst_strong = max((abs(b[k].estimate - a[k].estimate) / abs(a[k].reference) for k in strong), default=0.0)
        entry = {"frames": n_imp, "counted": counted, "sensor_faults": r.sensor_faults,
                 "new_alarm_events": new_alarms,
                 "new_suspension_alarms": sum(1 for x in new_alarms if x[1] == "suspension" and x[0] == "raised"),
                 "new_sensor_alarms": sum(1 for x in new_alarms if x[1] == "sensor" and x[0] == "raised"),
                 "all_frozen": all(e.frozen for e in r.estimates),
                 "strong_estimates": len(strong), "max_change_strong_pct": round(100 * worst_strong, 3),
                 **compare(clean, r)}
        report["implausible"][name] = entry
        log(f"  implausible {name}: {n_imp} frames -> counted {counted}, max change "
            f"{entry['max_change_pct_of_nominal']} % ({entry['max_change_at']}), strong estimates "
            f"{entry['max_change_strong_pct']} %, sensor faults {len(r.sensor_faults)}, new suspension alarms "
            f"{entry['new_suspension_alarms']}, new sensor alarms {entry['new_sensor_alarms']}")
    return report


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recording", type=Path, help="a valid recording (.blf/.asc/.log), e.g. from tools/simulate.py")
    p.add_argument("--junk", type=int, default=1_000_000, help="rejected junk frames (default 1,000,000)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--implausible-fraction", type=float, default=0.01,
                   help="implausible frames per kind, as a fraction of the valid frames (default 0.01)")
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None, help="write the report here")
    a = p.parse_args(argv)
    from locomon_edge.config import load_config

    t0 = time.perf_counter()
    rep = fuzz(a.recording, a.junk, a.seed, load_config(a.config), a.implausible_fraction)
    rep["wall_s"] = round(time.perf_counter() - t0, 1)
    if a.json:
        a.json.write_text(json.dumps(rep, indent=2, default=str))
    ok = rep["rejected"]["all_counted"] and rep["rejected"]["identical"]
    print(f"{'PASS' if ok else 'FAIL'}: {rep['rejected']['junk_frames']:,} rejected junk frames, all counted by "
          f"reason: {rep['rejected']['all_counted']}, estimates and alarms identical: {rep['rejected']['identical']} "
          f"({rep['wall_s']} s)")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
