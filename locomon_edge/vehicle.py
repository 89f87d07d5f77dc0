"""The vehicle as data: bodies, suspension elements and accelerometer channels with ids and geometry.

Built once from the ``vehicle:`` and ``sensors:`` sections of the config (see config/locomon.yaml
for the coordinate conventions). Everything here is frozen and in SI units, in *vehicle*
coordinates: origin at the carbody centre on rail level, x toward end 1, y left, z up.

Shared by the estimator, the diagnosis and the simulator (which must never share the
estimator's equations, only this description).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from .schema import Problems, Section

Vec3 = tuple[float, float, float]

BOGIE_NAMES = ("A", "B")
AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
G = 9.80665  # m/s^2, standard gravity
BODY_KINDS = ("carbody", "bogie_frame", "wheelset", "traction_motor")


@dataclass(frozen=True)
class Body:
    """A rigid body: ``name`` e.g. ``carbody``, ``A.bogie_frame``, ``A.wheelset_1``, ``B.traction_motor_4``."""

    name: str
    kind: str
    bogie: str | None
    axle: int | None
    mass_kg: float
    cg_m: Vec3
    inertia_kg_m2: Vec3  # roll (about x), pitch (about y), yaw (about z), principal, at the cg


@dataclass(frozen=True)
class Element:
    """A suspension element between ``body_a`` and ``body_b``.

    It acts along ``directions`` (unit vectors; x, y, z for a bushing, the line a->b for an
    axial element) with one stiffness and one damping per direction. The force on body_b is
    ``-(k d + c v)`` along each direction, d and v being the motion of point_b relative to point_a.
    """

    id: str
    bogie: str
    kind: str
    position: str
    type: str  # "bushing" | "axial"
    body_a: str
    body_b: str
    point_a_m: Vec3
    point_b_m: Vec3
    directions: tuple[Vec3, ...]
    stiffness_n_per_m: tuple[float, ...]
    damping_n_s_per_m: tuple[float, ...]
    axle: int | None = None
    monitored: bool = True
    blow_off_force_n: float = 0.0
    blow_off_damping_ratio: float = 1.0


@dataclass(frozen=True)
class Channel:
    """One accelerometer axis: absolute acceleration of ``point_m`` on ``body`` along ``direction``."""

    name: str  # <bogie>.<sensor>.<axis>
    bogie: str
    sensor: str  # e.g. axlebox_1L (vehicle axle number)
    axis: str
    body: str
    point_m: Vec3
    direction: Vec3
    range_m_s2: float
    slot: int  # index of the channel in its bogie's sample frame
    fitted: bool  # present in the configured layout
    # commissioning record (apply_commissioning): measured sensitivity, reading = gain * true, and the
    # surveyed as-installed point (vehicle coordinates); point_m stays the design point
    gain: float = 1.0
    surveyed_m: Vec3 | None = None
    measured_axis: Vec3 | None = None  # sensitive axis in body axes as commissioned; direction = design

    @property
    def installed_m(self) -> Vec3:
        """Where the sensor is: the surveyed point if the commissioning record has one, else the design point."""
        return self.surveyed_m if self.surveyed_m is not None else self.point_m

    @property
    def installed_axis(self) -> Vec3:
        """The sensitive axis: the commissioned one if the record has it, else the design direction."""
        return self.measured_axis if self.measured_axis is not None else self.direction


@dataclass(frozen=True)
class Bogie:
    """An instrumented bogie: its pivot, its CAN bus, its axles and the sensor layout fitted to it
    (``layout``: a name under ``sensors.layouts``; its own ``layout:`` key, else ``sensors.layout``)."""

    name: str
    pivot_x_m: float
    bus: str
    axles: tuple[int, int, int]
    axle_x_m: tuple[float, float, float]  # vehicle coordinates
    layout: str = ""


@dataclass(frozen=True)
class Vehicle:
    id: str
    description: str
    gauge_m: float
    wheel_radius_m: float
    contact_semi_spacing_m: float
    bogies: tuple[Bogie, ...]
    bodies: dict[str, Body] = field(hash=False)
    elements: tuple[Element, ...] = ()
    channels_all: tuple[Channel, ...] = ()  # every slot of every bogie frame, in frame order
    layout: str = "recommended"  # the layout of every bogie, or "A=paper,B=recommended" when they differ
    # bogies declared ``instrumented: false``: no bodies, elements, channels, frames, bus or estimates
    # here (``bogies`` holds only the instrumented ones)
    uninstrumented: tuple[str, ...] = ()

    @property
    def bogie_layouts(self) -> dict[str, str]:
        """{instrumented bogie: the name of its sensor layout}."""
        return {b.name: b.layout for b in self.bogies}

    @property
    def total_mass_kg(self) -> float:
        return sum(b.mass_kg for b in self.bodies.values())

    @property
    def channels(self) -> tuple[Channel, ...]:
        """The fitted channels of the configured layout."""
        return tuple(c for c in self.channels_all if c.fitted)

    def bogie(self, name: str) -> Bogie:
        for b in self.bogies:
            if b.name == name:
                return b
        raise KeyError(f"no bogie {name!r}")

    def element(self, element_id: str) -> Element:
        for e in self.elements:
            if e.id == element_id:
                return e
        raise KeyError(f"no element {element_id!r}")

    def elements_of(self, bogie: str, kind: str) -> tuple[Element, ...]:
        return tuple(e for e in self.elements if e.bogie == bogie and e.kind == kind)

    def channel(self, name: str) -> Channel:
        for c in self.channels_all:
            if c.name == name:
                return c
        raise KeyError(f"no channel {name!r}")

    def frame_channels(self, bogie: str) -> tuple[Channel, ...]:
        """All slots of one bogie's sample frame, in slot order (fitted or not)."""
        return tuple(c for c in self.channels_all if c.bogie == bogie)


