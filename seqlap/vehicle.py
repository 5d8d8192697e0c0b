"""Vehicle, tyre and environment parameters, read from TOML or built-in presets.

All quantities are SI (kg, m, s, N, W, rad). Forces and limits are positive
magnitudes; in particular ``brake_force_max_n`` is positive although the paper
writes F_brake,max = -20000 N.

A vehicle file looks like ``/work/shared/data/vehicle_reference/devbot_paper.toml``::

    name = "devbot"
    [vehicle]          # mass, lf, lr, track widths, aero, limits, time constants ...
    [environment]      # rho_air, g (optional table, defaults 1.2041 kg/m^3, 9.81 m/s^2)
    [regularisation]   # r_delta, r_force (weights of eq. (24))
    [tyre.front]       # magic formula, eq. (5): B, C, E, Fz0, eps
    [tyre.rear]
    [tyre_simple.front]   # optional: the simplified tyre (both axles or none)
    [tyre_simple.rear]
    [discretisation]   # optional: ds, smoothing

One table of :class:`_Param` per dataclass (TOML key -> field, unit, check, doc)
drives the parsing, the validation, the error messages, :func:`vehicle_to_toml`
and the generated attribute docs; there is no per-field code.

Public API: :class:`Tyre`, :class:`Environment`, :class:`Regularisation`,
:class:`Discretisation`, :class:`Vehicle`, :data:`PRESETS`, :func:`load_vehicle`,
:func:`vehicle_from_toml`, :func:`vehicle_from_toml_str`, :func:`vehicle_to_toml`,
:func:`vehicle_schema_doc`.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import numbers
import re
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

from seqlap.errors import InputError, SeqlapError

__all__ = [
    "PRESETS",
    "Discretisation",
    "Environment",
    "Regularisation",
    "Tyre",
    "Vehicle",
    "load_vehicle",
    "vehicle_from_toml",
    "vehicle_from_toml_str",
    "vehicle_schema_doc",
    "vehicle_to_toml",
]

#: Highest wheel load, as a multiple of Fz0, up to which the load-degression factor
#: ``1 + eps*Fz/Fz0`` of eq. (5) must stay positive; hence eps > -1/4.
DEGRESSION_LOAD_FACTOR = 4.0

# --------------------------------------------------------------------------------------
# The mapping table: checks, parameters, groups
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Rule:
    ok: Callable[[float], bool]
    text: str  # "must be ..." phrase
    why: str = ""  # optional physical explanation


_RULES: dict[str, _Rule] = {
    "positive": _Rule(lambda v: v > 0, "> 0"),
    "nonnegative": _Rule(lambda v: v >= 0, ">= 0"),
    "share": _Rule(lambda v: 0 <= v <= 1, "in [0, 1]", "it is the fraction at the front axle"),
    "steer": _Rule(
        lambda v: 0 < v < math.pi / 2, "in (0, pi/2) rad", "it is an angle in radians, not degrees"
    ),
    "degression": _Rule(
        lambda v: -1 / DEGRESSION_LOAD_FACTOR < v <= 0,
        f"in (-{1 / DEGRESSION_LOAD_FACTOR:g}, 0]",
        "eps <= 0 is the load degression of eq. (5), and 1 + eps*Fz/Fz0 must stay positive"
        f" for wheel loads up to {DEGRESSION_LOAD_FACTOR:g}*Fz0",
    ),
    "finite": _Rule(lambda v: True, "finite"),
}


@dataclass(frozen=True)
class _Param:
    """One scalar: TOML key, dataclass field, SI unit, check, description, example."""

    key: str
    field: str
    unit: str  # "-" for dimensionless
    check: str  # key of _RULES
    doc: str
    example: float
    default: float | None = None  # key may be omitted in TOML when not None

    @property
    def rule(self) -> _Rule:
        return _RULES[self.check]

    @property
    def unit_text(self) -> str:
        return "" if self.unit == "-" else f" {self.unit}"


_P = _Param

_VEHICLE_PARAMS: tuple[_Param, ...] = (
    _P("mass", "mass_kg", "kg", "positive", "vehicle mass m", 1200.0),
    _P("lf", "lf_m", "m", "positive", "mass centre to front axle l_f", 1.5),
    _P("lr", "lr_m", "m", "positive", "mass centre to rear axle l_r", 1.4),
    _P("track_width_front", "track_width_front_m", "m", "positive", "front track width", 1.6),
    _P("track_width_rear", "track_width_rear_m", "m", "positive", "rear track width", 1.5),
    _P("width", "width_m", "m", "positive", "vehicle width b", 2.0),
    _P(
        "safety_margin",
        "safety_margin_m",
        "m",
        "nonnegative",
        "extra lateral clearance to each track boundary",
        0.0,
        default=0.0,
    ),
    _P("h_cog", "h_cog_m", "m", "nonnegative", "height of the mass centre", 0.4),
    _P("inertia_z", "inertia_z_kgm2", "kg m^2", "positive", "yaw moment of inertia J_zz", 1260.0),
    _P("frontal_area", "frontal_area_m2", "m^2", "nonnegative", "frontal area A", 1.0),
    _P("c_drag", "c_drag", "-", "nonnegative", "drag coefficient c_d", 1.4),
    _P("c_lift_front", "c_lift_front", "-", "finite", "downforce coefficient, front axle", 2.4),
    _P("c_lift_rear", "c_lift_rear", "-", "finite", "downforce coefficient, rear axle", 3.0),
    _P("c_roll", "c_roll", "-", "nonnegative", "rolling-resistance coefficient f_r", 0.01),
    _P("k_drive_front", "k_drive_front", "-", "share", "drive-force share at the front", 0.0),
    _P("k_brake_front", "k_brake_front", "-", "share", "brake-force share at the front", 0.7),
    _P("k_roll", "k_roll", "-", "share", "roll-moment share at the front axle", 0.5),
    _P("power_max", "power_max_w", "W", "positive", "maximum engine power", 270e3),
    _P("drive_force_max", "drive_force_max_n", "N", "positive", "maximum drive force", 7100.0),
    _P(
        "brake_force_max",
        "brake_force_max_n",
        "N",
        "positive",
        "maximum brake force (positive magnitude)",
        20000.0,
    ),
    _P("delta_max", "delta_max_rad", "rad", "steer", "maximum steering angle", 0.4),
    _P("t_drive", "t_drive_s", "s", "positive", "time constant of drive-force changes", 1.0),
    _P("t_brake", "t_brake_s", "s", "positive", "time constant of brake-force changes", 1.0),
    _P("t_delta", "t_delta_s", "s", "positive", "time constant of steering changes", 1.0),
    _P("v_max", "v_max_mps", "m/s", "positive", "maximum speed", 42.5),
)

_TYRE_PARAMS: tuple[_Param, ...] = (
    _P("B", "B", "-", "positive", "magic-formula stiffness factor B", 9.62),
    _P("C", "C", "-", "positive", "magic-formula shape factor C", 2.59),
    _P("E", "E", "-", "finite", "magic-formula curvature factor E", 1.0),
    _P("Fz0", "fz0_n", "N", "positive", "nominal wheel load F_z0", 3000.0),
    _P("eps", "eps", "-", "degression", "load-degression coefficient epsilon", -0.0813),
)

_ENVIRONMENT_PARAMS: tuple[_Param, ...] = (
    _P("rho_air", "rho_air_kgpm3", "kg/m^3", "positive", "air density", 1.2041, default=1.2041),
    _P("g", "g_mps2", "m/s^2", "positive", "gravitational acceleration", 9.81, default=9.81),
)

_REGULARISATION_PARAMS: tuple[_Param, ...] = (
    _P("r_delta", "r_delta", "-", "nonnegative", "weight on steering change, eq. (24)", 10.0),
    _P(
        "r_force",
        "r_force",
        "-",
        "nonnegative",
        "weight on longitudinal-force change, eq. (24), forces in units of force_unit",
        0.5e-8,
    ),
    _P(
        "force_unit",
        "force_unit_n",
        "N",
        "positive",
        "unit of the forces that r_force weights (1 N: the paper's 0.5e-8; 1e4 N: TUM's code)",
        1.0,
        default=1.0,
    ),
)

_DISCRETISATION_PARAMS: tuple[_Param, ...] = (
    _P("ds", "ds_m", "m", "positive", "step of the optimisation grid", 3.0),
    _P("smoothing", "smoothing", "-", "nonnegative", "spline-regression smoothing factor", 10.0),
)


@dataclass(frozen=True)
class _Cross:
    """A check on several keys of one table."""

    keys: tuple[str, ...]
    ok: Callable[..., bool]  # called with the field values in ``keys`` order
    problem: str
    fix: str


_VEHICLE_CROSS: tuple[_Cross, ...] = (
    _Cross(
        ("h_cog", "track_width_front", "track_width_rear"),
        lambda h, tf, tr: h < min(tf, tr),
        "the mass centre must be lower than the narrower track width (at h_cog = "
        "track width / 2 the inner wheels already lift at 1 g of lateral acceleration)",
        "give h_cog in metres above the ground, e.g. h_cog = 0.4",
    ),
)


def _by_key(params: tuple[_Param, ...]) -> dict[str, _Param]:
    return {p.key: p for p in params}


def _rule_phrase(p: _Param) -> str:
    why = f" ({p.rule.why})" if p.rule.why else ""
    return f"must be {p.rule.text}{why}"


def _number(value: Any) -> float | str:
    """``float(value)`` for a real number, else a description of what it is."""
    if isinstance(value, bool):
        return f"the boolean {str(value).lower()}"
    if isinstance(value, numbers.Real):
        return float(value)
    if isinstance(value, str):
        return f"the string {value!r}"
    if isinstance(value, Mapping):
        return "a table"
    if isinstance(value, (list, tuple)):
        return "an array"
    return f"a {type(value).__name__}"


def _check_param(p: _Param, value: Any, where: str, fix_hint: str) -> float:
    """Validate one scalar; return it as a float or raise :class:`InputError`.

    ``where`` names the location (``file: [vehicle] mass`` or ``Vehicle.mass_kg``),
    ``fix_hint`` how to write a value there (``mass = {}`` or ``mass_kg={}``).
    """
    num = _number(value)
    example = fix_hint.format(repr(p.example))
    if isinstance(num, str):
        raise InputError(
            f"{where}: expected a number ({p.doc}, in{p.unit_text or ' -'}), got {num}. "
            f"Fix: write a plain number without quotes, e.g. {example}"
        )
    if not math.isfinite(num):
        raise InputError(
            f"{where} = {num!r}: NaN and infinity are not allowed ({p.doc}). "
            f"Fix: give a finite number, e.g. {example}"
        )
    if not p.rule.ok(num):
        raise InputError(
            f"{where} = {num!r} is not physical: the {p.doc}{f' ({p.unit})' if p.unit_text else ''}"
            f" {_rule_phrase(p)}. Fix: give a value {p.rule.text}, e.g. {example}"
        )
    return num


def _check_cross(crosses: tuple[_Cross, ...], params, values, where: Callable[[str], str]):
    by_key = _by_key(params)
    for c in crosses:
        args = [values[by_key[k].field] for k in c.keys]
        if not c.ok(*args):
            shown = ", ".join(f"{where(k)} = {v!r}" for k, v in zip(c.keys, args, strict=True))
            raise InputError(f"{shown}: {c.problem}. Fix: {c.fix}")


def _validate_dataclass(obj: Any, params: tuple[_Param, ...], crosses=()) -> None:
    """Check and normalise (to float) the scalar fields of a frozen dataclass."""
    cls = type(obj).__name__
    values = {}
    for p in params:
        v = _check_param(p, getattr(obj, p.field), f"{cls}.{p.field}", f"{p.field}={{}}")
        object.__setattr__(obj, p.field, v)
        values[p.field] = v
    _check_cross(crosses, params, values, lambda k: f"{cls}.{_by_key(params)[k].field}")


def _attributes_doc(params: tuple[_Param, ...], table: str) -> str:
    lines = ["", "", "    Attributes (generated from the parameter table; SI units):"]
    for p in params:
        opt = f", default {p.default!r}" if p.default is not None else ""
        lines.append(
            f"        {p.field}: {p.doc} [{p.unit}], {p.rule.text}{opt};"
            f" TOML ``[{table}] {p.key}``."
        )
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------
# The dataclasses
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Tyre:
    """Magic-formula tyre of eq. (5) (dimensionless except ``fz0_n`` in N).

    F_y = mu*Fz*(1 + eps*Fz/Fz0)*sin(C*atan(B*a - E*(B*a - atan(B*a)))), a in rad.
    """

    B: float
    C: float
    E: float
    fz0_n: float
    eps: float

    def __post_init__(self) -> None:
        _validate_dataclass(self, _TYRE_PARAMS)


@dataclass(frozen=True)
class Environment:
    """Air density (kg/m^3) and gravitational acceleration (m/s^2)."""

    rho_air_kgpm3: float = 1.2041
    g_mps2: float = 9.81

    def __post_init__(self) -> None:
        _validate_dataclass(self, _ENVIRONMENT_PARAMS)


@dataclass(frozen=True)
class Regularisation:
    """Weights of the regularisation terms of eq. (24) (dimensionless).

    ``r_force`` weights changes of F* = F_drive + F_brake measured in units of
    ``force_unit_n`` newtons: the paper's Section 5.4 gives 0.5e-8 on forces in N
    (Table A1's 0.5 is the same weight on forces in 10 kN, which is also the unit of
    TUM's open-source code and of its ``penalty_F``).
    """

    r_delta: float
    r_force: float
    force_unit_n: float = 1.0

    def __post_init__(self) -> None:
        _validate_dataclass(self, _REGULARISATION_PARAMS)


@dataclass(frozen=True)
class Discretisation:
    """Optional grid settings: step ``ds_m`` (m) and spline ``smoothing`` (-)."""

    ds_m: float
    smoothing: float

    def __post_init__(self) -> None:
        _validate_dataclass(self, _DISCRETISATION_PARAMS)


@dataclass(frozen=True, kw_only=True)
class Vehicle:
    """A race car: chassis, aero, limits, tyres, environment (SI units).

    Build one with keyword arguments, :func:`load_vehicle` or :func:`vehicle_from_toml`;
    every value is validated on construction (and by :meth:`replace`), raising
    :class:`~seqlap.errors.InputError` for non-physical values.
    """

    name: str
    mass_kg: float
    lf_m: float
    lr_m: float
    track_width_front_m: float
    track_width_rear_m: float
    width_m: float
    safety_margin_m: float = 0.0
    h_cog_m: float
    inertia_z_kgm2: float
    frontal_area_m2: float
    c_drag: float
    c_lift_front: float
    c_lift_rear: float
    c_roll: float
    k_drive_front: float
    k_brake_front: float
    k_roll: float
    power_max_w: float
    drive_force_max_n: float
    brake_force_max_n: float
    delta_max_rad: float
    t_drive_s: float
    t_brake_s: float
    t_delta_s: float
    v_max_mps: float
    tyre_front: Tyre
    tyre_rear: Tyre
    tyre_simple_front: Tyre | None = None
    tyre_simple_rear: Tyre | None = None
    environment: Environment = field(default_factory=Environment)
    regularisation: Regularisation
    discretisation: Discretisation | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise InputError(
                f"Vehicle.name = {self.name!r}: expected a non-empty string. "
                'Fix: give the vehicle a name, e.g. name="devbot"'
            )
        _validate_dataclass(self, _VEHICLE_PARAMS, _VEHICLE_CROSS)
        for attr, cls, optional in _NESTED:
            value = getattr(self, attr)
            if value is None and optional:
                continue
            if not isinstance(value, cls):
                raise InputError(
                    f"Vehicle.{attr}: expected a {cls.__name__}"
                    f"{' or None' if optional else ''}, got {type(value).__name__}. "
                    f"Fix: pass {attr}={cls.__name__}(...)"
                )
        if (self.tyre_simple_front is None) != (self.tyre_simple_rear is None):
            raise InputError(
                f"Vehicle {self.name!r}: the simple tyre is given for one axle only. "
                "Fix: give both tyre_simple_front and tyre_simple_rear "
                "([tyre_simple.front] and [tyre_simple.rear] in TOML) or neither"
            )

    @property
    def wheelbase_m(self) -> float:
        """Wheelbase l = lf + lr (m)."""
        return self.lf_m + self.lr_m

    @property
    def half_width_m(self) -> float:
        """Lateral distance (m) the mass centre must keep from a boundary, eq. (17).

        ``width_m/2 + safety_margin_m``.
        """
        return 0.5 * self.width_m + self.safety_margin_m

    def tyres(self, kind: str = "extended") -> tuple[Tyre, Tyre]:
        """The (front, rear) tyres: ``"extended"`` (default) or ``"simple"``."""
        if kind == "extended":
            return self.tyre_front, self.tyre_rear
        if kind == "simple":
            if self.tyre_simple_front is None or self.tyre_simple_rear is None:
                raise InputError(
                    f"vehicle {self.name!r} has no simple tyre. Fix: add [tyre_simple.front] "
                    "and [tyre_simple.rear] to its TOML file, or use the extended tyre "
                    "(kind='extended')"
                )
            return self.tyre_simple_front, self.tyre_simple_rear
        raise InputError(f"tyre kind {kind!r} is unknown. Fix: use 'extended' or 'simple'")

    def replace(self, **changes: Any) -> Vehicle:
        """A copy with ``changes`` applied (field names as attributes), validated."""
        names = [f.name for f in dataclasses.fields(self)]
        for key in changes:
            if key not in names:
                raise InputError(
                    f"Vehicle.replace: unknown field {key!r}{_did_you_mean(key, names)}. "
                    f"Fields: {', '.join(names)}"
                )
        return dataclasses.replace(self, **changes)


_NESTED: tuple[tuple[str, type, bool], ...] = (
    ("tyre_front", Tyre, False),
    ("tyre_rear", Tyre, False),
    ("tyre_simple_front", Tyre, True),
    ("tyre_simple_rear", Tyre, True),
    ("environment", Environment, False),
    ("regularisation", Regularisation, False),
    ("discretisation", Discretisation, True),
)


@dataclass(frozen=True)
class _Table:
    """Where a dataclass lives in the TOML file."""

    path: str  # dotted TOML table name
    cls: type
    params: tuple[_Param, ...]
    attr: str | None  # Vehicle attribute; None: the scalars of Vehicle itself
    required: bool
    crosses: tuple[_Cross, ...] = ()


_TABLES: tuple[_Table, ...] = (
    _Table("vehicle", Vehicle, _VEHICLE_PARAMS, None, True, _VEHICLE_CROSS),
    _Table("environment", Environment, _ENVIRONMENT_PARAMS, "environment", False),
    _Table("regularisation", Regularisation, _REGULARISATION_PARAMS, "regularisation", True),
    _Table("tyre.front", Tyre, _TYRE_PARAMS, "tyre_front", True),
    _Table("tyre.rear", Tyre, _TYRE_PARAMS, "tyre_rear", True),
    _Table("tyre_simple.front", Tyre, _TYRE_PARAMS, "tyre_simple_front", False),
    _Table("tyre_simple.rear", Tyre, _TYRE_PARAMS, "tyre_simple_rear", False),
    _Table("discretisation", Discretisation, _DISCRETISATION_PARAMS, "discretisation", False),
)

for _cls, _params, _table in (
    (Vehicle, _VEHICLE_PARAMS, "vehicle"),
    (Tyre, _TYRE_PARAMS, "tyre.*"),
    (Environment, _ENVIRONMENT_PARAMS, "environment"),
    (Regularisation, _REGULARISATION_PARAMS, "regularisation"),
    (Discretisation, _DISCRETISATION_PARAMS, "discretisation"),
):
    _fields = {f.name for f in dataclasses.fields(_cls)}
    if not {p.field for p in _params} <= _fields:  # the table must name real fields
        raise SeqlapError(f"vehicle schema table names unknown fields of {_cls.__name__}")
    _cls.__doc__ = (_cls.__doc__ or "").rstrip() + _attributes_doc(_params, _table)
del _cls, _params, _table, _fields


# --------------------------------------------------------------------------------------
# TOML reading
# --------------------------------------------------------------------------------------


def _did_you_mean(key: str, candidates) -> str:
    lower = {c.lower(): c for c in candidates}
    close = difflib.get_close_matches(key.lower(), list(lower), n=1, cutoff=0.6)
    return f" (did you mean {lower[close[0]]!r}?)" if close else ""


def _key_homes() -> dict[str, list[str]]:
    homes: dict[str, list[str]] = {}
    for t in _TABLES:
        for p in t.params:
            homes.setdefault(p.key, []).append(t.path)
    return homes


def _check_unknown(table: Mapping, allowed: list[str], where: str, source: str) -> None:
    for key in table:
        if key in allowed:
            continue
        hint = _did_you_mean(key, allowed)
        homes = _key_homes().get(key)
        if not hint and homes:
            hint = f" ({key!r} belongs in [{homes[0]}])"
        raise InputError(
            f"{source}: unknown key {where}{key!r}{hint}. Fix: remove or rename it; "
            f"allowed here: {', '.join(allowed)}"
        )


def _subtable(doc: Mapping, path: str, source: str) -> Mapping | None:
    node: Any = doc
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    if not isinstance(node, Mapping):
        raise InputError(
            f"{source}: [{path}] must be a table, got {node!r}. "
            f"Fix: write it as a table header [{path}] followed by key = value lines"
        )
    return node


def _read_table(t: _Table, raw: Mapping, source: str) -> dict[str, float]:
    _check_unknown(raw, [p.key for p in t.params], f"[{t.path}] ", source)
    missing = [p for p in t.params if p.key not in raw and p.default is None]
    if missing:
        adds = "; ".join(f"{p.key} = {p.example!r}  # {p.doc}, {p.unit}" for p in missing)
        raise InputError(
            f"{source}: [{t.path}] is missing key(s) {', '.join(p.key for p in missing)}. "
            f"Fix: add to [{t.path}]: {adds}"
        )
    values = {}
    for p in t.params:
        value = raw.get(p.key, p.default)
        where = f"{source}: [{t.path}] {p.key}"
        values[p.field] = _check_param(p, value, where, f"{p.key} = {{}}")
    _check_cross(t.crosses, t.params, values, lambda k: f"{source}: [{t.path}] {k}")
    return values


def _vehicle_from_doc(doc: Mapping, source: str, default_name: str) -> Vehicle:
    top_allowed = ["name", *dict.fromkeys(t.path.split(".")[0] for t in _TABLES)]
    _check_unknown(doc, top_allowed, "", source)
    for parent in {t.path.rsplit(".", 1)[0] for t in _TABLES if "." in t.path}:
        node = _subtable(doc, parent, source)
        if node is not None:
            children = [
                t.path.rsplit(".", 1)[1] for t in _TABLES if t.path.startswith(parent + ".")
            ]
            _check_unknown(node, children, f"[{parent}] ", source)
    name = doc.get("name", default_name)
    if not isinstance(name, str) or not name.strip():
        raise InputError(
            f"{source}: name = {name!r}: expected a non-empty string. "
            'Fix: write e.g. name = "my_car" at the top of the file'
        )
    kwargs: dict[str, Any] = {"name": name}
    for t in _TABLES:
        raw = _subtable(doc, t.path, source)
        if raw is None:
            if t.required:
                raise InputError(
                    f"{source}: table [{t.path}] is missing. Fix: add it with the keys "
                    + ", ".join(p.key for p in t.params)
                )
            if all(p.default is not None for p in t.params):
                raw = {}
            else:
                continue
        values = _read_table(t, raw, source)
        if t.attr is None:
            kwargs.update(values)
        else:
            kwargs[t.attr] = t.cls(**values)
    try:
        return Vehicle(**kwargs)
    except InputError as exc:  # cross-table problems (e.g. one simple tyre only)
        raise InputError(f"{source}: {exc}") from None


def _syntax_error(exc: Exception, source: str) -> InputError:
    msg = str(exc)
    m = re.search(r"line (\d+)", msg)
    line = f":{m.group(1)}" if m else ""
    at = f" at line {m.group(1)}" if m else ""
    return InputError(f"{source}{line}: TOML syntax error: {msg}. Fix the TOML syntax{at}")


def vehicle_from_toml_str(text: str, source: str = "<string>") -> Vehicle:
    """Parse a vehicle from TOML text; ``source`` names it in error messages."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise _syntax_error(exc, source) from None
    return _vehicle_from_doc(doc, source, Path(source).stem or "vehicle")


def vehicle_from_toml(path: str | Path) -> Vehicle:
    """Read and validate a vehicle TOML file (schema: see the module docstring).

    The top-level ``name`` defaults to the file's stem.
    """
    path = Path(path)
    if not path.is_file():
        what = "is a directory, not a file" if path.is_dir() else "does not exist"
        raise InputError(
            f"vehicle file {str(path)!r} {what}. Fix: give the path of a vehicle .toml file "
            f"or a preset name ({', '.join(PRESETS)})"
        )
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(
            f"vehicle file {str(path)!r} cannot be read: {exc}. Fix: check its "
            "permissions and that it is UTF-8 text"
        ) from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise _syntax_error(exc, str(path)) from None
    return _vehicle_from_doc(doc, str(path), path.stem)


# --------------------------------------------------------------------------------------
# TOML writing and schema docs
# --------------------------------------------------------------------------------------


def _table_values(vehicle: Vehicle, t: _Table) -> Any:
    return vehicle if t.attr is None else getattr(vehicle, t.attr)


def vehicle_to_toml(vehicle: Vehicle) -> str:
    """The vehicle as TOML text, in the schema :func:`vehicle_from_toml` reads.

    Floats are written with ``repr`` so the round trip is exact.
    """
    lines = [
        f"# seqlap vehicle {vehicle.name!r}. SI units; forces and limits are magnitudes.",
        f"name = {json.dumps(vehicle.name, ensure_ascii=False)}",
    ]
    for t in _TABLES:
        obj = _table_values(vehicle, t)
        if obj is None:
            continue
        lines += ["", f"[{t.path}]"]
        entries = [(f"{p.key} = {float(getattr(obj, p.field))!r}", p) for p in t.params]
        pad = max(len(e) for e, _ in entries) + 2
        lines += [f"{e.ljust(pad)}# {p.unit}, {p.doc}" for e, p in entries]
    return "\n".join(lines) + "\n"


def vehicle_schema_doc() -> str:
    """A Markdown table of every TOML key: table, key, field, unit, rule, description."""
    rows = ["| table | key | field | unit | must be | description |", "|---|---|---|---|---|---|"]
    for t in _TABLES:
        req = "" if t.required else " (optional)"
        for p in t.params:
            default = f"; default {p.default!r}" if p.default is not None else ""
            rows.append(
                f"| [{t.path}]{req} | {p.key} | {p.field} | {p.unit} | {p.rule.text} "
                f"| {p.doc}{default} |"
            )
    return "\n".join(rows) + "\n"


# --------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------


def _devbot() -> Vehicle:
    """DevBot, the paper's Appendix 1 (Tables A1, A2) = devbot_paper.toml."""
    return Vehicle(
        name="devbot",
        mass_kg=1200.0,
        lf_m=1.5,
        lr_m=1.4,
        track_width_front_m=1.6,
        track_width_rear_m=1.5,
        width_m=2.0,
        safety_margin_m=0.0,
        h_cog_m=0.4,
        inertia_z_kgm2=1260.0,
        frontal_area_m2=1.0,
        c_drag=1.4,
        c_lift_front=2.4,
        c_lift_rear=3.0,
        c_roll=0.010,
        k_drive_front=0.0,
        k_brake_front=0.7,
        k_roll=0.5,
        power_max_w=270e3,
        drive_force_max_n=7100.0,
        brake_force_max_n=20000.0,
        delta_max_rad=0.4,
        t_drive_s=1.0,
        t_brake_s=1.0,
        t_delta_s=1.0,
        v_max_mps=42.5,
        tyre_front=Tyre(B=9.62, C=2.59, E=1.0, fz0_n=3000.0, eps=-0.0813),
        tyre_rear=Tyre(B=8.62, C=2.65, E=1.0, fz0_n=3000.0, eps=-0.1263),
        tyre_simple_front=Tyre(B=10.0, C=2.35, E=1.0, fz0_n=3000.0, eps=0.0),
        tyre_simple_rear=Tyre(B=9.5, C=2.60, E=1.0, fz0_n=3000.0, eps=0.0),
        environment=Environment(rho_air_kgpm3=1.2041, g_mps2=9.81),
        regularisation=Regularisation(r_delta=10.0, r_force=0.5e-8),
        discretisation=None,
    )


def _tum_racecar() -> Vehicle:
    """TUM's open-source default race car = tum_racecar.toml."""
    tyre = Tyre(B=10.0, C=2.5, E=1.0, fz0_n=3000.0, eps=-0.1)
    return Vehicle(
        name="tum_racecar",
        mass_kg=1200.0,
        lf_m=1.6,
        lr_m=1.4,
        track_width_front_m=1.6,
        track_width_rear_m=1.6,
        width_m=2.0,
        safety_margin_m=0.7,
        h_cog_m=0.38,
        inertia_z_kgm2=1200.0,
        frontal_area_m2=1.0,
        c_drag=1.24575,
        c_lift_front=0.74745,
        c_lift_rear=1.24575,
        c_roll=0.013,
        k_drive_front=0.0,
        k_brake_front=0.6,
        k_roll=0.5,
        power_max_w=230000.0,
        drive_force_max_n=7000.0,
        brake_force_max_n=20000.0,
        delta_max_rad=0.35,
        t_drive_s=0.05,
        t_brake_s=0.05,
        t_delta_s=0.2,
        v_max_mps=70.0,
        tyre_front=tyre,
        tyre_rear=tyre,
        environment=Environment(rho_air_kgpm3=1.2041, g_mps2=9.81),
        regularisation=Regularisation(r_delta=10.0, r_force=0.01, force_unit_n=1.0e4),
        discretisation=Discretisation(ds_m=3.0, smoothing=10.0),
    )


_PRESET_FACTORIES: dict[str, Callable[[], Vehicle]] = {
    "devbot": _devbot,
    "tum_racecar": _tum_racecar,
}

#: Names of the built-in vehicles accepted by :func:`load_vehicle`.
PRESETS: tuple[str, ...] = tuple(_PRESET_FACTORIES)


def load_vehicle(name_or_path: str | Path) -> Vehicle:
    """A preset by name (see :data:`PRESETS`) or a vehicle read from a TOML file.

    A :class:`~pathlib.Path`, an existing file, or a string ending in ``.toml`` or
    containing a path separator is read as a file; any other string is a preset name.
    """
    if isinstance(name_or_path, Path):
        return vehicle_from_toml(name_or_path)
    if not isinstance(name_or_path, str):
        raise InputError(
            f"vehicle: expected a preset name or a path, got {type(name_or_path).__name__}. "
            f"Fix: pass one of {', '.join(PRESETS)} or a .toml path"
        )
    text = name_or_path.strip()
    if text in _PRESET_FACTORIES:
        return _PRESET_FACTORIES[text]()
    path = Path(text)
    if text.lower().endswith(".toml") or "/" in text or "\\" in text or path.is_file():
        return vehicle_from_toml(path)
    raise InputError(
        f"unknown vehicle preset {text!r}{_did_you_mean(text, PRESETS)}. "
        f"Fix: use one of the presets {', '.join(PRESETS)} or a path to a .toml file"
    )
