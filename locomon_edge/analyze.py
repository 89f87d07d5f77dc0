"""``locomon-edge analyze INPUT --config CONFIG --report OUT.json [--truth truth.json] [--plots DIR]``

Runs the daemon's own :class:`~locomon_edge.core.MonitoringCore` over a recording, faster than
real time, and writes a JSON report (schema in docs/analyze.md). INPUT is a CAN log
(``.blf``, ``.asc``, candump ``.log``: decoded with the DBC through the daemon's tick assembler)
or a channel table in SI units (``.npz`` or ``.csv``: a time column ``t`` in s and one column
per channel, named as in the config). Only argparse is imported at module level.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .layouts import layout_hint

REPORT_SCHEMA_VERSION = 1
SETTLE_BAND = 0.02  # settling: within 2 % of nominal of the final value from then on


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", type=Path, help="recording: .blf/.asc/.log CAN log or .npz/.csv channel table")
    p.add_argument("--config", type=Path, default=None, help="config YAML (default: the bundled config/locomon.yaml)")
    p.add_argument("--report", type=Path, required=True, help="write the JSON report here")
    p.add_argument("--truth", type=Path, default=None, help="simulator truth.json: adds true and error_pct")
    p.add_argument("--plots", type=Path, default=None, help="write paper-style figures (PNG) into this directory")
    p.add_argument("--layout", metavar="NAME", default=None,
                   help="sensor layout of the recording, a name under the config's sensors.layouts (default: the "
                        "config's sensors.layout; a recording that does not fit it is refused, naming the layout "
                        "that fits)")
    p.add_argument("--block-ticks", type=int, default=200,
                   help="ticks per core step (default 200): a channel table is stepped in blocks of N; a CAN log "
                        "is read 4 N frames at a time and stepped on the blocks each read completes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


# ----------------------------------------------------------------------------------------
# inputs


def _read_table(path: Path):
    """(t, {name: column}) from a .npz or .csv channel table."""
    import numpy as np

    from .errors import InputError

    if path.suffix == ".npz":
        try:
            with np.load(path) as z:
                cols = {k: np.asarray(z[k], dtype=np.float64) for k in z.files}
        except (OSError, ValueError) as e:
            raise InputError(f"{path}: not a readable .npz channel table ({e})") from e
    elif path.suffix == ".csv":
        cols = _read_csv(path)
    else:
        raise InputError(f"{path}: unknown channel table type {path.suffix!r} (expected .npz or .csv)")
    if "t" not in cols:
        raise InputError(f"{path}: no time column 't'")
    return cols.pop("t"), cols


def _read_csv(path: Path) -> dict:
    """{name: column} of a CSV channel table: a header line of column names, then one number per
    cell (``nan`` is a lost value). Comma-separated with decimal points; a spreadsheet's export
    with ``;`` separators is read too, with decimal commas when no cell has a decimal point (one
    reading only). A UTF-8 byte-order mark is skipped. An empty file, a cell that is empty or not
    a number, and a row of another length are errors naming the line and the column."""
    import io

    import numpy as np

    from .errors import InputError

    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from e
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not a text file (not UTF-8 at byte {e.start})") from e
    header, _, body = text.partition("\n")
    header = header.strip()
    if not header:
        raise InputError(f"{path}: empty channel table (no header line of column names)")
    if "," in header:
        sep = ","
    elif ";" in header:
        sep = ";"
        if "," in body:
            if "." in body:
                raise InputError(f"{path}: ';'-separated with both '.' and ',' in the numbers: the decimal "
                                 "separator is ambiguous; export with ',' between cells and '.' as decimal point")
            body = body.replace(",", ".")  # decimal commas: the only reading with ';' separators
    elif "\t" in header:
        sep = "\t"
    else:
        sep = ","
    names = [n.strip().strip('"') for n in header.split(sep)]
    if "" in names:
        raise InputError(f"{path}: line 1: column {names.index('') + 1} has no name")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputError(f"{path}: line 1: column names repeated: {dup[:6]}")
    if not body.strip():
        raise InputError(f"{path}: no data rows after the header line")
    try:
        data = np.loadtxt(io.StringIO(body), delimiter=sep, dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        raise InputError(_first_bad_cell(path, body, sep, names)) from None
    if data.shape[1] != len(names):
        raise InputError(f"{path}: the rows have {data.shape[1]} cells, the header names {len(names)} columns")
    return {n: np.ascontiguousarray(data[:, j]) for j, n in enumerate(names)}


def _first_bad_cell(path: Path, body: str, sep: str, names: list) -> str:
    """The message for the first cell of ``body`` (the lines after the header) that is not a number."""
    n_bad = 0
    first = None
    for i, line in enumerate(body.split("\n")):
        if not line.strip():
            continue
        cells = line.split(sep)
        where = f"line {i + 2}"
        if len(cells) != len(names):
            what = f"{where} has {len(cells)} cells, the header names {len(names)} columns"
        else:
            what = None
            for j, c in enumerate(cells):
                try:
                    float(c)
                except ValueError:
                    c = c.strip()
                    what = (f"{where}, column {j + 1} ({names[j]}): "
                            + ("empty cell" if not c else f"{c[:20]!r} is not a number") + " (write nan for a lost value)")
                    break
        if what is not None:
            n_bad += 1
            first = first or what
    if first is None:
        return f"{path}: not a readable .csv channel table"
    more = f" ({n_bad - 1} more bad rows)" if n_bad > 1 else ""
    return f"{path}: {first}{more}"


def table_blocks(path: Path, vehicle, fs_hz: float, block_ticks: int, cfg=None):
    """(n_ticks, iterator of TickBlock) from a channel table; fitted channels must be present."""
    import numpy as np

    from .errors import InputError
    from .ticks import TickBlock

    t, cols = _read_table(path)
    n = t.shape[0]
    names = [c.name for c in vehicle.channels_all]
    missing = [c.name for c in vehicle.channels if c.name not in cols]
    if missing:
        hint = layout_hint(cfg, cols) if cfg is not None else ""
        raise InputError(f"{path}: fitted channels of layout {vehicle.layout!r} missing: {missing[:6]}"
                         f"{' ...' if len(missing) > 6 else ''}{hint}")
    values = np.full((n, len(names)), np.nan)
    for j, nm in enumerate(names):
        if nm in cols:
            if cols[nm].shape != (n,):
                raise InputError(f"{path}: column {nm!r} has shape {cols[nm].shape}, expected ({n},)")
            values[:, j] = cols[nm]
    idx = np.rint(t * fs_hz).astype(np.int64)
    if n > 1 and np.any(np.diff(idx) != 1):
        raise InputError(f"{path}: time column is not uniformly sampled at {fs_hz:g} Hz")
    nb = len(vehicle.bogies)

    def gen():
        for a in range(0, n, block_ticks):
            b = min(n, a + block_ticks)
            yield TickBlock(idx[a:b], values[a:b], np.ones((b - a, nb), bool), np.zeros((b - a, nb), np.uint8))

    return n, gen()


def log_batches(path: Path, block_ticks: int):
    """(approximate n_ticks, iterator of FrameBatch) from a CAN log, ``4 * block_ticks`` frames a
    batch."""
    from .frames.recordings import iter_frame_batches

    size = path.stat().st_size
    # rough tick estimate for the progress bar: BLF ~ 60 bytes a frame compressed, text ~ 150
    per_tick = {".blf": 115.0, ".asc": 330.0, ".log": 300.0}.get(path.suffix, 200.0)
    return int(size / per_tick), iter_frame_batches(path, batch_size=4 * block_ticks)


# ----------------------------------------------------------------------------------------
# truth


def truth_values(truth: dict, cfg, est_keys, weights) -> dict:
    """(bogie, module, name) -> true value from truth.json element values (the values at the end
    of the run: after a fault's onset)."""
    import numpy as np

    duration = float(truth.get("duration_s", np.inf))
    elements = truth["elements"]

    def value(eid: str, coef: str, direction: str) -> float:
        d = elements[eid]
        src = d
        f = d.get("fault")
        if f is not None and float(f.get("onset_s", 0.0)) <= duration:
            src = f["after"]
        raw = src["k_n_per_m" if coef == "k" else "c_n_s_per_m"]
        e = cfg.vehicle.element(eid)
        return float(raw[direction] if isinstance(raw, dict) else raw) if e.type == "bushing" else float(raw)

    out = {}
    from .modules import parameter_elements

    for spec in cfg.modules.modules:
        for bg in cfg.vehicle.bogies:
            thetas = []
            for p in spec.parameters:
                els = parameter_elements(cfg.vehicle, bg.name, p)
                coef = "k" if p.motion == "displacement" else "c"
                thetas.append(np.mean([value(e.id, coef, p.direction) for e in els]))
            thetas = np.array(thetas)
            for key in est_keys:
                if key[0] == bg.name and key[1] == spec.name:
                    w, _names = weights[key]
                    out[key] = float(w @ thetas)
    return out


# ----------------------------------------------------------------------------------------
# the run


class _Progress:
    def __init__(self, total: int, enabled: bool):
        self.bar = None
        if enabled:
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=total, unit="tick", unit_scale=True, desc="analyze", file=sys.stderr)
            except ImportError:  # pragma: no cover - tqdm is in the tools extra
                self.bar = None

    def update(self, n: int) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class History:
    """The estimate history of a run: the core's estimate values every ``every_ticks`` ticks and
    at the end, against the time since the first tick; a progress bar over ``n_total`` ticks."""

    def __init__(self, core, n_total: int, progress: bool = True, every_ticks: int = 100):
        self.core = core
        self.every = every_ticks
        self.fs = core.fs_hz
        self.bar = _Progress(n_total, progress)
        self.t_hist: list[float] = []
        self.rows: list = []
        self.since = 0
        self.n = 0
        self.first = None

    def add(self, k: int, last: int) -> None:
        """``k`` more ticks, the last of them ``last``, are in the core's state."""
        if self.first is None:
            self.first = last - k + 1
        self.n += k
        self.since += k
        self.bar.update(k)
        if self.since >= self.every:
            self.since = 0
            self.t_hist.append((last - self.first + 1) / self.fs)
            self.rows.append(self.core.estimate_values())  # the estimates' values, without their records

    def add_block(self, blk) -> None:
        if len(blk):
            self.add(len(blk), int(blk.sample_index[-1]))

    def finish(self):
        """(t_hist, est_hist {(bogie, module, name): array}, n_ticks)."""
        import numpy as np

        self.bar.close()
        if self.since or not self.t_hist:
            self.t_hist.append(self.n / self.fs)
            self.rows.append(self.core.estimate_values())
        table = np.array(self.rows)
        hist = {k: np.ascontiguousarray(table[:, i]) for i, k in enumerate(self.core.estimate_keys())}
        return np.array(self.t_hist), hist, self.n