# ----------------------------------------------------------------------------------------
# parsing


def position_letters(position: str, positions: tuple[str, ...] = ()) -> tuple[str | None, str | None, str | None]:
    """(end letter, side letter, why it is ambiguous) of a bogie-local position.

    The grammar is fixed: ``[slot digit][end F|R][side L|R]``, e.g. ``1L`` (slot, side), ``FR``
    (end, side), ``F`` (end), ``L`` (side), ``2``, ``C`` (neither). A lone ``R`` is the rear end
    or the right side: it is read by its partner in the kind's ``positions`` (``[F, R]``: ends,
    ``[L, R]``: sides) and is ambiguous (third value, the reason) without exactly one of them."""
    slot = position[:1].isdigit()
    rest = position[1:] if slot else position
    if len(rest) == 2 and rest[0] in "FR" and rest[1] in "LR" and not slot:
        return rest[0], rest[1], None
    if slot:
        return None, (rest if rest in ("L", "R") else None), None
    if rest == "F":
        return "F", None, None
    if rest == "L":
        return None, "L", None
    if rest == "R":
        partners = {q for q in positions if q in ("F", "L")}
        if partners == {"F"}:
            return "R", None, None
        if partners == {"L"}:
            return None, "R", None
        return None, None, (f"'R' could be the rear end or the right side (its partner in positions "
                            f"{list(positions)} should be F or L, not {sorted(partners) or 'missing'})")
    return None, None, None


def _slot_of(position: str) -> int | None:
    return int(position[0]) if position[:1].isdigit() else None


def _vehicle_position(position: str, axles: tuple[int, int, int]) -> str:
    slot = _slot_of(position)
    return position if slot is None else f"{axles[slot - 1]}{position[1:]}"


_MIRROR = {"x_abs": (0, "end", {"F": 1.0, "R": -1.0}, "F = end-1 side, +x; R = end-2 side, -x"),
           "y_abs": (1, "side", {"L": 1.0, "R": -1.0}, "L = left, +y; R = right, -y")}


def _coordinate(sec: Section, name: str, position: str, positions: tuple[str, ...]) -> float:
    """A coordinate key: one number for every position, or per position ``{F: 0.5, R: -0.5}``
    (the explicit form: no letter to interpret; also for asymmetric geometry)."""
    raw = sec.raw(name)
    if isinstance(raw, dict):
        keys = [str(k) for k in raw]
        if sorted(keys) != sorted(positions):
            sec.error(name, f"a per-position value needs exactly the positions {list(positions)} (got {raw!r})")
            return math.nan
        return Section(raw, sec.key(name), sec.problems).float(next(k for k in raw if str(k) == position))
    return sec.float(name)


