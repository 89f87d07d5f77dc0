"""The estimation settings as data: ``signal_chain:``, ``estimator:`` and ``modules:``.

Pure parsers (``parse_signal_chain``, ``parse_estimator``, ``parse_modules``) turn the YAML
sections into frozen dataclasses; every problem names its key path and bad value.

The three modules of the paper (Liu & Bevan 2025, section 4.2) are described in the config, not
in code. A module is ``Y = I * a_out`` (I the frame's mass or yaw inertia, a_out the frame's
acceleration along/about ``output.dof``) regressed on one column per parameter:

    X_j = sum_e g_e * m_e                                                          (1)

over the elements e the parameter stands for, where m_e is the relative displacement (stiffness)
or velocity (damping) of the *other* body with respect to the frame, along the element's axis
``u_e`` at its attachment points, and g_e is the element's generalised-force coefficient on the
output DOF: ``u_e . dof`` for a translation, ``((p_e - cg) x u_e) . axis`` for a rotation (p_e
the frame's attachment point). The force an element puts on the frame is ``+k m_e u_e``, so (1)
gives ``Y = sum_j theta_j X_j`` with positive stiffness and damping, for any geometry.

The paper writes the same column as ``X_j = sign * scale * D_j`` (``2 Dpy1``, ``-2 Dpy3 lp``,
``4 Dsx ds``...). Both are computed from the element positions (:func:`column_factor`):
scale = sum_e |g_e|, sign = the sign of g_e where all elements agree (+1 where they do not: the
paper's D_j is then itself a signed combination, e.g. Ksy in yaw). ``scale`` (e.g. ``"2 lp"``)
and ``sign`` in the config are optional checks: when given they must agree with the computed
factor or the config is refused naming the module, the column and both values; a new vehicle
needs only its bodies, elements and sensors. The geometry symbols (dp, lp, ds, ls, dd) that a
``scale`` may use are derived from element positions (``geometry:``).

Not in the paper: a module may write the balance of another body tied to the frame, ``output:
{body: traction_motor, axle_slot: N, dof: pitch, about: axle}`` (the per-motor nose-link modules):
Y = I_axle * (w . a_motor), the moments of the motor's inertia forces about its axle centre line,
where the motor bearings' forces pass (:func:`output_weights`); the link's reaction on the motor
gives g_e = -((p_motor - axle) x u) . axis (:func:`module_lever`).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace

from .schema import Section
from .vehicle import Element, Vehicle

DOFS = ("x", "y", "z", "roll", "pitch", "yaw")
TRANSLATIONS = ("x", "y", "z")
_AXIS_OF_ROTATION = {"roll": 0, "pitch": 1, "yaw": 2}
_UNIT = {"displacement": "N/m", "velocity": "N s/m"}
_SCALE_RE = re.compile(r"^\s*([0-9]+(?:\.[0-9]*)?)\s*(?:\*\s*)?([A-Za-z_][A-Za-z_0-9]*)?\s*$")


# ----------------------------------------------------------------------------------------
# settings records


@dataclass(frozen=True)
class SignalChainSettings:
    """Causal chain from accelerations to (displacement, velocity, acceleration) slots.

    ``band_hz`` band-pass corners; ``highpass_order`` / ``lowpass_order`` Butterworth orders of
    its two skirts; ``leak_corner_hz`` drift control of the leaky integrators; ``derivative_form``
    the paper's Fig. 4 form (every regressor and the output differentiated once);
    ``gravity_correction`` removes g * tilt from horizontal channels (exactly, in the filtered
    domain, see :mod:`locomon_edge.kinematics`); ``settle_tol`` the impulse-response level below
    which the chain counts as settled after a (re)start; ``gap_settle_s`` ticks gated out after a
    bridged/invalid tick; ``short_gap_s`` the longest lost/invalid stretch that is gated by itself,
    without ``gap_settle_s`` after it (the daemon's ``daemon.short_gap_ms``, set by config.py)."""

    band_hz: tuple[float, float] = (0.4, 25.0)
    highpass_order: int = 3
    lowpass_order: int = 2
    leak_corner_hz: float = 0.05
    derivative_form: bool = True
    gravity_correction: bool = True
    settle_tol: float = 0.01
    gap_settle_s: float = 0.5
    short_gap_s: float = 0.003  # daemon_settings.SHORT_GAP_MS


@dataclass(frozen=True)
class EstimatorSettings:
    """RLS settings (see :mod:`locomon_edge.estimation.rls`). Parameters are estimated relative to
    their reference value (theta' = theta / reference), so ``p0_std_relative`` is the prior std
    as a multiple of the reference. ``algorithm``: ``rls`` (the paper's plain RLS) or
    ``bias_compensated`` (errors-in-variables compensation with the sensor noise
    ``sensor_noise_ug_per_sqrt_hz`` propagated through the kinematics and the chain)."""

    algorithm: str = "rls"
    forgetting_factor: float = 1.0
    theta0: str = "zero"  # "zero" | "reference"
    p0_std_relative: float = 100.0
    batch_s: float = 1.0
    settle_s: float | None = None  # None: the chain's own settling time
    min_used_s: float = 5.0  # an estimate counts as settled after this much used data
    sensor_noise_ug_per_sqrt_hz: float = 100.0
    bc_min_pivot_ratio: float = 0.1
    # following a change that starts after hours in service (estimation.tracking.TrackingRLS): a parallel
    # short-memory estimate and a change test that restarts the published one
    tracking: bool = False
    tracking_short_memory_s: float = 10.0
    tracking_z_threshold: float = 5.0
    tracking_confirm_s: float = 2.0
    tracking_min_change_relative: float = 0.1
    # online resolvability and settling (core.monitor, identifiability.near_dependence; defaults
    # justified in docs/estimation.md): a row whose error gain or variance inflation exceeds these
    # is not resolvable; a row is settled only once its honest std is below settled_std_relative
    # of its reference
    max_error_gain: float = 50.0
    max_variance_inflation: float = 100.0
    settled_std_relative: float = 0.10


@dataclass(frozen=True)
class ParameterSpec:
    """One parameter of a module (paper section 4.2). ``positions`` are bogie-local
    (``1L`` = the bogie's first axle slot), ``motion`` displacement (stiffness) or velocity
    (damping), ``direction`` x/y/z, ``scale`` / ``sign`` the paper's factor, computed from the
    geometry (:func:`column_factor`); ``scale_expr`` the config's expression, or the computed value
    written out when the config gives none."""

    name: str
    quantity: str
    kind: str
    positions: tuple[str, ...]
    motion: str
    direction: str
    scale_expr: str
    scale: float
    sign: float

    @property
    def unit(self) -> str:
        return _UNIT[self.motion]


@dataclass(frozen=True)
class KnownTerm:
    """A force the paper's module leaves out, moved to the output side with a coefficient taken
    from another module's estimate (``value: lateral.Csy``) or the reference (``value: reference``):
    Y' = Y - c * X_known, X_known built like a parameter column (modules.py eq. (1)). Example: the
    secondary lateral dampers at x = +-0.5 m put a yaw moment on the frame that the paper's yaw
    module would otherwise absorb into Csx (a bias of several per cent with the shipped vehicle)."""

    name: str
    kind: str
    positions: tuple[str, ...]
    motion: str
    direction: str
    value: str  # "<module>.<parameter>" | "reference"

    def as_parameter(self) -> ParameterSpec:
        return ParameterSpec(self.name, self.kind, self.kind, self.positions, self.motion, self.direction, "1", math.nan, 1.0)


@dataclass(frozen=True)
class ModuleSpec:
    """``output_body`` the body whose balance the module writes (``bogie_frame``, or a per-axle body
    such as ``traction_motor`` with ``output_axle_slot`` 1..3); ``about`` the moment reference of a
    rotation: ``cg`` (the body's centre of gravity) or ``axle`` (the centre of its axle, the hinge
    line of a nose-suspended motor), see :func:`output_weights`. ``bearing_compliance`` (key
    ``bearing_compliance``, default true for ``about: axle``): the channel path models the motor
    bearings' flexibility with their configured stiffness (:func:`bearing_compliance_terms`)."""

    name: str
    output_dof: str  # one of DOFS, of the output body
    parameters: tuple[ParameterSpec, ...]
    enabled: bool = True
    known: tuple[KnownTerm, ...] = ()
    output_body: str = "bogie_frame"
    output_axle_slot: int = 0  # 0: a per-bogie body (the frame)
    about: str = "cg"  # "cg" | "axle"
    bearing_compliance: bool = False  # see :func:`bearing_compliance_terms` (``about: axle`` only)
    known_from_other_modules: bool = True  # see :func:`complete_known_terms`

    @property
    def inertia_index(self) -> int | None:
        """None for a translation (mass), else 0/1/2 for roll/pitch/yaw inertia."""
        return _AXIS_OF_ROTATION.get(self.output_dof)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)