def run_core(core, blocks, n_total: int, progress: bool = True, history_every_ticks: int = 100, motions=False):
    """Feed blocks straight to the core (``motions``: (index, signals, valid) triples to
    ``step_motions``); returns (t_hist, est_hist {(bogie, module, name): array}, n_ticks). The
    daemon's chain (sensor monitor, diagnosis) is :class:`~locomon_edge.pipeline.FramePipeline`."""
    hist = History(core, n_total, progress, history_every_ticks)
    for blk in blocks:
        if motions:
            idx, sig, valid = blk
            core.step_motions(idx, sig, valid)
            if len(idx):
                hist.add(len(idx), int(idx[-1]))
        else:
            core.step(blk)
            hist.add_block(blk)
    return hist.finish()


def settling_time(t, series, nominal: float, band: float = SETTLE_BAND) -> float | None:
    """First time after which the estimate stays within band*|nominal| of its final value."""
    import numpy as np

    if series.size == 0 or not np.isfinite(series[-1]):
        return None
    tol = band * abs(nominal) if nominal else band * max(abs(series[-1]), 1e-12)
    outside = np.nonzero(~(np.abs(series - series[-1]) <= tol))[0]  # no value yet (NaN) is outside
    if outside.size == 0:
        return float(t[0])
    i = outside[-1] + 1
    return float(t[i]) if i < t.size else None