def _mirrored(sec: Section, name: str, kind: str, position: str, positions: tuple[str, ...]) -> float:
    """``x_abs`` / ``y_abs``: |value| signed by the position's end / side letter (position_letters).
    Positions without that letter, or an ambiguous one, are one error naming the element kind and
    the positions (the same line for each position, so it is reported once)."""
    _, what, signs, legend = _MIRROR[name]
    value = abs(sec.float(name))
    letters = {q: position_letters(q, positions) for q in positions}
    ambiguous = [q for q, (_, _, why) in letters.items() if why]
    lacking = [q for q, (end, side, why) in letters.items() if not why and (end if what == "end" else side) is None]
    per_position = f"give {name[0]} per position instead, {name[0]}: {{{', '.join(f'{q}: ...' for q in positions)}}}"
    if ambiguous:
        sec.error(name, f"element {kind}, position {ambiguous[0]!r}: {letters[ambiguous[0]][2]}; {per_position}")
        return math.nan
    if lacking:
        sec.error(name, f"element {kind}, position{'s' if len(lacking) > 1 else ''} {', '.join(map(repr, lacking))}: "
                        f"{name} mirrors by the position's {what} letter ({legend}) and "
                        f"{'they have' if len(lacking) > 1 else 'it has'} none; {per_position}")
        return math.nan
    end, side, _ = letters[position]
    return signs[end if what == "end" else side] * value


def _point(sec: Section, position: str, axle_x: float | None, pivot_x: float, kind: str = "",
           positions: tuple[str, ...] = ()) -> Vec3:
    """Resolve a point spec {x | x_abs | x_from_axle, y | y_abs, z} to vehicle coordinates.
    x, y, z and x_from_axle take a number or a per-position mapping; x_abs / y_abs mirror one
    distance by the position's end / side letter (:func:`position_letters`)."""
    positions = tuple(positions) or (position,)
    if sec.has("x_from_axle"):
        if axle_x is None:
            sec.error("x_from_axle", f"position {position!r} has no axle slot")
            x = 0.0
        else:
            x = axle_x + _coordinate(sec, "x_from_axle", position, positions)
    elif sec.has("x_abs"):
        x = pivot_x + _mirrored(sec, "x_abs", kind, position, positions)
    else:
        x = pivot_x + _coordinate(sec, "x", position, positions)
    if sec.has("y_abs"):
        y = _mirrored(sec, "y_abs", kind, position, positions)
    else:
        y = _coordinate(sec, "y", position, positions)
    z = _coordinate(sec, "z", position, positions)
    sec.reject_unknown()
    return (x, y, z)


def _per_slot(sec: Section, name: str, slot: int | None) -> float:
    raw = sec.raw(name, 0.0)
    if isinstance(raw, (list, tuple)):
        values = sec.floats(name, length=3)
        if slot is None:
            sec.error(name, "a per-axle list needs positions with an axle slot")
            return math.nan
        return values[slot - 1] if len(values) == 3 else math.nan
    return sec.float(name, 0.0, min=0.0)


def _unit(a: Vec3, b: Vec3) -> Vec3 | None:
    d = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
    n = math.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
    if n < 1e-6:
        return None
    return (d[0] / n, d[1] / n, d[2] / n)


