"""The wire protocol between the on-board daemon, the cab display and the depot: key expressions,
payload envelopes and the estimate and health payload parts.

Every key is ``<zenoh.key_prefix>/<vehicle id>/<suffix>``; the daemon, the cab
(:mod:`locomon_edge.cab`) and the depot (:mod:`locomon_edge.depot`) all take the suffixes from
here. Payloads are JSON envelopes ``{schema, kind, software_version, config_hash, vehicle, epoch,
...}`` (:func:`envelope`).

Identity: every state directory of a vehicle computer carries an *epoch*, 32 random hex digits
(:func:`new_epoch`) made with it and made again whenever that state is lost
(:mod:`locomon_edge.shell.epoch`). Outbox sequence numbers and alarm ids are unique only within
(vehicle, epoch); every payload carries its epoch, and acknowledgements and closes name the epoch
of the alarm they mean. A schema-1 payload has no epoch and is read as epoch ``""``
(:func:`epoch_of`).

=====================================  ======================  ===============================
key (under ``locomon/<vehicle>/``)      direction               payload
=====================================  ======================  ===============================
``estimates/<bogie>/<module>``          vehicle -> cab, depot    kind ``estimates``: ``estimates`` list
``alarms/events``                       vehicle -> cab, depot    kind ``alarm_event``: ``seq`` (outbox), ``event``
``alarms/active``                       vehicle -> cab           kind ``alarms_active``: ``alarms``
``health``                              vehicle -> cab, depot    kind ``health``
``outbox?from=N;limit=M[;kind=..]``     queryable (vehicle)      kind ``outbox_page``: records, next, more
``[;epoch=E][;epochs=1]``                                        ``page_epoch`` [, ``epochs``]
``raw/<alarm seq>[?epoch=E]``           queryable (vehicle)      npz bytes, attachment = JSON meta
``outbox/ack``                          depot -> vehicle         ``{"upto": seq, "epoch": E}``
``alarms/ack``                          cab -> vehicle           ``{"alarm_id": id, "epoch": E, ...}``
``alarms/close``                        depot -> vehicle         ``{"alarm_id", "epoch", "action", ...}``
=====================================  ======================  ===============================

Pure: standard library only (no zenoh, no numpy), so every side can import it cheaply.
"""

from __future__ import annotations

import json
import math
import secrets

DEFAULT_PREFIX = "locomon"
PAYLOAD_SCHEMA = 2  # 2: every payload carries "epoch"; schema 1 (no epoch) is read as epoch ""
EPOCH_HEX_DIGITS = 32  # 128 random bits
_legacy_epoch_param = "-"  # epoch "" (schema-1 records) in a query's ``epoch=`` parameter

# key suffixes (under <prefix>/<vehicle>/)
ESTIMATES = "estimates"
ALARM_EVENTS = "alarms/events"
ALARMS_ACTIVE = "alarms/active"
HEALTH = "health"
OUTBOX = "outbox"
OUTBOX_ACK = "outbox/ack"
RAW = "raw"
RAW_ANY = RAW + "/*"
ALARM_ACK = "alarms/ack"
ALARM_CLOSE = "alarms/close"

# outbox record kinds (Outbox.append(kind, ...)): alarm events and estimate snapshots
KIND_ALARM = "alarm"
KIND_SNAPSHOT = "snapshot"

# envelope kinds (the "kind" field of a payload)
PAYLOAD_ESTIMATES = "estimates"
PAYLOAD_SNAPSHOT = "snapshot"
PAYLOAD_ALARM_EVENT = "alarm_event"
PAYLOAD_ALARMS_ACTIVE = "alarms_active"
PAYLOAD_HEALTH = "health"
PAYLOAD_OUTBOX_PAGE = "outbox_page"
PAYLOAD_ALARM_ACK = "alarm_ack"
PAYLOAD_ALARM_CLOSE = "alarm_close"


def estimates_suffix(bogie: str, module: str) -> str:
    """``estimates/<bogie>/<module>``: one bogie's estimates of one suspension module."""
    return f"{ESTIMATES}/{bogie}/{module}"