@dataclass(frozen=True)
class ModulesSettings:
    geometry: dict  # symbol -> metres (hash=False)
    modules: tuple[ModuleSpec, ...]

    def module(self, name: str) -> ModuleSpec:
        for m in self.modules:
            if m.name == name:
                return m
        raise KeyError(f"no module {name!r}")

    def __hash__(self) -> int:  # geometry is a dict
        return hash(self.modules)


# ----------------------------------------------------------------------------------------
# geometry helpers shared with the numeric side


def vehicle_position(position: str, axles: tuple[int, ...]) -> str:
    """Bogie-local position (``1L``) -> vehicle position (``4L`` on bogie B)."""
    if position[:1].isdigit():
        slot = int(position[0])
        if not 1 <= slot <= len(axles):
            raise KeyError(f"{position} (axle slots are 1..{len(axles)})")
        return f"{axles[slot - 1]}{position[1:]}"
    return position


def frame_side(e: Element) -> tuple[str, tuple[float, float, float], str, tuple[float, float, float]]:
    """(frame body, frame attachment point, other body, other point) of an element on the frame.
    Raises ValueError if the element does not act on a bogie frame."""
    if e.body_b.endswith("bogie_frame"):
        return e.body_b, e.point_b_m, e.body_a, e.point_a_m
    if e.body_a.endswith("bogie_frame"):
        return e.body_a, e.point_a_m, e.body_b, e.point_b_m
    raise ValueError(f"element {e.id} does not act on a bogie frame")


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def element_direction(e: Element, direction: str) -> tuple[float, float, float]:
    """The unit vector the parameter acts along: a bushing's x/y/z, an axial element's axis."""
    if e.type == "bushing":
        return {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}[direction]
    return e.directions[0]