def parse_vehicle(vsec: Section, ssec: Section) -> Vehicle:
    """Build the :class:`Vehicle` from the ``vehicle`` and ``sensors`` sections."""
    p = vsec.problems
    vid = vsec.str("id")
    description = vsec.str("description", "")
    gauge = vsec.float("gauge_m", positive=True)
    radius = vsec.float("wheel_radius_m", min=0.2, max=1.0)
    contact = vsec.float("contact_semi_spacing_m", min=0.5, max=1.0)

    # --- body templates
    bsec = vsec.section("bodies")
    templates: dict[str, tuple[float, Vec3, Vec3]] = {}
    for kind in BODY_KINDS:
        s = bsec.section(kind)
        mass = s.float("mass_kg", positive=True, max=200_000.0)
        cg = s.floats("cg_m", length=3)
        isec = s.section("inertia_kg_m2")
        inertia = (isec.float("roll", positive=True), isec.float("pitch", positive=True), isec.float("yaw", positive=True))
        isec.reject_unknown()
        s.reject_unknown()
        templates[kind] = (mass, tuple(cg) if len(cg) == 3 else (0.0, 0.0, 0.0), inertia)
    bsec.reject_unknown()

    tsec = vsec.section("bogie")
    axle_x_local = tsec.floats("axle_x_m", length=3)
    if len(axle_x_local) != 3:
        axle_x_local = (2.1, 0.0, -2.1)
    if not (axle_x_local[0] > axle_x_local[1] > axle_x_local[2]):
        tsec.error("axle_x_m", f"slots must run from end 1 to end 2 (decreasing x) (got {list(axle_x_local)})")

    # --- bogies: each one instrumented (pivot, bus, optional own layout) or ``instrumented: false``
    bogies: list[Bogie] = []
    uninstrumented: list[str] = []
    own_layouts: dict[str, str] = {}
    bosec = vsec.section("bogies")
    for i, name in enumerate(BOGIE_NAMES):
        s = bosec.section(name)
        if not s.bool("instrumented", True):
            # a bogie without sensors: its pivot may stay for the record; it has no bus, no layout
            s.float("pivot_x_m", 0.0)
            for key in ("bus", "layout"):
                if s.has(key):
                    s.raw(key)
                    s.error(key, f"bogie {name} is not instrumented (instrumented: false): it has no {key}; "
                                 f"remove the key or set instrumented: true")
            s.reject_unknown()
            uninstrumented.append(name)
            continue
        pivot = s.float("pivot_x_m")
        bus = s.str("bus")
        own = s.raw("layout", None)
        if own is not None:
            if not isinstance(own, str) or not own:
                s.error("layout", f"must be the name of a layout under sensors.layouts (got {own!r})")
            else:
                own_layouts[name] = own
        s.reject_unknown()
        axles = (3 * i + 1, 3 * i + 2, 3 * i + 3)
        bogies.append(Bogie(name, pivot, bus, axles, tuple(pivot + x for x in axle_x_local)))
    bosec.reject_unknown()
    if not bogies and not p:
        bosec.error("A", "no bogie is instrumented: at least one needs instrumented: true (the default)")
    if len(bogies) == 2 and not bogies[0].pivot_x_m > bogies[1].pivot_x_m:
        bosec.error("A.pivot_x_m", "bogie A must be on the end-1 side (pivot_x_m greater than B's)")
    if len({b.bus for b in bogies}) != len(bogies):
        bosec.error("B.bus", "each bogie needs its own bus")

    bodies: dict[str, Body] = {}
    m, cg, inertia = templates["carbody"]
    bodies["carbody"] = Body("carbody", "carbody", None, None, m, cg, inertia)
    for bg in bogies:
        m, cg, inertia = templates["bogie_frame"]
        bodies[f"{bg.name}.bogie_frame"] = Body(
            f"{bg.name}.bogie_frame", "bogie_frame", bg.name, None, m, (bg.pivot_x_m + cg[0], cg[1], cg[2]), inertia
        )
        for axle, ax in zip(bg.axles, bg.axle_x_m):
            m, cg, inertia = templates["wheelset"]
            bodies[f"{bg.name}.wheelset_{axle}"] = Body(
                f"{bg.name}.wheelset_{axle}", "wheelset", bg.name, axle, m, (ax + cg[0], cg[1], cg[2]), inertia
            )
            m, cg, inertia = templates["traction_motor"]
            bodies[f"{bg.name}.traction_motor_{axle}"] = Body(
                f"{bg.name}.traction_motor_{axle}", "traction_motor", bg.name, axle, m, (ax + cg[0], cg[1], cg[2]), inertia
            )

    def body_name(kind: str, bg: Bogie, slot: int | None, where: Section, key: str) -> str:
        if kind == "carbody":
            return "carbody"
        if kind == "bogie_frame":
            return f"{bg.name}.bogie_frame"
        if kind in ("wheelset", "traction_motor"):
            if slot is None:
                where.error(key, f"{kind} needs positions with an axle slot")
                return ""
            return f"{bg.name}.{kind}_{bg.axles[slot - 1]}"
        where.error(key, f"unknown body kind {kind!r}; expected one of {list(BODY_KINDS)}")
        return ""

    # --- elements
    elements: list[Element] = []
    esec = tsec.section("elements")
    for kind, _ in esec.items():
        k = esec.section(kind)
        etype = k.str("type", choices=["bushing", "axial"])
        between = k.strs("between")
        if len(between) != 2:
            k.error("between", f"must name two body kinds (got {list(between)})")
            between = ("bogie_frame", "bogie_frame")
        positions = k.strs("positions")
        monitored = k.bool("monitored", True)
        blow_off = k.float("blow_off_force_n", 0.0, min=0.0)
        blow_ratio = k.float("blow_off_damping_ratio", 1.0, min=0.0, max=1.0)
        point_keys = ("point_m",) if etype == "bushing" else ("point_a_m", "point_b_m")
        for pos in positions:
            slot = _slot_of(pos)
            if slot is not None and slot not in (1, 2, 3):
                k.error("positions", f"axle slot must be 1, 2 or 3 (got {pos!r})")
                continue
            for bg in bogies:
                axle_x = bg.axle_x_m[slot - 1] if slot else None
                pts = [_point(k.section(pk), pos, axle_x, bg.pivot_x_m, kind, tuple(positions)) for pk in point_keys]
                a = pts[0]
                b = pts[-1]
                if etype == "bushing":
                    dirs = (AXES["x"], AXES["y"], AXES["z"])
                    ks = k.section("stiffness_n_per_m", {})
                    cs = k.section("damping_n_s_per_m", {})
                    stiff = tuple(_per_slot(ks, ax, slot) for ax in "xyz")
                    damp = tuple(_per_slot(cs, ax, slot) for ax in "xyz")
                    ks.reject_unknown()
                    cs.reject_unknown()
                else:
                    u = _unit(a, b)
                    if u is None:
                        k.error("point_b_m", f"axial element {kind} has coincident end points")
                        u = AXES["z"]
                    dirs = (u,)
                    stiff = (_per_slot(k, "stiffness_n_per_m", slot),)
                    damp = (_per_slot(k, "damping_n_s_per_m", slot),)
                vpos = _vehicle_position(pos, bg.axles)
                elements.append(
                    Element(
                        id=f"{bg.name}.{kind}.{vpos}",
                        bogie=bg.name,
                        kind=kind,
                        position=vpos,
                        type=etype,
                        body_a=body_name(between[0], bg, slot, k, "between"),
                        body_b=body_name(between[1], bg, slot, k, "between"),
                        point_a_m=a,
                        point_b_m=b,
                        directions=dirs,
                        stiffness_n_per_m=stiff,
                        damping_n_s_per_m=damp,
                        axle=bg.axles[slot - 1] if slot else None,
                        monitored=monitored,
                        blow_off_force_n=blow_off,
                        blow_off_damping_ratio=blow_ratio,
                    )
                )
        if not bogies:  # no instrumented bogie (reported once above): no element to build
            for key in (*point_keys, "stiffness_n_per_m", "damping_n_s_per_m"):
                k.raw(key, None)
        k.reject_unknown()
    tsec.reject_unknown()
    vsec.reject_unknown()

    # --- sensors: each instrumented bogie fits its own layout (its ``layout:``, else sensors.layout)
    if bogies and len(own_layouts) == len(bogies) and not ssec.has("layout"):
        default_layout = ""  # every bogie names its own
    else:
        default_layout = ssec.str("layout")
    lsec = ssec.section("layouts")
    layouts = {name: lsec.strs(name) for name, _ in lsec.items()}
    if default_layout and default_layout not in layouts:
        ssec.error("layout", f"must be one of {sorted(layouts)} (got {default_layout!r})")
    for name, own in own_layouts.items():
        if own not in layouts:
            bosec.error(f"{name}.layout", f"must be one of {sorted(layouts)} (the names under sensors.layouts) "
                                          f"(got {own!r})")
    bogies = [dataclasses.replace(bg, layout=own_layouts.get(bg.name, default_layout or "")) for bg in bogies]
    fitted_of = {bg.name: set(layouts.get(bg.layout, ())) for bg in bogies}
    names_used = sorted({bg.layout for bg in bogies})
    layout = (names_used[0] if len(names_used) == 1
              else ",".join(f"{bg.name}={bg.layout}" for bg in bogies)) if names_used else (default_layout or "")
    dsec = ssec.section("definitions")
    defined = [name for name, _ in dsec.items()]
    for lname, names in layouts.items():
        for n in names:
            if n not in defined:
                lsec.error(lname, f"unknown sensor {n!r}; defined: {defined}")
    channels: list[Channel] = []
    for bg in bogies:
        slot_index = 0
        for sname in defined:
            s = dsec.section(sname)
            kind = s.str("body", choices=BODY_KINDS)
            axle_slot = s.raw("axle_slot", None)
            if axle_slot is not None and axle_slot not in (1, 2, 3):
                s.error("axle_slot", f"must be 1, 2 or 3 (got {axle_slot!r})")
                axle_slot = None
            at = s.floats("at_m", length=3)
            if len(at) != 3:
                at = (0.0, 0.0, 0.0)
            axes = s.strs("axes")
            range_g = s.float("range_g", positive=True)
            s.reject_unknown()
            if kind in ("wheelset", "traction_motor") and axle_slot is None:
                s.error("axle_slot", f"a sensor on a {kind} needs axle_slot")
                continue
            if kind == "carbody":
                body = "carbody"
                origin_x = bg.pivot_x_m
            elif kind == "bogie_frame":
                body = f"{bg.name}.bogie_frame"
                origin_x = bg.pivot_x_m
            else:
                body = f"{bg.name}.{kind}_{bg.axles[axle_slot - 1]}"
                origin_x = bg.axle_x_m[axle_slot - 1]
            vname = sname
            if axle_slot is not None:
                # axlebox_1L -> axlebox_4L on bogie B: the digit is the axle slot
                vname = sname.replace(str(axle_slot), str(bg.axles[axle_slot - 1]), 1)
            for ax in axes:
                if ax not in AXES:
                    s.error("axes", f"axis must be x, y or z (got {ax!r})")
                    continue
                channels.append(
                    Channel(
                        name=f"{bg.name}.{vname}.{ax}",
                        bogie=bg.name,
                        sensor=vname,
                        axis=ax,
                        body=body,
                        point_m=(origin_x + at[0], at[1], at[2]),
                        direction=AXES[ax],
                        range_m_s2=range_g * G,
                        slot=slot_index,
                        fitted=sname in fitted_of[bg.name],
                    )
                )
                slot_index += 1
    ssec.reject_unknown()
    return Vehicle(
        id=vid,
        description=description,
        gauge_m=gauge,
        wheel_radius_m=radius,
        contact_semi_spacing_m=contact,
        bogies=tuple(bogies),
        bodies=bodies,
        elements=tuple(elements),
        channels_all=tuple(channels),
        layout=layout,
        uninstrumented=tuple(uninstrumented),
    )