def _members(core, e) -> list[str]:
    """Parameter names a (possibly combined) estimate is made of."""
    w, names = core.combination_weights()[(e.bogie, e.module, e.name)]
    return [n for n, wi in zip(names, w) if wi != 0]


def build_report(core, cfg, t_hist, hist, n_ticks, input_path, truth=None, extra=None, estimates=None) -> dict:
    """The JSON report. ``estimates``: the records to report (default ``core.estimates()``;
    ``analyze`` passes the processing's, where a module a dead or absent channel takes away is
    null with the reason)."""
    import numpy as np

    from . import __version__

    ests = core.estimates() if estimates is None else estimates
    weights = core.combination_weights()
    true = truth_values(truth, cfg, [(e.bogie, e.module, e.name) for e in ests], weights) if truth else {}
    bogies: dict = {}
    for e in ests:
        key = (e.bogie, e.module, e.name)
        m = next(mm for mm in core.modules if mm.bogie == e.bogie and mm.spec.name == e.module)
        is_param = e.name in m.spec.names
        # scale of the 2 % settling band and of error_pct: nominal, or for a contrast whose nominal
        # is 0 (front-minus-rear...) the mean nominal of its members
        norm = abs(e.reference) if e.reference else float(np.mean(np.abs(m.reference[[m.spec.names.index(n) for n in
                                                                                  _members(core, e)]])))
        entry = {
            "name": e.name,
            "quantity": e.quantity,
            "elements": list(e.elements),
            "estimate": e.estimate,
            "std": e.std,
            "nominal": e.reference,
            "unit": e.unit,
            "identifiable": e.identifiable,
            "settled": e.settled,
            "frozen": e.frozen,
            "reason": e.reason if np.isfinite(e.estimate) else (e.reason or "no data"),
            "resolvable": e.resolvable,
            "resolvable_reason": e.resolvable_reason,
            "settling_time_s": settling_time(t_hist, hist.get(key, np.zeros(0)), norm),
        }
        if key in true:
            entry["true"] = true[key]
            entry["error_pct"] = (100.0 * (e.estimate - true[key]) / norm
                                  if (norm and np.isfinite(e.estimate)) else None)
            entry["error_norm"] = norm
        mod = bogies.setdefault(e.bogie, {}).setdefault(e.module, {"parameters": [], "combinations": []})
        mod["parameters" if is_param else "combinations"].append(entry)
    for m in core.modules:
        mod = bogies[m.bogie][m.spec.name]
        mod["ticks_used"] = m.rls.n_updates
        mod["output"] = {"dof": m.spec.output_dof, "inertia": m.inertia}
        mod["residual_rms"] = float(np.sqrt(max(m.rls.residual_variance(), 0.0))) if m.rls.n_updates else None
    kin = core.kin
    obs = None
    if kin is not None:
        obs = {
            "unobserved_dofs": list(kin.unobserved_dofs),
            "gravity_feedback": kin.gravity_feedback,
            "quantities": {q.name: {"observed_fraction": q.observed_fraction, "unobserved_dofs": list(q.unobserved_dofs)}
                           for q in kin.quantities if q.unobserved_dofs},
        }
    sc, es = cfg.signal_chain, cfg.estimator
    report = {
        "schema_version": REPORT_SCHEMA_VERSION,
        "software_version": __version__,
        "config_file": str(cfg.path),
        "config_hash": cfg.config_hash,
        "input": str(input_path),
        "source": core.source,
        "layout": cfg.vehicle.layout,
        "bogies_monitored": {b.name: b.layout for b in cfg.vehicle.bogies},  # instrumented bogie -> its layout
        "bogies_not_instrumented": list(cfg.vehicle.uninstrumented),
        "samples": int(n_ticks),
        "duration_s": n_ticks / core.fs_hz,
        "signal_chain": dict(sc.__dict__, band_hz=list(sc.band_hz)),
        "estimator": dict(es.__dict__),
        "settle_ticks": core.settle_ticks,
        "reference": "baseline" if core.baseline else "table1",  # what "nominal" is
        "observability": obs,
        "bogies": bogies,
        "alarms": [],
    }
    if truth:
        report["truth"] = {"scenario": truth.get("scenario", {}).get("name"), "faults": truth.get("faults", [])}
    if extra:
        report.update(extra)
    return report