def element_component(e: Element, direction: str) -> int:
    """Index into the element's stiffness/damping tuples for this direction."""
    return "xyz".index(direction) if e.type == "bushing" else 0


def lever(e: Element, u, frame_cg, dof: str) -> float:
    """Generalised-force coefficient g_e of a unit force +u at the frame attachment point."""
    _, p, _, _ = frame_side(e)
    if dof in TRANSLATIONS:
        return u["xyz".index(dof)]
    r = (p[0] - frame_cg[0], p[1] - frame_cg[1], p[2] - frame_cg[2])
    return _cross(r, u)[_AXIS_OF_ROTATION[dof]]


def output_body_name(vehicle: Vehicle, bogie: str, spec: ModuleSpec) -> str:
    """Vehicle body name of the module's output body on this bogie (``A.traction_motor_1``)."""
    if spec.output_axle_slot:
        return f"{bogie}.{spec.output_body}_{vehicle.bogie(bogie).axles[spec.output_axle_slot - 1]}"
    return f"{bogie}.{spec.output_body}"


def reference_point(vehicle: Vehicle, bogie: str, spec: ModuleSpec) -> tuple[float, float, float]:
    """Moment reference of the module: the output body's cg, or (``about: axle``) its axle's centre
    (the wheelset's cg: the motor bearings' line passes through it)."""
    body = vehicle.bodies[output_body_name(vehicle, bogie, spec)]
    if spec.about == "axle":
        return vehicle.bodies[f"{bogie}.wheelset_{vehicle.bogie(bogie).axles[spec.output_axle_slot - 1]}"].cg_m
    return body.cg_m


def module_lever(vehicle: Vehicle, bogie: str, spec: ModuleSpec, e: Element, u) -> float:
    """g_e of eq. (1) for the module's output body: the frame as in :func:`lever`; another body b
    that the element ties to the frame takes the reaction -f u at its own attachment point, so
    g_e = -((p_b - ref) x u) . axis (- u . dof for a translation), with m_e still the motion of b
    relative to the frame. Raises ValueError if the element does not act on the output body."""
    fb, _, ob, po = frame_side(e)
    name = output_body_name(vehicle, bogie, spec)
    if spec.output_body == "bogie_frame":
        if fb != name:
            raise ValueError(f"element {e.id} does not act on {name}")
        return lever(e, u, vehicle.bodies[name].cg_m, spec.output_dof)
    if ob != name:
        raise ValueError(f"element {e.id} does not act on {name}")
    if spec.output_dof in TRANSLATIONS:
        return -u["xyz".index(spec.output_dof)]
    ref = reference_point(vehicle, bogie, spec)
    r = (po[0] - ref[0], po[1] - ref[1], po[2] - ref[2])
    return -_cross(r, u)[_AXIS_OF_ROTATION[spec.output_dof]]


def output_weights(vehicle: Vehicle, bogie: str, spec: ModuleSpec) -> tuple[str, tuple[float, ...], float]:
    """(body, w (6,), I) with Y = I * (w . a_body) the module's output, a_body the body's cg
    accelerations (x, y, z, roll, pitch, yaw). A translation: w = e_dof, I = mass. A rotation about
    the cg: w = e_dof, I = the principal inertia. About another point ref (``about: axle``): the
    moment of the inertia forces about ref, I_k alpha_k + m ((c - ref) x a_cg)_k, written with
    I = I_k + m |(c - ref) perpendicular to axis k|^2 (the inertia about the axle line) and w = those
    weights / I. The forces through ref (the motor bearings on the axle) then drop out."""
    name = output_body_name(vehicle, bogie, spec)
    body = vehicle.bodies[name]
    w = [0.0] * 6
    if spec.output_dof in TRANSLATIONS:
        w[DOFS.index(spec.output_dof)] = 1.0
        return name, tuple(w), float(body.mass_kg)
    k = _AXIS_OF_ROTATION[spec.output_dof]
    ref = reference_point(vehicle, bogie, spec)
    r = [body.cg_m[i] - ref[i] for i in range(3)]
    w[3 + k] = float(body.inertia_kg_m2[k])
    for j in range(3):
        ej = [0.0, 0.0, 0.0]
        ej[j] = 1.0
        w[j] = body.mass_kg * _cross(r, ej)[k]
    perp2 = sum(r[i] ** 2 for i in range(3) if i != k)
    inertia = float(body.inertia_kg_m2[k] + body.mass_kg * perp2)
    return name, tuple(x / inertia for x in w), inertia