_BODY_REACH_M = {"carbody": 12.0, "bogie_frame": 3.5, "wheelset": 1.3, "traction_motor": 1.6}


def _dist(a: Vec3, b: Vec3) -> float:
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b)))


def _fmt(p: Vec3) -> str:
    return "(" + ", ".join(f"{x:.2f}" for x in p) + ")"


def check_vehicle(v: Vehicle, problems: Problems) -> None:
    """Cross-checks that need the whole vehicle (run after parsing)."""
    ids = [e.id for e in v.elements]
    for i in sorted({i for i in ids if ids.count(i) > 1}):
        problems.add("vehicle.bogie.elements", f"duplicate element id {i!r}")
    for e in v.elements:
        for b in (e.body_a, e.body_b):
            if b and b not in v.bodies:
                problems.add(f"vehicle.bogie.elements.{e.kind}", f"element {e.id} names unknown body {b!r}")
    for e in v.elements:
        # an attachment point must lie on (near) the body it is attached to
        for point, body_name, end in ((e.point_a_m, e.body_a, "a"), (e.point_b_m, e.body_b, "b")):
            body = v.bodies.get(body_name)
            if body is None:
                continue
            reach = _BODY_REACH_M[body.kind]
            if _dist(point, body.cg_m) > reach:
                problems.add(
                    f"vehicle.bogie.elements.{e.kind}",
                    f"{e.id} end {end} at {_fmt(point)} is {_dist(point, body.cg_m):.2f} m from the cg of "
                    f"{body_name}; more than {reach} m: inconsistent geometry",
                )
    seen: set[str] = set()
    for c in v.frame_channels(v.bogies[0].name) if v.bogies else ():
        # the same definition serves both bogies: report it once, by its definition key
        body = v.bodies[c.body]
        reach = _BODY_REACH_M[body.kind]
        d = _dist(c.point_m, body.cg_m)
        if d > reach and c.sensor not in seen:
            seen.add(c.sensor)
            problems.add(
                f"sensors.definitions.{c.sensor}",
                f"at_m puts {c.sensor} at {_fmt(c.point_m)}, {d:.2f} m from the cg of {c.body} "
                f"(more than {reach} m): inconsistent geometry",
            )
    for bg in v.bogies:
        n = len(v.frame_channels(bg.name))
        if n > 29:  # 64-byte frame: 2 counter + 1 status + 2n + 2 CRC (+1 spare)
            problems.add("sensors.definitions", f"bogie {bg.name} has {n} channels; a 64-byte frame holds at most 29")