def analyze(input_path: Path, cfg, truth: dict | None = None, block_ticks: int = 200, progress: bool = True,
            check_layout: bool = True):
    """Run the daemon's chain over INPUT; returns (report, t_hist, hist). The core's results do not
    depend on how the ticks are cut into blocks, so ``block_ticks`` sets only how much is read and
    stepped at a time.

    ``check_layout``: a recording whose fitted channels of the config's layout carry no value while
    another layout of the config fits the channels it carries is refused (InputError naming
    ``--layout``); without it such a recording is analysed and its modules that lack channels
    report no value. A damaged recording (:class:`~locomon_edge.frames.RecordingDamaged`) is
    analysed up to the damage: the report's ``complete`` is false and ``recording_damage`` says
    where it stopped and what was lost."""
    import numpy as np

    from .core import MonitoringCore
    from .errors import InputError
    from .pipeline import build
    from .pipeline.driver import FramePipeline, expected_bogie
    from .pipeline.processing import Processing

    input_path = Path(input_path)
    if not input_path.is_file():
        raise InputError(f"{input_path}: no such file")
    core = MonitoringCore(cfg)
    extra = {}
    suffix = input_path.suffix.lower()
    if suffix not in (".npz", ".csv", ".blf", ".asc", ".log"):
        raise InputError(f"{input_path}: unknown input type {suffix!r} (expected .blf, .asc, .log, .npz or .csv)")
    seen = np.zeros(len(cfg.vehicle.channels_all), bool)

    def watch(blk, first, last):  # the channels that carried a value
        seen[:] |= np.isfinite(blk.values).any(axis=0)

    # the daemon's chain (its assembler with the gap policy of daemon:, the frames' buses checked
    # against their bogies, core + sensor monitor + diagnosis at the daemon's sample instants) on
    # the blocks as assembled (not the daemon's 10 ms grid); alarm events without UTC
    processing = Processing(cfg, core=core)
    asm = None
    if suffix in (".blf", ".asc", ".log"):
        asm = build.assembler(cfg)
        dbc = cfg.can.dbc_path
        if dbc is None or not dbc.is_file():  # only run needs the DBC (config.files_for_run)
            ids = ", ".join(f"{b} {lay.frame_id:#x}" for b, lay in asm.codec.layouts.items())
            print(f"analyze: warning: no DBC (can.dbc_file {dbc if dbc is not None else 'not given'}): frames decoded "
                  f"with the frame layout generated from the config ({ids}, as tools/make_dbc.py writes it)",
                  file=sys.stderr)
    if block_ticks < 1:
        raise InputError(f"--block-ticks must be >= 1 (got {block_ticks})")
    pipe = FramePipeline(processing, asm, None, cell_ticks=build.grid(cfg).ticks, on_block=watch,
                         stamp_utc=False)
    if asm is None:
        n_total, blocks = table_blocks(input_path, cfg.vehicle, cfg.can.sample_rate_hz, block_ticks, cfg)
    else:
        n_total, batches = log_batches(input_path, block_ticks)
    history = History(core, n_total, progress)
    pipe.after_block = history.add_block
    damage = None
    frames = {"read": 0, "first_s": None, "last_s": None}
    if asm is None:
        for blk in blocks:
            pipe.push_blocks([blk])
    else:
        from .frames import RecordingDamaged

        bus_to_bogie = build.bus_to_bogie(cfg.vehicle)
        try:
            for batch in batches:
                if frames["first_s"] is None:
                    frames["first_s"] = float(batch.timestamp[0])
                frames["read"] += len(batch)
                frames["last_s"] = float(batch.timestamp[-1])
                pipe.push(batch, expected_bogie(batch.channel, bus_to_bogie))
        except RecordingDamaged as e:  # analysed up to the damage (said in the report and on stderr)
            damage = e
    pipe.flush(final_diagnosis=False)
    t_hist, hist, n = history.finish()
    if damage is not None and n == 0:
        raise damage  # nothing before the damage: no report
    if asm is not None and frames["read"] and asm.bad.get("unknown_id", 0) == asm.frames_total:
        ids = ", ".join(f"{b} {lay.frame_id:#x}" for b, lay in asm.codec.layouts.items())
        dbc = cfg.can.dbc_path
        how = (f"the DBC {dbc}" if dbc is not None and dbc.is_file() else
               f"the frame layout generated from the config (can.dbc_file {dbc if dbc is not None else 'not given'} "
               f"is absent): give can.dbc_file the DBC the recording was made with")
        raise InputError(f"{input_path}: none of its {asm.frames_total} frames has a sample frame id of {how} ({ids})")
    missing = [c.name for c, ok in zip(cfg.vehicle.channels_all, seen) if c.fitted and not ok]
    if missing and check_layout:
        hint = layout_hint(cfg, [c.name for c, ok in zip(cfg.vehicle.channels_all, seen) if ok])
        if hint:
            raise InputError(f"{input_path}: no value in {len(missing)} fitted channels of sensor layout "
                             f"{cfg.vehicle.layout!r} ({', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''})"
                             f"{hint}")
    events = pipe.events
    # the alarms the daemon would have raised on the same frames: every event, and the final state
    extra["alarms"] = [ev.to_dict() for ev in events]
    extra["active_alarms"] = [a.to_dict() for a in processing.alarms()]
    if asm is not None:
        extra["frames"] = asm.health()
    # fitted channels that never carried a value (dead sensor, or a recording of another layout):
    # the modules that read them are frozen (ticks_used 0); say so instead of failing
    extra["missing_channels"] = missing
    if extra["missing_channels"]:
        print(f"analyze: warning: fitted channels without any value in {input_path}: {extra['missing_channels'][:6]}"
              f"{' ...' if len(extra['missing_channels']) > 6 else ''} (the estimates that need them have no value)",
              file=sys.stderr)
    # a bogie that carried nothing at all: most likely one without sensors declared as instrumented
    # (its carbody channels then take away the other bogie's modules that read them): say the fix
    chans = cfg.vehicle.channels_all
    silent = [b.name for b in cfg.vehicle.bogies
              if not any(ok for c, ok in zip(chans, seen) if c.bogie == b.name and c.fitted)]
    extra["bogies_without_data"] = silent
    if silent and len(silent) < len(cfg.vehicle.bogies):
        print(f"analyze: warning: bogie {', '.join(silent)} carried no value in {input_path}; if it has no sensors, "
              f"declare it in the config as vehicle.bogies.{silent[0]}: {{instrumented: false}} (docs/configuration.md)",
              file=sys.stderr)
    extra["complete"] = damage is None
    if damage is not None:
        extra["recording_damage"] = damage_summary(damage, frames, n, core.fs_hz)
    report = build_report(core, cfg, t_hist, hist, n, input_path, truth, extra, estimates=processing.estimates())
    return report, t_hist, hist