def bearing_compliance_terms(vehicle: Vehicle, bogie: str, spec: ModuleSpec):
    """(motor body, c_axle, k_bearings, m_motor, levers) of a module about a motor's axle whose
    bearings (``RIGID_KINDS`` elements on the motor, vertical stiffness summed: k_b) are not rigid.

    The sensors give the motor's motion at the axle line from the wheelset (bearings rigid); the
    bearings deflect by delta = -(m a_cg,z + F)/k_b (the motor's vertical balance, F = sum_j theta_j
    X_j / g_j the parameters' vertical force, g_j their lever), which the output misses by c_axle
    delta'' (c_axle: the output's weight on the motor's z at the axle line with the link end's z
    held, -m dx - I_axle/lm on a cg behind the axle). Moved into the regression (exact in theta):

        Y - (c_axle m / k_b) a_cg,z'' = sum_j theta_j (X_j + c_axle / (k_b g_j) X_j'')

    Raises ValueError when the module is not about a motor's axle, has no bearings or its
    parameters are not single-lever vertical elements on the motor."""
    if spec.about != "axle" or not spec.output_axle_slot:
        raise ValueError(f"bearing_compliance needs a module about a motor's axle (module {spec.name})")
    if spec.known:
        raise ValueError("bearing_compliance does not take known terms (set bearing_compliance: false)")
    name = output_body_name(vehicle, bogie, spec)
    body = vehicle.bodies[name]
    bearings = [e for e in vehicle.elements if e.kind in ("motor_bearing",) and name in (e.body_a, e.body_b)]
    kb = sum(e.stiffness_n_per_m[element_component(e, "z")] for e in bearings if e.stiffness_n_per_m)
    if not bearings or not kb > 0:
        raise ValueError(f"{name} has no motor_bearing elements with a vertical stiffness")
    k = _AXIS_OF_ROTATION.get(spec.output_dof)
    if k != 1:
        raise ValueError(f"bearing_compliance needs the motor's pitch balance (got dof {spec.output_dof!r})")
    ref = reference_point(vehicle, bogie, spec)
    _, w, inertia = output_weights(vehicle, bogie, spec)
    levers, xn = [], None
    for p in spec.parameters:
        els = parameter_elements(vehicle, bogie, p)
        gs = set()
        for e in els:
            u = element_direction(e, p.direction)
            if p.direction != "z":
                raise ValueError(f"bearing_compliance: {e.id} must act along z (got {p.direction!r})")
            gs.add(round(module_lever(vehicle, bogie, spec, e, u), 12))
            xn = frame_side(e)[3][0]
        if len(gs) != 1:
            raise ValueError(f"bearing_compliance: {p.name} elements have different levers {sorted(gs)}")
        levers.append(gs.pop())
    # z_p = z_cg - (x_p - x_cg) pitch: with z at the link end (xn) held, d(z_cg)/d(z_axle) and
    # d(pitch)/d(z_axle) give the output's weight on the axle line's z
    xa, xc = ref[0], body.cg_m[0]
    dpitch = 1.0 / (xn - xa)
    dz = 1.0 + (xa - xc) * dpitch
    c_axle = inertia * (w[2] * dz + w[4] * dpitch)
    return name, float(c_axle), float(kb), float(body.mass_kg), tuple(float(g) for g in levers)


def parameter_elements(vehicle: Vehicle, bogie: str, p: ParameterSpec) -> tuple[Element, ...]:
    bg = vehicle.bogie(bogie)
    ids = [f"{bogie}.{p.kind}.{vehicle_position(pos, bg.axles)}" for pos in p.positions]
    return tuple(vehicle.element(i) for i in ids)


def reference_value(vehicle: Vehicle, bogie: str, p: ParameterSpec, elements_override=None) -> float:
    """Mean over the parameter's elements of the stiffness (displacement) or damping
    (velocity) along its direction (Table 1 values in the config, per element)."""
    els = elements_override or parameter_elements(vehicle, bogie, p)
    vals = []
    for e in els:
        k = element_component(e, p.direction)
        vals.append((e.stiffness_n_per_m if p.motion == "displacement" else e.damping_n_s_per_m)[k])
    return float(sum(vals) / len(vals))


# ----------------------------------------------------------------------------------------
# parsers


