"""What the core knows of each module of each bogie: its columns in the quantity vector, its
references and estimator (:class:`ModuleRuntime`), the rows over the body DOFs it reads
(:func:`module_functionals`, :func:`module_quantities`), the buses and channels it depends on
(:func:`module_needs`), the static rows of its estimates (:func:`estimate_layout`), where
its known terms come from (:func:`known_sources`) and the channel-noise model of bias
compensation (:func:`noise_model`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..estimation.rls import RecursiveLeastSquares
from ..identifiability import ModuleIdentifiability
from ..kinematics import DofIndex, relative_row
from ..modules import (ModuleSpec, bearing_compliance_terms, element_direction, frame_side, module_lever, output_weights,
                       parameter_elements, reference_value)
from ..records import ParameterEstimate

ESTIMATE_FIELDS = tuple(f.name for f in dataclasses.fields(ParameterEstimate))
# estimates() builds one record per row on every call, and a frozen dataclass's __init__ sets each
# field through object.__setattr__, which costs more than the rest of the call. A record without
# __slots__ and __post_init__ is equally made by filling the __dict__ of object.__new__(cls), as
# copy and pickle do (tested equal to the constructor's); the core builds its records that way.
if hasattr(ParameterEstimate, "__slots__") or hasattr(ParameterEstimate, "__post_init__"):
    raise TypeError("ParameterEstimate has __slots__ or __post_init__: the core's records must go through its constructor")


@dataclass
class ModuleRuntime:
    """One module of one bogie: its columns in the quantity vector, references, RLS.

    The arrays ``known_acc`` and ``comp_hist`` are views into the core's flat arrays (at
    ``known_off`` and ``comp_off``), which the fused kernel updates in place."""

    bogie: str
    spec: ModuleSpec
    q_cols: np.ndarray  # (n_params,) index of each column's quantity
    slots: np.ndarray  # (n_params,) 0 stiffness, 1 damping
    q_out: int
    inertia: float
    reference: np.ndarray  # (n_params,) SI
    scale: np.ndarray  # (n_params,) normalisation (Table 1 reference)
    elements: tuple[tuple[str, ...], ...]
    rls: RecursiveLeastSquares
    ident: ModuleIdentifiability | None = None
    resolvability: tuple = None  # per estimate row (parameters, then combinations): (resolvable, reason)
    frozen: bool = True
    known_cols: np.ndarray = None  # (n_known,) quantity index of each known term
    known_slots: np.ndarray = None
    known_ref: np.ndarray = None  # reference value of each known term's coefficient
    known_acc: np.ndarray = None  # (n_known, n_params): discounted sum of w x' x_known
    known_off: int = 0  # where known_acc starts in the core's flat known-term array
    slot_index: list = None  # per slot (0, 1): (column positions, quantity indices)
    comp: tuple = None  # bearing compliance (channels only): (q_bear (n_p,), q_motor_z, cx (n_p,), cy)
    comp_hist: np.ndarray = None  # (2, 2 n_p + 2) its raw values at t-1, t-2 (see MonitoringCore._compliant_xy)
    comp_off: int = 0  # where comp_hist starts in the core's flat compliance array
    known_src: list = None  # per known term (source module index or None, parameter index, reference); see known_sources
    layout: tuple = None  # the static rows of its estimates (see estimate_layout)
    online_rows: tuple = None  # per estimate row its weights on the normalised theta and its reference (MonitoringCore._row_weights)

    @property
    def key(self) -> str:
        return f"{self.bogie}.{self.spec.name}"


def module_functionals(vehicle, index: DofIndex, bogie: str, spec: ModuleSpec):
    """Rows over the DOFs: one per parameter (eq. (1) of modules.py), then the output functional
    w (``modules.output_weights``: the output DOF of the frame, or a motor's moment about its axle)."""
    rows, elements, refs = [], [], []
    for p in tuple(spec.parameters) + tuple(k.as_parameter() for k in spec.known):
        els = parameter_elements(vehicle, bogie, p)
        row = np.zeros(index.n)
        for e in els:
            fb, pf, ob, po = frame_side(e)
            u = element_direction(e, p.direction)
            g = module_lever(vehicle, bogie, spec, e, u)
            row += g * relative_row(index, vehicle, ob, po, fb, pf, u)
        rows.append(row)
        elements.append(tuple(e.id for e in els))
        refs.append(reference_value(vehicle, bogie, p, els))
    body, w, inertia = output_weights(vehicle, bogie, spec)
    out = np.zeros(index.n)
    o = index.offset[body]
    out[o:o + 6] = w
    return np.array(rows), out, tuple(elements), np.array(refs), float(inertia)


def module_quantities(vehicle, index: DofIndex, modules_settings, source: str):
    """The quantity vector of every enabled module of every bogie: (functionals (n_q, n_dof), the
    quantities' names, per module (bogie, spec, first quantity, elements, references, inertia,
    bearing-compliance terms or None)). A module's quantities are its parameters' columns, its
    known terms' columns and its output; a module with bearing compliance (channel source only)
    adds each parameter's row again (its second derivative, slot 2) and the motor's vertical
    acceleration at its cg."""
    rows, names, pending = [], [], []
    for bg in vehicle.bogies:
        for spec in modules_settings.modules:
            if not spec.enabled:
                continue
            C, out, elements, refs, inertia = module_functionals(vehicle, index, bg.name, spec)
            base = len(rows)
            rows.extend(C)
            rows.append(out)
            names.extend(f"{bg.name}.{spec.name}.{p.name}" for p in spec.parameters)
            names.extend(f"{bg.name}.{spec.name}.known.{k.name}" for k in spec.known)
            names.append(f"{bg.name}.{spec.name}.output")
            comp = None
            if spec.bearing_compliance and source == "channels":
                motor, c_axle, kb, mass, levers = bearing_compliance_terms(vehicle, bg.name, spec)
                q_bear = np.arange(len(rows), len(rows) + len(spec.parameters))
                rows.extend(C[:len(spec.parameters)])
                names.extend(f"{bg.name}.{spec.name}.bearing.{p.name}" for p in spec.parameters)
                mz = np.zeros(index.n)
                mz[index.offset[motor] + 2] = 1.0
                rows.append(mz)
                names.append(f"{bg.name}.{spec.name}.bearing.motor_z")
                comp = (q_bear, len(rows) - 1, np.array([c_axle / (kb * g) for g in levers]), -c_axle * mass / kb)
            pending.append((bg.name, spec, base, elements, refs, inertia, comp))
    return np.array(rows), tuple(names), pending


def module_needs(modules: list[ModuleRuntime], vehicle, bogie_names: tuple[str, ...], kin, front) -> dict:
    """Which buses and columns each module reads (the carbody is seen from both buses), so that
    a bridged frame or a lost channel gates exactly the modules that depend on it: per module
    key (bus indices into ``bogie_names``, channel columns of ``vehicle.channels_all``). Without
    kinematics (``kin`` None: the truth source) the columns are the module's quantities and the
    bus its own bogie's."""
    needs = {}
    for m in modules:
        qs = np.concatenate([m.q_cols, m.known_cols, [m.q_out]]
                            + ([m.comp[0], [m.comp[1]]] if m.comp is not None else [])).astype(int)
        if kin is not None:
            dep = np.abs(kin.M[qs]).sum(axis=0)
            if front.gravity:
                dep = dep + np.abs(kin.N[qs] @ kin.Q).sum(axis=0)
            used = dep > 1e-9 * max(dep.max(), 1e-300)  # pinv leaves 1e-17 dust
            cols = kin.used[used]
            need = sorted({bogie_names.index(vehicle.channels_all[c].bogie) for c in cols})
        else:
            cols = qs
            need = [bogie_names.index(m.bogie)]
        needs[m.key] = (np.array(need, int), np.asarray(cols, int))
    return needs


def known_sources(modules: list[ModuleRuntime], m: ModuleRuntime) -> list:
    """Per known term of m: (source module index or None, parameter index, reference value)
    (built once, kept in ``m.known_src``)."""
    src = m.known_src
    if src is None:
        src = []
        for k, kt in enumerate(m.spec.known):
            if kt.value == "reference":
                src.append((None, -1, float(m.known_ref[k])))
            else:
                src_mod, src_par = kt.value.split(".")
                i = next(i for i, mm in enumerate(modules) if mm.bogie == m.bogie and mm.spec.name == src_mod)
                src.append((i, modules[i].spec.names.index(src_par), 0.0))
        m.known_src = src
    return src


def estimate_layout(m: ModuleRuntime, baseline: dict):
    """Static rows of the module's estimates (built once, kept in ``m.layout``): parameters, then
    combinations, as (combination weights W, its rows as a tuple, per-row record templates
    {field: value} of the static fields, per-row identifiability). ``baseline`` replaces the
    Table 1 reference of a row ({"<bogie>.<module>.<name>": value})."""
    lay = m.layout
    if lay is not None:
        return lay
    n = len(m.spec.parameters)
    combos = m.ident.combinations
    W = np.zeros((len(combos), n))
    for i, c in enumerate(combos):
        W[i] = c.weights
    rows = [(p.name, p.quantity, m.elements[j], p.unit, bool(m.ident.identifiable[j]), float(m.reference[j]),
             f"{m.key}.{p.name}") for j, p in enumerate(m.spec.parameters)]
    rows += [(c.name, c.quantity, tuple(dict.fromkeys(e for j in c.members for e in m.elements[j])),
              m.spec.parameters[c.members[0]].unit, bool(c.identifiable), float(c.weights @ m.reference),
              f"{m.key}.{c.name}") for c in combos]
    get = baseline.get
    res = m.resolvability or ((True, None),) * len(rows)
    templates = [dict(zip(ESTIMATE_FIELDS, (m.bogie, m.spec.name, name, quantity, els, None, None, get(key, ref),
                                            unit, ident, None, None, None, None, ok, why), strict=True))
                 for (name, quantity, els, unit, ident, ref, key), (ok, why) in zip(rows, res)]
    # a row that is not resolvable is never settled: it enters the settled test as not identifiable
    m.layout = (W, tuple(W), templates, [r[4] and ok for r, (ok, _) in zip(rows, res)])
    return m.layout


def noise_model(estimator, fs_hz: float, kin, front):
    """Per-tick noise covariance of the scaled regressors and their cross-covariance with Y
    for white channel noise (``estimator.sensor_noise_ug_per_sqrt_hz``) through kinematics +
    chain: a function of a :class:`ModuleRuntime` returning (sigma_xx, sigma_xy)."""
    sigma2 = (estimator.sensor_noise_ug_per_sqrt_hz * 1e-6 * 9.80665) ** 2 * fs_hz / 2.0
    n_imp = None
    hm = front.chain.impulse_response(n_imp)  # (3, n)
    maps = [(kin.M, hm)]
    if front.gchain is not None:
        hg = front.gchain.impulse_response(hm.shape[1])
        maps.append((-(kin.N @ kin.Q), hg))

    def cov(i, ki, j, kj):
        total = 0.0
        for A, ha in maps:
            for B, hb in maps:
                total += float(A[i] @ B[j]) * float(ha[ki] @ hb[kj])
        return sigma2 * total

    def build(m: ModuleRuntime):
        n = len(m.q_cols)
        sxx = np.zeros((n, n))
        sxy = np.zeros(n)
        for a in range(n):
            for b in range(a, n):
                sxx[a, b] = sxx[b, a] = cov(m.q_cols[a], m.slots[a], m.q_cols[b], m.slots[b]) * m.scale[a] * m.scale[b]
            sxy[a] = cov(m.q_cols[a], m.slots[a], m.q_out, 2) * m.scale[a] * m.inertia
        return sxx, sxy

    return build