def damage_summary(damage, frames: dict, n_ticks: int, fs_hz: float) -> dict:
    """Where a damaged recording stopped and what was lost, for the report (and stderr)."""
    lost = damage.lost()
    seconds_lost = None
    if damage.stated_stop_s is not None and frames["last_s"] is not None and damage.stated_stop_s >= frames["last_s"]:
        seconds_lost = damage.stated_stop_s - frames["last_s"]  # the header's stop time
    elif lost["frames"] is not None and frames["read"] > 1 and frames["last_s"] > frames["first_s"]:
        # no stop time (timestamps before 1990 are not written): the header's frame count at the
        # recording's own frame rate
        seconds_lost = lost["frames"] * (frames["last_s"] - frames["first_s"]) / (frames["read"] - 1)
    return {
        "what": damage.what,
        "stopped_at_sample_time_s": n_ticks / fs_hz,
        "stopped_at_frame": frames["read"],
        "last_frame_time_s": (frames["last_s"] - frames["first_s"]) if frames["last_s"] is not None else None,
        "byte_offset": damage.byte_offset,
        "file_bytes": damage.file_bytes,
        "lost_bytes": lost["bytes"],
        "lost_frames": lost["frames"],
        "lost_seconds": seconds_lost,
    }


def damage_line(input_path, d: dict) -> str:
    """One line for stderr: where the analysis stopped and how much was lost."""
    at = f", byte {d['byte_offset']} of {d['file_bytes']}" if d.get("byte_offset") is not None else ""
    lost = [f"{d['lost_seconds']:.1f} s" if d.get("lost_seconds") is not None else None,
            f"{d['lost_frames']} frames" if d.get("lost_frames") is not None else None,
            f"{d['lost_bytes']} bytes" if d.get("lost_bytes") is not None else None]
    lost = [x for x in lost if x]
    return (f"analyze: warning: {input_path}: damaged recording ({d['what']}): analysed up to sample time "
            f"{d['stopped_at_sample_time_s']:.3f} s (frame {d['stopped_at_frame']}{at}); lost after it: "
            f"{', '.join(lost) if lost else 'unknown (the file header does not say)'}")