def parse_signal_chain(sec: Section, sample_rate_hz: float) -> SignalChainSettings:
    d = SignalChainSettings()
    band = sec.floats("band_hz", list(d.band_hz), length=2)
    if len(band) != 2:
        band = d.band_hz
    nyq = sample_rate_hz / 2.0 if sample_rate_hz and math.isfinite(sample_rate_hz) else math.inf
    if not (0.0 < band[0] < band[1] < nyq):
        sec.error("band_hz", f"must be [low, high] with 0 < low < high < fs/2 = {nyq:g} Hz (got {list(band)})")
    hp = sec.int("highpass_order", d.highpass_order, min=1, max=8)
    lp = sec.int("lowpass_order", d.lowpass_order, min=1, max=8)
    leak = sec.float("leak_corner_hz", d.leak_corner_hz, positive=True)
    if math.isfinite(leak) and len(band) == 2 and leak >= band[0]:
        sec.error("leak_corner_hz", f"must lie well below the band's low corner {band[0]:g} Hz (got {leak!r})")
    deriv = sec.bool("derivative_form", d.derivative_form)
    grav = sec.bool("gravity_correction", d.gravity_correction)
    if grav and not deriv and hp < 3:
        sec.error(
            "highpass_order",
            f"gravity_correction in the plain form needs highpass_order >= 3, else an accelerometer "
            f"offset leaks through the four-fold integrated roll into the regressors (got {hp!r})",
        )
    tol = sec.float("settle_tol", d.settle_tol, min=1e-6, max=0.5)
    gap = sec.float("gap_settle_s", d.gap_settle_s, min=0.0)
    sec.reject_unknown()
    return SignalChainSettings((band[0], band[1]), hp, lp, leak, deriv, grav, tol, gap)


def parse_estimator(sec: Section) -> EstimatorSettings:
    d = EstimatorSettings()
    algo = sec.str("algorithm", d.algorithm, choices=["rls", "bias_compensated"])
    lam = sec.float("forgetting_factor", d.forgetting_factor, min=0.9, max=1.0)
    if math.isfinite(lam) and lam <= 0.9:
        sec.error("forgetting_factor", f"must be in (0.9, 1] (got {lam!r})")
    theta0 = sec.str("theta0", d.theta0, choices=["zero", "reference"])
    p0 = sec.float("p0_std_relative", d.p0_std_relative, positive=True)
    batch = sec.float("batch_s", d.batch_s, positive=True)
    raw_settle = sec.raw("settle_s", None)
    settle = None
    if raw_settle is not None:
        settle = sec.float("settle_s", min=0.0)
    min_used = sec.float("min_used_s", d.min_used_s, min=0.0)
    noise = sec.float("sensor_noise_ug_per_sqrt_hz", d.sensor_noise_ug_per_sqrt_hz, min=0.0)
    ratio = sec.float("bc_min_pivot_ratio", d.bc_min_pivot_ratio, min=0.0, max=1.0)
    tsec = sec.section("tracking", {})
    tracking = tsec.bool("enabled", d.tracking)
    short = tsec.float("short_memory_s", d.tracking_short_memory_s, positive=True)
    z = tsec.float("z_threshold", d.tracking_z_threshold, positive=True)
    confirm = tsec.float("confirm_s", d.tracking_confirm_s, min=0.0)
    min_change = tsec.float("min_change_relative", d.tracking_min_change_relative, min=0.0)
    tsec.reject_unknown()
    gain = sec.float("max_error_gain", d.max_error_gain, positive=True)
    vif = sec.float("max_variance_inflation", d.max_variance_inflation, min=1.0)
    std_rel = sec.float("settled_std_relative", d.settled_std_relative, positive=True)
    sec.reject_unknown()
    return EstimatorSettings(algo, lam, theta0, p0, batch, settle, min_used, noise, ratio,
                             tracking, short, z, confirm, min_change, gain, vif, std_rel)


def _derive_geometry(gsec: Section, vehicle: Vehicle) -> tuple[dict[str, float], dict[str, str]]:
    """(symbol -> mean |coordinate of the frame attachment point - frame cg| over the elements,
    symbol -> why it has no value). A symbol whose elements are not symmetric has no single value:
    it is an error only where a ``scale`` uses it (the computed factors do not need it)."""
    out: dict[str, float] = {}
    undefined: dict[str, str] = {}
    bogie = vehicle.bogies[0].name
    cg = vehicle.bodies[f"{bogie}.bogie_frame"].cg_m
    for sym, _ in gsec.items():
        s = gsec.section(sym)
        kind = s.str("kind")
        coord = s.str("coordinate", choices=["x", "y", "z"])
        positions = s.strs("positions", None) if s.has("positions") else None
        s.reject_unknown()
        if not kind or coord not in ("x", "y", "z"):
            continue
        els = vehicle.elements_of(bogie, kind)
        if not els:
            s.error("kind", f"no element kind {kind!r} in vehicle.bogie.elements")
            continue
        if positions:
            bg = vehicle.bogie(bogie)
            want = {vehicle_position(p, bg.axles) for p in positions}
            unknown = want - {e.position for e in els}
            if unknown:
                s.error("positions", f"no {kind} at {sorted(unknown)} (got {list(positions)})")
            els = tuple(e for e in els if e.position in want)
        if not els:
            continue
        i = "xyz".index(coord)
        vals = []
        for e in els:
            try:
                _, p, _, _ = frame_side(e)
            except ValueError:
                s.error("kind", f"{kind} does not act on the bogie frame (got {kind!r})")
                break
            vals.append(abs(p[i] - cg[i]))
        if not vals:
            continue
        if max(vals) - min(vals) > 1e-3:
            undefined[sym] = f"{kind} elements are not symmetric in {coord}: distances {sorted(set(vals))} m"
            continue
        out[sym] = sum(vals) / len(vals)
    return out, undefined