# ----------------------------------------------------------------------------------------
# commissioning record: each accelerometer's sensitivity (tilt/flip test) and surveyed position

# A tilt/flip test reading this far from the nominal sensitivity is a wrong or failed sensor (or a
# wrong range setting), not a calibration; a survey this far from the design point is a wrong record.
GAIN_LIMITS = (0.8, 1.25)
SURVEY_TOLERANCE_M = 0.05
AXIS_TOLERANCE_DEG = 5.0


@dataclass(frozen=True)
class ChannelCalibration:
    gain: float  # measured sensitivity relative to nominal: reading = gain * specific force (+ bias)
    at_m: Vec3 | None  # surveyed as-installed point, vehicle coordinates; None = design point
    axis: Vec3 | None = None  # commissioned sensitive axis (unit, body axes); None = design direction


@dataclass(frozen=True)
class Commissioning:
    """A per-vehicle commissioning record (``commissioning.file``), see :func:`parse_commissioning`."""

    path: str
    vehicle_id: str
    date: str
    method: str
    gain_uncertainty: float  # 1-sigma, relative, of each measured gain
    position_uncertainty_m: float  # 1-sigma per coordinate of each surveyed point
    axis_uncertainty_rad: float  # 1-sigma per component of each commissioned axis
    channels: dict[str, ChannelCalibration] = field(hash=False)