def raw_suffix(alarm_seq: int) -> str:
    """``raw/<alarm seq>``: the raw window captured around an alarm (its outbox sequence number)."""
    return f"{RAW}/{alarm_seq}"


def key(prefix: str, vehicle: str, suffix: str) -> str:
    return f"{prefix.strip('/')}/{vehicle}/{suffix}"


def fleet(prefix: str, vehicles: str = "*") -> str:
    """Everything of every vehicle (``locomon/*/**``), or of those matching a chunk (``loco-00$*``)."""
    return f"{prefix.strip('/')}/{vehicles}/**"


def split(prefix: str, key_expr: str) -> tuple[str, str] | None:
    """``locomon/loco-7/estimates/A/yaw`` -> ``("loco-7", "estimates/A/yaw")``; None if not ours."""
    p = prefix.strip("/") + "/"
    k = str(key_expr)
    if not k.startswith(p):
        return None
    vehicle, _, suffix = k[len(p):].partition("/")
    return (vehicle, suffix) if vehicle and suffix else None


def outbox_selector(prefix: str, vehicle: str, from_seq: int, limit: int | None = None, epoch: str | None = None,
                    epochs: bool = False) -> str:
    """The outbox query: records from ``from_seq`` of ``epoch`` (None: the vehicle's current one);
    ``epochs`` asks for the list of epochs the outbox holds too."""
    sel = f"{key(prefix, vehicle, OUTBOX)}?from={int(from_seq)}"
    sel += f";limit={int(limit)}" if limit else ""
    sel += "" if epoch is None else f";epoch={epoch or _legacy_epoch_param}"
    return sel + (";epochs=1" if epochs else "")


def raw_selector(prefix: str, vehicle: str, alarm_seq: int, epoch: str | None = None) -> str:
    """The raw-window query of alarm record ``alarm_seq`` of ``epoch`` (None: whichever the vehicle has)."""
    sel = key(prefix, vehicle, raw_suffix(alarm_seq))
    return sel if epoch is None else f"{sel}?epoch={epoch or _legacy_epoch_param}"