def _parse_scale(ps: Section, geometry: dict[str, float], undefined: dict[str, str]) -> tuple[str, float]:
    raw = ps.raw("scale")
    expr = str(raw) if isinstance(raw, (int, float)) and not isinstance(raw, bool) else raw
    if not isinstance(expr, str):
        ps.error("scale", f"must be a factor such as '2', '4' or '2 dp' (got {raw!r})")
        return "1", math.nan
    m = _SCALE_RE.match(expr)
    if not m:
        ps.error("scale", f"must be a number optionally times a geometry symbol, e.g. '2 lp' (got {expr!r})")
        return expr, math.nan
    value = float(m.group(1))
    sym = m.group(2)
    if sym:
        if sym in undefined:
            ps.error("scale", f"geometry symbol {sym!r} has no single value: {undefined[sym]}; leave scale out "
                              f"(it is computed from the element positions) (got {expr!r})")
            return expr, math.nan
        if sym not in geometry:
            ps.error("scale", f"unknown geometry symbol {sym!r}; defined in modules.geometry: {sorted(geometry)} (got {expr!r})")
            return expr, math.nan
        value *= geometry[sym]
    return expr, value


def parse_modules(sec: Section, vehicle: Vehicle) -> ModulesSettings:
    """Parse ``modules:`` (geometry symbols + the three modules) and check every parameter
    against the vehicle geometry (elements exist and act on the frame, direction, scale, sign)."""
    geometry, undefined = _derive_geometry(sec.section("geometry", {}), vehicle)
    modules: list[ModuleSpec] = []
    bogie = vehicle.bogies[0].name
    for mname, _ in sec.items():
        if mname == "geometry":
            continue
        ms = sec.section(mname)
        enabled = ms.bool("enabled", True)
        osec = ms.section("output")
        body = osec.str("body", "bogie_frame", choices=["bogie_frame", "traction_motor"])
        slot = 0
        if body != "bogie_frame":
            slot = osec.int("axle_slot", min=1, max=len(vehicle.bogies[0].axles))
            if not isinstance(slot, int):
                slot = 0
        dof = osec.str("dof", choices=DOFS)
        about = osec.str("about", "cg", choices=["cg", "axle"])
        if about == "axle" and not slot:
            osec.error("about", f"'axle' needs a per-axle output body with axle_slot (got {about!r})")
            about = "cg"
        osec.reject_unknown()
        out_spec = ModuleSpec(mname, dof, (), True, (), body, slot, about)
        plist = ms.list("parameters")
        params: list[ParameterSpec] = []
        seen: set[str] = set()
        for i, raw in enumerate(plist):
            ps = Section(raw, ms.key(f"parameters[{i}]"), sec.problems)
            name = ps.str("name")
            if name in seen:
                ps.error("name", f"duplicate parameter name in module {mname} (got {name!r})")
            seen.add(name)
            quantity = ps.str("quantity")
            kind = ps.str("kind")
            positions = ps.strs("positions")
            motion = ps.str("motion", choices=["displacement", "velocity"])
            direction = ps.str("direction", choices=["x", "y", "z"])
            # scale / sign: optional checks of the factor computed from the geometry
            expr, scale = _parse_scale(ps, geometry, undefined) if ps.has("scale") else (None, math.nan)
            sign = ps.float("sign") if ps.has("sign") else math.nan
            if math.isfinite(sign) and sign not in (1.0, -1.0):
                ps.error("sign", f"must be +1 or -1 (got {sign!r})")
                sign = math.nan
            ps.reject_unknown()
            spec = ParameterSpec(name, quantity, kind, positions, motion, direction, expr or "", scale, sign)
            if kind and positions and dof in DOFS and direction in ("x", "y", "z") and motion in _UNIT:
                factor = _check_parameter(ps, vehicle, bogie, out_spec, spec)
                if factor is not None:
                    spec = _with_computed_factor(ps, mname, spec, *factor)
            params.append(spec)
        if not params:
            ms.error("parameters", "a module needs at least one parameter")
        known: list[KnownTerm] = []
        for i, raw in enumerate(ms.list("known", [])):
            ks = Section(raw, ms.key(f"known[{i}]"), sec.problems)
            kt = KnownTerm(ks.str("name"), ks.str("kind"), ks.strs("positions"),
                           ks.str("motion", choices=["displacement", "velocity"]), ks.str("direction", choices=["x", "y", "z"]),
                           ks.str("value"))
            ks.reject_unknown()
            if kt.value != "reference" and kt.value.count(".") != 1:
                ks.error("value", f"must be 'reference' or '<module>.<parameter>' (got {kt.value!r})")
            if kt.kind and kt.positions and dof in DOFS and kt.direction in ("x", "y", "z") and kt.motion in _UNIT:
                try:
                    parameter_elements(vehicle, bogie, kt.as_parameter())
                except KeyError as e:
                    ks.error("positions", f"no such element {e.args[0]} (kind {kt.kind!r}, positions {list(kt.positions)})")
            known.append(kt)
        from_others = ms.bool("known_from_other_modules", True)
        compliance = ms.bool("bearing_compliance", about == "axle")
        if compliance is True and about != "axle":
            ms.error("bearing_compliance", f"needs output.about: axle (a motor's moment balance) (got {compliance!r})")
            compliance = False
        ms.reject_unknown()
        spec_full = ModuleSpec(mname, dof, tuple(params), enabled, tuple(known), body, slot, about, bool(compliance),
                               bool(from_others))
        if spec_full.bearing_compliance and params and all(p.kind and p.positions for p in params):
            try:
                bearing_compliance_terms(vehicle, bogie, spec_full)
            except (ValueError, KeyError) as e:
                ms.error("bearing_compliance", f"{e} (got {compliance!r})")
        modules.append(spec_full)
    if not sec.problems:
        modules = complete_known_terms(vehicle, bogie, modules)
    names = {m.name: m for m in modules}
    for mi, m in enumerate(modules):
        for ki, kt in enumerate(m.known):
            if kt.value == "reference" or kt.value.count(".") != 1:
                continue
            src_mod, src_par = kt.value.split(".")
            if src_mod not in names or src_par not in names[src_mod].names:
                sec.problems.add(sec.key(f"{m.name}.known[{ki}].value"),
                                 f"no parameter {src_par!r} in a module {src_mod!r} (got {kt.value!r})")
            elif src_mod == m.name:
                sec.problems.add(sec.key(f"{m.name}.known[{ki}].value"), f"must come from another module (got {kt.value!r})")
    return ModulesSettings(geometry, tuple(modules))