def parse_commissioning(sec: Section, vehicle: Vehicle, path: str) -> Commissioning:
    """Validate a commissioning record (YAML mapping)::

        schema_version: 1
        vehicle_id: <vehicle.id>          # must match the config's vehicle
        date: "YYYY-MM-DD"                # optional, free text
        method: "..."                     # optional, free text
        uncertainty: {gain: 0.001, position_m: 0.001, axis_rad: 0.001}   # 1-sigma (optional)
        channels:                         # any subset of the vehicle's channels, by channel name
          A.axlebox_1L.z: {gain: 1.0043, at_m: [6.203, 1.001, 0.552], axis: [0.002, -0.004, 1.0]}

    gain in GAIN_LIMITS (the sensitivity along ``axis``, or along the design direction without it);
    at_m (optional) within SURVEY_TOLERANCE_M of the channel's design point; axis (optional: the
    sensitive axis in body axes, e.g. its tilt toward vertical from a static reading on level track
    with the flip test's bias removed, in-plane from the survey of the mounting face) a unit vector
    within AXIS_TOLERANCE_DEG of the design direction. Problems are recorded on ``sec`` (key path and
    bad value), never raised here."""
    version = sec.int("schema_version")
    if version and version != 1:
        sec.error("schema_version", f"must be 1 (got {version!r})")
    vid = sec.str("vehicle_id")
    if vid and vid != vehicle.id:
        sec.error("vehicle_id", f"record is for another vehicle: config vehicle.id is {vehicle.id!r} (got {vid!r})")
    date = str(sec.raw("date", ""))
    method = sec.str("method", "")
    usec = sec.section("uncertainty", {})
    ug = usec.float("gain", 0.0, min=0.0, max=0.05)
    up = usec.float("position_m", 0.0, min=0.0, max=SURVEY_TOLERANCE_M)
    ua = usec.float("axis_rad", 0.0, min=0.0, max=math.radians(AXIS_TOLERANCE_DEG))
    usec.reject_unknown()
    csec = sec.section("channels")
    names = {c.name: c for c in vehicle.channels_all}
    out: dict[str, ChannelCalibration] = {}
    for name, _ in csec.items():
        if name not in names:
            csec.error(str(name), f"unknown channel (got {name!r}); channels are <bogie>.<sensor>.<axis>, e.g. "
                                  f"{vehicle.channels_all[0].name if vehicle.channels_all else 'A.axlebox_1L.z'}")
            continue
        ch = names[name]
        c = csec.section(name)
        gain = c.float("gain", positive=True)
        if gain == gain and gain > 0 and not (GAIN_LIMITS[0] <= gain <= GAIN_LIMITS[1]):
            c.error("gain", f"must be within {GAIN_LIMITS[0]}..{GAIN_LIMITS[1]} of nominal: a sensitivity this far off is a "
                            f"wrong or failed sensor, not a calibration (got {gain!r})")
        at = None
        if c.has("at_m"):
            xyz = c.floats("at_m", length=3)
            if len(xyz) == 3 and all(v == v for v in xyz):
                d = _dist(tuple(xyz), ch.point_m)
                if d > SURVEY_TOLERANCE_M:
                    c.error("at_m", f"surveyed point is {d:.3f} m from the design point {_fmt(ch.point_m)} "
                                    f"(more than {SURVEY_TOLERANCE_M} m: wrong sensor or wrong record) (got {list(xyz)})")
                else:
                    at = tuple(xyz)
        axis = None
        if c.has("axis"):
            n = c.floats("axis", length=3)
            if len(n) == 3 and all(v == v for v in n):
                norm = math.sqrt(sum(v * v for v in n))
                cos = sum(a * b for a, b in zip(n, ch.direction)) / norm if norm > 0 else -1.0
                if abs(norm - 1.0) > 1e-3:
                    c.error("axis", f"must be a unit vector (|axis| = {norm:.4f}) (got {list(n)})")
                elif cos < math.cos(math.radians(AXIS_TOLERANCE_DEG)):
                    ang = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
                    c.error("axis", f"is {ang:.1f} deg from the design axis {ch.axis} (more than {AXIS_TOLERANCE_DEG} deg: "
                                    f"wrong mounting or wrong record) (got {list(n)})")
                else:
                    axis = tuple(v / norm for v in n)
        c.reject_unknown()
        out[name] = ChannelCalibration(gain if gain == gain and gain > 0 else 1.0, at, axis)
    sec.reject_unknown()
    return Commissioning(path, vid, date, method, ug, up, ua, out)


def apply_commissioning(vehicle: Vehicle, rec: Commissioning | None) -> Vehicle:
    """The vehicle with each recorded channel's measured gain and surveyed point (others unchanged)."""
    import dataclasses

    if rec is None or not rec.channels:
        return vehicle
    chans = []
    for c in vehicle.channels_all:
        cal = rec.channels.get(c.name)
        chans.append(c if cal is None else dataclasses.replace(c, gain=cal.gain, surveyed_m=cal.at_m,
                                                               measured_axis=cal.axis))
    return dataclasses.replace(vehicle, channels_all=tuple(chans))