def plot_report(report: dict, t_hist, hist, out_dir: Path) -> list[Path]:
    """Paper-style figures: estimate against time, nominal dashed, true dotted; one PNG per
    bogie and module (parameters), plus one for the combinations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    for bogie, mods in report["bogies"].items():
        for module, body in mods.items():
            for part in ("parameters", "combinations"):
                entries = body[part]
                if not entries:
                    continue
                groups: dict = {}
                for e in entries:
                    groups.setdefault(e["quantity"], []).append(e)
                fig, axes = plt.subplots(len(groups), 1, figsize=(8, 2.6 * len(groups)), squeeze=False, sharex=True)
                for ax, (quantity, es) in zip(axes[:, 0], groups.items()):
                    notes = []
                    for i, e in enumerate(es):
                        series = hist.get((bogie, module, e["name"]))
                        if series is None:
                            continue
                        color = f"C{i % 10}"
                        # no value (NaN: no data yet, a missing sensor) is a gap in the line, never 0
                        label = e["name"] + ("" if e["identifiable"] else " (not identifiable)")
                        if e["identifiable"] and not e.get("resolvable", True):
                            label += " (not resolvable)"
                            notes.append(f"{e['name']}: not resolvable ({e.get('resolvable_reason')})")
                        if e.get("estimate") is None:
                            label += f": no value ({e.get('reason') or 'no data'})"
                            notes.append(f"{e['name']}: {e.get('reason') or 'no data'}")
                        ax.plot(t_hist, series / 1e6 if e["unit"] == "N/m" else series / 1e3, color=color,
                                label=label)
                        scale = 1e6 if e["unit"] == "N/m" else 1e3
                        ax.axhline(e["nominal"] / scale, color="k", ls="--", lw=0.8)
                        if "true" in e:
                            ax.axhline(e["true"] / scale, color=color, ls=":", lw=1.2)
                    if notes and len(notes) == len(es):  # nothing to draw: say why in the panel
                        reasons = sorted({n.split(": ", 1)[1] for n in notes})
                        ax.text(0.5, 0.5, "no value: " + "; ".join(reasons), transform=ax.transAxes, ha="center",
                                va="center", fontsize=9, color="0.3")
                    ax.set_ylabel("MN/m" if es[0]["unit"] == "N/m" else "kN s/m")
                    ax.set_title(f"bogie {bogie} {module}: {quantity}", fontsize=9)
                    ax.legend(fontsize=7, loc="upper right")
                    ax.grid(alpha=0.3)
                axes[-1, 0].set_xlabel("time [s]")
                fig.tight_layout()
                path = out_dir / f"{bogie}_{module}_{part}.png"
                fig.savefig(path, dpi=90)
                plt.close(fig)
                files.append(path)
    return files


def write_report(report: dict, path: Path) -> None:
    import json
    import math

    def clean(o):
        if isinstance(o, float) and not math.isfinite(o):
            return None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if hasattr(o, "item"):
            return clean(o.item())
        return o

    from .errors import InputError

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(clean(report), indent=1))
    except OSError as e:
        raise InputError(f"--report {path}: cannot write ({e.strerror or e})") from e


def load_truth(path: Path) -> dict:
    import json

    from .errors import InputError

    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: not a readable truth.json ({e})") from e


def check_output(path: Path, what: str, directory: bool) -> None:
    """Raise InputError (one line) unless ``path`` can be written: a file (``directory`` False)
    that is not a directory, or a directory that is not a file, under a writable directory."""
    import os

    from .errors import InputError

    path = Path(path)
    if path.exists():
        if directory and not path.is_dir():
            raise InputError(f"{what} {path}: is a file, not a directory")
        if not directory and path.is_dir():
            raise InputError(f"{what} {path}: is a directory; give a file path such as {path / 'report.json'}")
        if not os.access(path, os.W_OK):
            raise InputError(f"{what} {path}: not writable")
        return
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"{what} {path}: cannot be created ({parent} is a file, not a directory)")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"{what} {path}: cannot be created ({parent} is not writable)")


def main(args: argparse.Namespace) -> int:
    from .config import load_config
    from .errors import EXIT_PARTIAL_DATA, InputError

    # everything that would fail after the work is checked before it
    check_output(args.report, "--report", directory=False)
    if args.plots:
        check_output(args.plots, "--plots", directory=True)
        try:
            import matplotlib  # noqa: F401
        except ImportError as e:
            raise InputError("--plots needs matplotlib, which is not installed: pip install "
                             "'locomon_edge[ground]', or leave out --plots") from e
    overrides = {"sensors.layout": args.layout} if args.layout else None
    cfg = load_config(args.config, overrides)
    truth = load_truth(args.truth) if args.truth else None
    recorded = truth.get("layout") if isinstance(truth, dict) else None
    if recorded and recorded != cfg.vehicle.layout and not args.layout:
        raise InputError(f"{args.truth}: the recording was simulated with sensor layout {recorded!r}, the config "
                         f"uses {cfg.vehicle.layout!r}: analyse it with --layout {recorded}")
    report, t_hist, hist = analyze(args.input, cfg, truth, args.block_ticks, not args.no_progress,
                                   check_layout=not args.layout)
    write_report(report, args.report)
    if args.plots:
        plot_report(report, t_hist, hist, args.plots)
    print(f"{args.input}: {report['samples']} samples ({report['duration_s']:.1f} s) -> {args.report}")
    if not report.get("complete", True):
        print(damage_line(args.input, report["recording_damage"]), file=sys.stderr)
        return EXIT_PARTIAL_DATA
    return 0