def complete_known_terms(vehicle: Vehicle, bogie: str, modules: list[ModuleSpec]) -> list[ModuleSpec]:
    """Every module with every force on its output DOF that another module estimates.

    A module's equation is its output body's balance, so it must hold every force on that DOF. An
    element the paper gives to another module still acts on this one when it is inclined or offset:
    a lateral damper running up from the frame to a higher carbody point, or a yaw damper between
    bodies at different heights, pushes the frame vertically by u_z c v (u_z the axis' vertical
    component); left out, that force is absorbed by the columns it correlates with, and a vertical
    module then reads its left and right Kpz apart (on loco-0002, ground-truth-driven: Kpz -15 ...
    +17 %). So for each monitored element component (g_e != 0 on the output DOF, eq. (1)) that no
    parameter or ``known:`` term of the module covers and whose coefficient a parameter of another
    enabled module estimates, a known term ``<parameter>_from_<module>`` with ``value:
    <module>.<parameter>`` is added (Y' = Y - theta X_known). Unmonitored elements (an inclined
    traction rod) are not added: their coefficient would be a reference value and their deflection is
    mostly the carbody's and the frame's longitudinal motion, which the layouts do not observe (taken
    as 0, such a term made loco-0002's Kpz worse, docs/vehicle.md); a config may still list one under
    ``known:`` with ``value: reference``. Skipped for a module with ``known_from_other_modules: false``
    or with bearing compliance (which takes no known terms), for sources that are disabled or take a
    known term from this module (no cycle). A vehicle whose elements act only along their module's
    DOF (loco-0001) gets none."""
    enabled = [m for m in modules if m.enabled]
    out = []
    for m in modules:
        if not m.known_from_other_modules or m.bearing_compliance:
            out.append(m)
            continue
        covered: set[tuple[str, int, str]] = set()
        for p in tuple(m.parameters) + tuple(k.as_parameter() for k in m.known):
            for e in parameter_elements(vehicle, bogie, p):
                covered.add((e.id, element_component(e, p.direction), p.motion))
        added: list[KnownTerm] = []
        for e in vehicle.elements:
            if e.bogie != bogie or not e.monitored:
                continue
            for j, u in enumerate(e.directions):
                try:
                    g = module_lever(vehicle, bogie, m, e, u)
                except ValueError:
                    break  # does not act on this module's output body
                if abs(g) < 1e-9:
                    continue
                for motion, vals in (("displacement", e.stiffness_n_per_m), ("velocity", e.damping_n_s_per_m)):
                    if not vals[j] > 0 or (e.id, j, motion) in covered:
                        continue
                    for src in enabled:
                        if src.name == m.name or any(k.value.split(".")[0] == m.name for k in src.known):
                            continue
                        p = next((p for p in src.parameters if p.kind == e.kind and p.motion == motion
                                  and element_component(e, p.direction) == j
                                  and e in parameter_elements(vehicle, bogie, p)), None)
                        if p is None:
                            continue
                        added.append(KnownTerm(f"{p.name}_from_{src.name}", p.kind, p.positions, motion, p.direction,
                                               f"{src.name}.{p.name}"))
                        for e2 in parameter_elements(vehicle, bogie, p):
                            covered.add((e2.id, element_component(e2, p.direction), motion))
                        break
        out.append(replace(m, known=tuple(m.known) + tuple(added)) if added else m)
    return out