def new_epoch() -> str:
    """A fresh epoch: 128 random bits as 32 lowercase hex digits."""
    return secrets.token_hex(EPOCH_HEX_DIGITS // 2)


def is_epoch(text) -> bool:
    """True for a well-formed epoch (32 lowercase hex digits)."""
    return (isinstance(text, str) and len(text) == EPOCH_HEX_DIGITS
            and all(c in "0123456789abcdef" for c in text))


def epoch_param(text: str | None) -> str | None:
    """The epoch named by a query's ``epoch=`` parameter: None when absent (the current one), ``""``
    for ``-`` (schema-1 records). Raises ValueError for anything else that is not an epoch."""
    if text is None or text == "":
        return None
    if text == _legacy_epoch_param:
        return ""
    if not is_epoch(text):
        raise ValueError(f"epoch must be 32 lowercase hex digits or '-' (got {text!r})")
    return text


def epoch_of(payload: dict) -> str:
    """The epoch a payload belongs to: its ``epoch`` field, ``""`` for a schema-1 payload (which has
    none). Raises ValueError for an ``epoch`` that is neither ``""`` nor 32 lowercase hex digits."""
    e = payload.get("epoch", "") if isinstance(payload, dict) else ""
    if e is None or e == "":
        return ""
    if not is_epoch(e):
        raise ValueError(f"epoch must be 32 lowercase hex digits (got {e!r})")
    return e


def dumps(obj) -> bytes:
    """Compact JSON bytes, as every payload travels."""
    return json.dumps(obj, separators=(",", ":")).encode()


def vehicle_of_alarm(alarm_id: str) -> str:
    """Alarm ids are ``<vehicle>-<sequence:06d>`` (``AlarmBook.raise_alarm``)."""
    vehicle, sep, tail = str(alarm_id).rpartition("-")
    if not sep or not vehicle or not tail.isdigit():
        raise ValueError(f"alarm id must look like <vehicle>-<number> (got {alarm_id!r})")
    return vehicle


def envelope(kind: str, software_version: str, config_hash: str, vehicle: str, *, epoch: str, **body) -> dict:
    """The envelope every vehicle payload travels in; ``body`` follows the six common fields
    (``epoch``: the sender's state, see the module docstring)."""
    return {"schema": PAYLOAD_SCHEMA, "kind": kind, "software_version": software_version,
            "config_hash": config_hash, "vehicle": vehicle, "epoch": epoch, **body}


def _num(x):
    """A float, or None when it is not finite (JSON has no NaN)."""
    x = float(x)
    return x if math.isfinite(x) else None


def estimate_dict(e) -> dict:
    """One :class:`~locomon_edge.records.ParameterEstimate` as it travels in ``estimates`` and
    ``snapshot`` payloads; ``ratio`` is estimate / reference (None without a reference).
    ``estimate``, ``std`` and ``ratio`` are None when there is no value, and ``reason`` says why
    ("no data", "frozen: sensor A.frame_FL.z missing", ...; also why a held value is frozen;
    None for a live value): consumers show a dash and the reason, never 0. ``resolvable`` false
    (with ``resolvable_reason``): the value rests on a motion the layout does not observe and is
    never settled; consumers show it as not resolvable, never as a settled number."""
    est = _num(e.estimate)
    return {
        "bogie": e.bogie, "module": e.module, "name": e.name, "quantity": e.quantity,
        "elements": list(e.elements), "estimate": est, "std": _num(e.std) if est is not None else None,
        "reference": _num(e.reference), "ratio": _num(est / e.reference) if (e.reference and est is not None) else None,
        "unit": e.unit, "identifiable": bool(e.identifiable), "settled": bool(e.settled),
        "frozen": bool(e.frozen), "sample_index": int(e.sample_index),
        "reason": getattr(e, "reason", None) if est is not None else (getattr(e, "reason", None) or "no data"),
        "resolvable": bool(getattr(e, "resolvable", True)),
        "resolvable_reason": getattr(e, "resolvable_reason", None),
    }


def monitored_bogies(vehicle) -> dict:
    """Health: ``monitored`` {instrumented bogie: its sensor layout} and ``not_instrumented`` [the
    bogies the config declares ``instrumented: false``: no frames expected, no sensor alarms, no
    estimates]."""
    return {"monitored": {b.name: b.layout for b in vehicle.bogies},
            "not_instrumented": list(getattr(vehicle, "uninstrumented", ()))}


def implausible_frames(core) -> dict:
    """Health: the well-formed frames (valid framing, length, CRC, counter) that the core's
    plausibility check blanked (:mod:`locomon_edge.plausibility`), next to the assembler's
    ``bad_frames``: ``total`` (each frame once), ``by_reason`` (summed over the bogies; a frame
    failing two checks counts under both) and ``by_bogie`` (the check's own per-bogie counts).
    Zeros and empty dicts for a core without the check (``source="motions"``, a stand-in).

    The health payload's other counts: ``can_rx_overflow`` {bus: frames the kernel dropped for a
    full socket receive queue (``SO_RXQ_OVFL``), or null when not known (a replay)}, filled by
    the frame sources, and ``sensor_residual`` (:func:`sensor_residual`)."""
    guard = getattr(core, "plausibility", None)
    if guard is None:
        return {"total": 0, "by_reason": {}, "by_bogie": {}}
    per = {str(b): {str(k): int(v) for k, v in c.items()} for b, c in guard.health().items()}
    by_reason: dict[str, int] = {}
    for counts in per.values():
        for k, v in counts.items():
            if k != "implausible_frames":
                by_reason[k] = by_reason.get(k, 0) + v
    return {"total": sum(c.get("implausible_frames", 0) for c in per.values()), "by_reason": by_reason,
            "by_bogie": per}


def sensor_residual(sensors) -> dict:
    """Health: the kinematic residual check of the sensor monitor (:mod:`locomon_edge.diagnosis.residual`):
    ``bodies`` {rigid body: {channels, checked, suspect, relative_error, gain_error, limit, confirmed,
    reason, ...}} and ``reason`` (why no body is checked, else null)."""
    residual = getattr(sensors, "residual", None)
    if residual is None:
        return {"bodies": {}, "reason": "no sensor monitor"}
    bodies = residual.health()
    return {"bodies": bodies,
            "reason": None if bodies else "no rigid body carries two or more redundant channels in this layout"}
