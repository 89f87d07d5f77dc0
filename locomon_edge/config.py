"""Load and validate the YAML configuration once, into frozen typed objects.

This is the only module that imports yaml. Each section is parsed by a pure function in the
module that owns it, reading through :class:`~locomon_edge.schema.Section` so that every
problem (key path, bad value) is collected and all are raised together as one
:class:`~locomon_edge.errors.ConfigError`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .schema import Problems, Section
from .errors import ConfigError
from .vehicle import Commissioning, Vehicle, apply_commissioning, check_vehicle, parse_commissioning, parse_vehicle
from .daemon_settings import ShellSettings, parse_daemon_settings
from .diagnosis.settings import DiagnosisSettings, parse_diagnosis
from .modules import (EstimatorSettings, ModulesSettings, SignalChainSettings, baseline_from_document, parse_estimator,
                      parse_modules, parse_signal_chain)
from .plausibility import PlausibilitySettings, parse_plausibility

SCHEMA_VERSION = 1
# The bundled default config (package data, with its DBC and Zenoh file beside it). In a checkout
# data/ holds links to the repository's config/ files, the one copy that is edited, and this is
# config/locomon.yaml (the link resolved); in an installed wheel, the package's own file.
DEFAULT_CONFIG = (Path(__file__).resolve().parent / "data" / "locomon.yaml").resolve()


@dataclass(frozen=True)
class CanSettings:
    """``dbc_path``: the DBC (``can.dbc_file``, None when not given). Only ``run`` needs it (the
    frame contract with the concentrators, :func:`files_for_run`); offline a recording is decoded
    with the DBC when it exists, else with the layout generated from the config
    (:func:`~locomon_edge.frames.dbc.codec_for`)."""

    dbc_path: Path | None
    sample_rate_hz: float
    messages: dict[str, str] = field(hash=False)  # bogie -> DBC message name


@dataclass(frozen=True)
class Reference:
    """``reference.baseline_file`` (``baseline_path``) and what it holds (``baseline``): the
    commissioning reference values {"<bogie>.<module>.<name>": value} that replace Table 1
    (empty without a file; :func:`~locomon_edge.modules.baseline_from_document`)."""

    baseline_path: Path | None
    baseline: dict[str, float] = field(default_factory=dict, hash=False)


@dataclass(frozen=True)
class Config:
    """The whole validated configuration. ``sections`` keeps the raw mapping of sections
    that are parsed by other modules (signal chain, estimator, modules, diagnosis, daemon)."""

    path: Path
    config_hash: str
    vehicle: Vehicle
    can: CanSettings
    reference: Reference
    sections: dict[str, Any] = field(hash=False)
    shell: ShellSettings | None = field(default=None, hash=False)  # daemon:, zenoh:, outbox: (daemon_settings.py)
    diagnosis: DiagnosisSettings = field(default_factory=DiagnosisSettings, hash=False)  # diagnosis/settings.py
    signal_chain: SignalChainSettings = field(default_factory=SignalChainSettings)  # modules.py
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)  # modules.py
    modules: ModulesSettings | None = field(default=None, hash=False)  # modules.py
    plausibility: PlausibilitySettings = field(default_factory=PlausibilitySettings)  # plausibility.py
    commissioning: Commissioning | None = field(default=None, hash=False)  # applied to vehicle.channels_all


def _parse_can(sec: Section, base: Path, vehicle: Vehicle) -> CanSettings:
    raw = sec.raw("dbc_file", None)
    dbc = None
    if raw is not None:
        if not isinstance(raw, str) or not raw:
            sec.error("dbc_file", f"must be a path or null (got {raw!r})")
        else:
            dbc = base / raw  # may be absent: only `run` needs it (files_for_run)
    rate = sec.float("sample_rate_hz", positive=True)
    msec = sec.section("messages")
    # one message per instrumented bogie; a not-instrumented bogie's entry may stay (unused)
    messages = {b.name: msec.str(b.name) for b in vehicle.bogies}
    for b in vehicle.uninstrumented:
        msec.raw(b, None)
    msec.reject_unknown()
    sec.reject_unknown()
    return CanSettings(dbc, rate, messages)


def _parse_reference(sec: Section, base: Path) -> Reference:
    raw = sec.raw("baseline_file", None)
    path = None
    baseline: dict[str, float] = {}
    if raw is not None:
        if not isinstance(raw, str):
            sec.error("baseline_file", f"must be a path or null (got {raw!r})")
        else:
            path = base / raw
            if not path.is_file():
                sec.error("baseline_file", f"file not found: {path}")
            else:
                try:
                    baseline = baseline_from_document(json.loads(path.read_text(encoding="utf-8")))
                except (OSError, ValueError, TypeError, AttributeError) as e:  # unreadable, not JSON, wrong shape
                    sec.error("baseline_file", f"{path}: {e}")
    sec.reject_unknown()
    return Reference(path, baseline)


def _parse_commissioning(sec: Section, base: Path, vehicle: Vehicle, problems: Problems):
    """``commissioning: {file: PATH|null}``: the per-vehicle commissioning record (sensor gains from a
    tilt/flip test, surveyed positions; vehicle.parse_commissioning). Returns (record, raw data)."""
    raw = sec.raw("file", None)
    sec.reject_unknown()
    if raw is None:
        return None, None
    if not isinstance(raw, str):
        sec.error("file", f"must be a path or null (got {raw!r})")
        return None, None
    path = base / raw
    if not path.is_file():
        sec.error("file", f"file not found: {path}")
        return None, None
    try:
        data = load_yaml(path)
    except ConfigError as e:
        for p in e.problems:
            sec.error("file", f"{path}: {p}")
        return None, None
    rec = parse_commissioning(Section(data, f"commissioning[{path.name}]", problems), vehicle, str(path))
    return rec, data


# Sections parsed elsewhere; they must at least be mappings. Their owners validate them.
OTHER_SECTIONS = ("signal_chain", "estimator", "modules", "diagnosis", "daemon", "zenoh", "outbox", "plausibility")


def parse_config(data: Any, path: Path) -> Config:
    """Validate a parsed YAML document. Raises ConfigError listing every problem."""
    problems = Problems(str(path))
    top = Section(data, "", problems)
    version = top.int("schema_version")
    if version and version != SCHEMA_VERSION:
        top.error("schema_version", f"must be {SCHEMA_VERSION} (got {version!r})")
    vehicle = parse_vehicle(top.section("vehicle"), top.section("sensors"))
    if not problems:
        check_vehicle(vehicle, problems)
    vehicle_ok = not problems
    # Sections derived from the vehicle (modules, diagnosis) are checked once the vehicle is
    # valid: a broken vehicle would make every one of their entries fail too (a cascade that
    # hides the one real problem).
    derived = problems if not problems else Problems(str(path))
    base = path.parent
    can = _parse_can(top.section("can"), base, vehicle)
    reference = _parse_reference(top.section("reference", {}), base)
    commissioning, comm_data = (None, None)
    if vehicle_ok:  # the record refers to the vehicle's channels
        commissioning, comm_data = _parse_commissioning(top.section("commissioning", {}), base, vehicle, problems)
        vehicle = apply_commissioning(vehicle, commissioning)
    else:
        top.raw("commissioning", None)
    sections = {}
    for name in OTHER_SECTIONS:
        sections[name] = top.raw(name, {})
        if not isinstance(sections[name], dict):
            top.error(name, f"must be a mapping (got {sections[name]!r})")
            sections[name] = {}
    if not vehicle.bogies:  # no instrumented bogie (reported): nothing the derived sections could refer to
        sections["diagnosis"] = sections["modules"] = {}
    diagnosis = parse_diagnosis(Section(sections["diagnosis"], "diagnosis", derived), vehicle, derived)
    signal_chain = parse_signal_chain(Section(sections["signal_chain"], "signal_chain", problems), can.sample_rate_hz)
    estimator = parse_estimator(Section(sections["estimator"], "estimator", problems))
    plausibility = parse_plausibility(Section(sections["plausibility"], "plausibility", problems))
    modules = (_parse_modules_guarded(Section(sections["modules"], "modules", derived), vehicle, derived)
               if vehicle.bogies else None)
    shell = parse_daemon_settings(sections["daemon"], sections["zenoh"], sections["outbox"], base, problems)
    top.reject_unknown()
    problems.raise_if_any()
    # the core reads only its own sections: the daemon's short-gap limit goes into the signal chain's
    signal_chain = dataclasses.replace(signal_chain, short_gap_s=float(shell.daemon.short_gap_ms) / 1000.0)
    canon = repr(_canonical(data)) + (repr(_canonical(comm_data)) if comm_data is not None else "")
    digest = hashlib.sha256(canon.encode()).hexdigest()[:16]
    return Config(path, digest, vehicle, can, reference, sections, shell=shell, diagnosis=diagnosis,
                  signal_chain=signal_chain, estimator=estimator, modules=modules, commissioning=commissioning,
                  plausibility=plausibility)


def files_for_run(cfg: Config) -> list[tuple[str, Path | None, str]]:
    """(config key, path or None, why) of the files only ``run`` needs; ``analyze``, ``check-config
    --offline`` and the tools work without them: the DBC (how the concentrators encode the frames
    on the bus; offline a recording is decoded with the layout generated from the config) and the
    Zenoh session config (the daemon's link to the cab and the depot)."""
    zfile = cfg.shell.zenoh.config_file if cfg.shell is not None else None
    return [("can.dbc_file", cfg.can.dbc_path, "the frame layout the concentrators send on the bus"),
            ("zenoh.config_file", zfile, "the daemon's Zenoh session (cab and depot link)")]


def missing_for_run(cfg: Config) -> list[str]:
    """One problem line per file of :func:`files_for_run` that is not there."""
    out = []
    for key, path, why in files_for_run(cfg):
        if path is None:
            out.append(f"{key}: not given; `run` needs it ({why}); `analyze` works without it")
        elif not path.is_file():
            out.append(f"{key}: file not found: {path}; `run` needs it ({why}); `analyze` works without it")
    return out


def _parse_modules_guarded(sec: Section, vehicle: Vehicle, problems: Problems) -> ModulesSettings | None:
    """The modules section refers to the vehicle: parse it even when other sections have
    problems (all errors at once), unless a broken vehicle makes it impossible."""
    had = bool(problems)
    try:
        return parse_modules(sec, vehicle)
    except (KeyError, ValueError, IndexError, TypeError, AttributeError):
        if not had:
            raise
        return None


def _canonical(obj: Any) -> Any:
    if isinstance(obj, dict):
        return tuple(sorted((str(k), _canonical(v)) for k, v in obj.items()))
    if isinstance(obj, list):
        return tuple(_canonical(v) for v in obj)
    return obj


def _yaml_loader():
    """A SafeLoader that also reads ``1e6`` / ``30.0e6`` as floats (YAML 1.2 style)."""
    import re

    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(
            r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
            |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
            |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
            |[-+]?\.(?:inf|Inf|INF)
            |\.(?:nan|NaN|NAN))$""",
            re.X,
        ),
        list("-+0123456789."),
    )
    return Loader


def load_yaml(path: str | Path) -> Any:
    """Parse a YAML file (config, scenario) with YAML 1.2 floats; ConfigError on failure."""
    import yaml

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError([f"cannot read file: {e.strerror}"], str(path)) from e
    try:
        return yaml.load(text, Loader=_yaml_loader())  # noqa: S506 - SafeLoader subclass
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        raise ConfigError([f"{where}not valid YAML ({getattr(e, 'problem', e)})"], str(path)) from e


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Read and validate a YAML config file. ``overrides`` replaces top-level keys or
    dotted paths (``{"sensors.layout": "paper"}``) before validation."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    data = load_yaml(path)
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, last = dotted.split(".")
        for key in parents:
            node = node.setdefault(key, {}) if isinstance(node, dict) else node
        if isinstance(node, dict):
            node[last] = value
    return parse_config(data, path.resolve())