def _check_parameter(ps: Section, vehicle: Vehicle, bogie: str, module: ModuleSpec,
                     spec: ParameterSpec) -> tuple[float, float] | None:
    """The column's (scale, sign) from the geometry (:func:`column_factor`), or None after
    recording on ``ps`` why the parameter's elements cannot make a column of this module."""
    try:
        els = parameter_elements(vehicle, bogie, spec)
    except KeyError as e:
        ps.error("positions", f"no such element {e.args[0]} (kind {spec.kind!r}, positions {list(spec.positions)})")
        return None
    for e in els:
        u = element_direction(e, spec.direction)
        try:
            module_lever(vehicle, bogie, module, e, u)
        except ValueError:
            ps.error("kind", f"{spec.kind} does not act on the module's {module.output_body} (got {spec.kind!r})")
            return None
        want = {"x": 0, "y": 1, "z": 2}[spec.direction]
        # An inclined axial element (a lateral or yaw damper between bodies at different heights) is
        # its axial k or c: the column g_e m_e already carries u . dof, so `direction` only names the
        # axis it mainly acts along (its largest component).
        if e.type == "axial" and abs(u[want]) < max(abs(c) for c in u) - 1e-12:
            ps.error("direction", f"{e.id} acts along {tuple(round(c, 3) for c in u)}, mainly not along "
                                  f"{spec.direction} (got {spec.direction!r})")
            return None
        vals = e.stiffness_n_per_m if spec.motion == "displacement" else e.damping_n_s_per_m
        if not vals:
            ps.error("motion", f"{e.id} has no {'stiffness' if spec.motion == 'displacement' else 'damping'} (got {spec.motion!r})")
            return None
    scale, sign = column_factor(vehicle, bogie, module, spec)
    if scale < 1e-9:
        ps.error("kind", f"{spec.kind} at {list(spec.positions)} exerts no force/moment on the frame's "
                         f"{module.output_dof} (got {spec.kind!r})")
        return None
    return scale, sign


def column_factor(vehicle: Vehicle, bogie: str, module: ModuleSpec, spec: ParameterSpec) -> tuple[float, float]:
    """The paper's factor of column j, ``X_j = sign * scale * D_j``, from the element positions:

        scale = sum_e |g_e|,   sign = sign(g_e) if all g_e share it, else +1

    (g_e from :func:`module_lever`; where the signs differ the paper's D_j is itself the signed
    combination, e.g. Ksy in yaw: front springs +ls, rear -ls). Raises KeyError / ValueError when
    the elements do not exist or do not act on the module's output body."""
    gs = [module_lever(vehicle, bogie, module, e, element_direction(e, spec.direction))
          for e in parameter_elements(vehicle, bogie, spec)]
    scale = float(sum(abs(g) for g in gs))
    sign = -1.0 if gs and all(g < 0 for g in gs) else 1.0
    return scale, sign


def _with_computed_factor(ps: Section, module: str, spec: ParameterSpec, scale: float, sign: float) -> ParameterSpec:
    """``spec`` with the computed factor; a given ``scale`` / ``sign`` that disagrees is one error
    naming the module, the column, the given and the computed values."""
    where = f"module {module}, column {spec.name} ({spec.kind} at {list(spec.positions)})"
    if math.isfinite(spec.scale) and abs(scale - spec.scale) > 1e-6 * max(scale, 1.0):
        ps.error("scale", f"{where}: given {spec.scale_expr!r} = {spec.scale:.6g}, the geometry gives "
                          f"sum |g_e| = {scale:.6g}; leave scale out to use the computed value (got {spec.scale_expr!r})")
    if math.isfinite(spec.sign) and spec.sign != sign:
        ps.error("sign", f"{where}: given {spec.sign:+.0f}, the geometry gives {sign:+.0f}; leave sign out to use "
                         f"the computed value (got {spec.sign!r})")
    return replace(spec, scale_expr=spec.scale_expr or f"{scale:.6g}", scale=scale, sign=sign)


def baseline_from_document(doc) -> dict[str, float]:
    """Reference values from a commissioning baseline: either an ``analyze`` report (its
    identifiable entries' ``estimate``) or a flat ``{"<bogie>.<module>.<name>": value}`` mapping.
    Raises ValueError naming what is wrong."""
    if not isinstance(doc, dict):
        raise ValueError(f"baseline must be a JSON object (got {type(doc).__name__})")
    out: dict[str, float] = {}
    if "bogies" in doc:
        for b, mods in doc["bogies"].items():
            for m, body in mods.items():
                for part in ("parameters", "combinations"):
                    for e in body.get(part, []):
                        if e.get("identifiable") and isinstance(e.get("estimate"), (int, float)):
                            out[f"{b}.{m}.{e['name']}"] = float(e["estimate"])
        return out
    for k, v in doc.items():
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            raise ValueError(f"baseline value for {k!r} must be a number (got {v!r})")
        if str(k).count(".") != 2:
            raise ValueError(f"baseline key must be '<bogie>.<module>.<name>' (got {k!r})")
        out[str(k)] = float(v)
    return out
