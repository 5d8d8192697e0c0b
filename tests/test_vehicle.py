"""Tests of seqlap.vehicle: presets, TOML round trip, shared files, errors."""

from __future__ import annotations

import dataclasses
import math
import re

import pytest
from conftest import needs_shared

from seqlap.errors import InputError
from seqlap.vehicle import (
    PRESETS,
    Discretisation,
    Environment,
    Regularisation,
    Tyre,
    Vehicle,
    load_vehicle,
    vehicle_from_toml,
    vehicle_from_toml_str,
    vehicle_schema_doc,
    vehicle_to_toml,
)

SHARED_FILES = {"devbot": "devbot_paper.toml", "tum_racecar": "tum_racecar.toml"}


@pytest.fixture
def devbot_toml() -> str:
    return vehicle_to_toml(load_vehicle("devbot"))


def _write(tmp_path, text: str, name: str = "car.toml"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def _set(text: str, table: str, key: str, value: str) -> str:
    """Replace ``key = ...`` inside ``[table]`` of a vehicle_to_toml text."""
    head = f"[{table}]\n"
    start = text.index(head) + len(head)
    end = text.find("\n[", start)
    end = len(text) if end < 0 else end
    body, n = re.subn(rf"(?m)^{re.escape(key)} = .*$", f"{key} = {value}", text[start:end])
    assert n == 1, (table, key)
    return text[:start] + body + text[end:]


def _drop(text: str, table: str, key: str) -> str:
    head = f"[{table}]\n"
    start = text.index(head) + len(head)
    end = text.find("\n[", start)
    end = len(text) if end < 0 else end
    body, n = re.subn(rf"(?m)^{re.escape(key)} = .*\n", "", text[start:end])
    assert n == 1, (table, key)
    return text[:start] + body + text[end:]


def _load_error(tmp_path, text: str) -> str:
    path = _write(tmp_path, text)
    with pytest.raises(InputError) as info:
        vehicle_from_toml(path)
    msg = str(info.value)
    assert str(path) in msg  # every file error names the file
    return msg


# ----------------------------------------------------------------------------- presets


@pytest.mark.parametrize("name", PRESETS)
def test_presets_load(name):
    v = load_vehicle(name)
    assert isinstance(v, Vehicle)
    assert v.name == name
    assert math.isclose(v.wheelbase_m, v.lf_m + v.lr_m)
    assert v.half_width_m == pytest.approx(v.width_m / 2 + v.safety_margin_m)
    front, rear = v.tyres()
    assert isinstance(front, Tyre) and isinstance(rear, Tyre)
    assert v.brake_force_max_n > 0


def test_preset_values():
    d = load_vehicle("devbot")
    assert d.wheelbase_m == pytest.approx(2.9)
    assert d.half_width_m == pytest.approx(1.0)
    assert d.tyres("simple") == (
        Tyre(10.0, 2.35, 1.0, 3000.0, 0.0),
        Tyre(9.5, 2.60, 1.0, 3000.0, 0.0),
    )
    assert d.regularisation.r_force == pytest.approx(0.5e-8)
    assert d.discretisation is None
    t = load_vehicle("tum_racecar")
    assert t.half_width_m == pytest.approx(1.7)
    assert t.discretisation == Discretisation(3.0, 10.0)
    with pytest.raises(InputError, match=r"no simple tyre.*tyre_simple\.front"):
        t.tyres("simple")
    with pytest.raises(InputError, match="'extended' or 'simple'"):
        d.tyres("magic")


@pytest.mark.parametrize("name", PRESETS)
def test_toml_round_trip(name, tmp_path):
    v = load_vehicle(name)
    text = vehicle_to_toml(v)
    assert vehicle_from_toml_str(text) == v
    path = _write(tmp_path, text)
    assert vehicle_from_toml(path) == v
    assert load_vehicle(path) == v
    assert load_vehicle(str(path)) == v


@needs_shared
@pytest.mark.shared
@pytest.mark.parametrize("name", PRESETS)
def test_shared_file_equals_preset(name, shared_data):
    path = shared_data / "vehicle_reference" / SHARED_FILES[name]
    from_file = vehicle_from_toml(path)
    preset = load_vehicle(name)
    if name == "tum_racecar":
        # the shared file's r_force is "that code's penalty_F, on its scaled forces"
        # (F / 10 kN); the file cannot say so in a key, the preset does
        assert from_file.regularisation.force_unit_n == 1.0
        assert preset.regularisation.force_unit_n == 1.0e4
        from_file = from_file.replace(regularisation=preset.regularisation)
    assert from_file == preset


def test_frozen():
    v = load_vehicle("devbot")
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.mass_kg = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.tyre_front.B = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.environment.g_mps2 = 1.0  # type: ignore[misc]


def test_replace_is_validated():
    v = load_vehicle("devbot")
    w = v.replace(mass_kg=800)
    assert w.mass_kg == 800.0 and isinstance(w.mass_kg, float)
    assert v.mass_kg == 1200.0
    with pytest.raises(InputError, match=r"Vehicle\.mass_kg = -1\.0 is not physical.*> 0"):
        v.replace(mass_kg=-1.0)
    with pytest.raises(InputError, match="did you mean 'mass_kg'"):
        v.replace(mass=1.0)
    with pytest.raises(InputError, match="Tyre"):
        v.replace(tyre_front="soft")
    with pytest.raises(InputError, match="one axle only"):
        v.replace(tyre_simple_rear=None)


def test_direct_construction_is_validated():
    with pytest.raises(InputError, match=r"Tyre\.eps = 0\.1 .*load degression"):
        Tyre(10.0, 2.5, 1.0, 3000.0, 0.1)
    with pytest.raises(InputError, match=r"Environment\.g_mps2.*NaN"):
        Environment(g_mps2=float("nan"))
    with pytest.raises(InputError, match=r"Regularisation\.r_delta.*boolean"):
        Regularisation(True, 0.0)
    with pytest.raises(InputError, match=r"Discretisation\.ds_m"):
        Discretisation(0.0, 1.0)


def test_schema_doc_and_docstrings():
    doc = vehicle_schema_doc()
    assert "| [vehicle] | mass | mass_kg | kg | > 0 |" in doc
    assert "[tyre_simple.front] (optional)" in doc
    assert "mass_kg: vehicle mass m [kg]" in (Vehicle.__doc__ or "")
    assert "fz0_n: nominal wheel load" in (Tyre.__doc__ or "")


# ----------------------------------------------------------------------------- load_vehicle


def test_unknown_preset_lists_presets():
    with pytest.raises(InputError) as info:
        load_vehicle("devbt")
    msg = str(info.value)
    assert "unknown vehicle preset 'devbt'" in msg
    assert "did you mean 'devbot'" in msg
    for name in PRESETS:
        assert name in msg


def test_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(InputError) as info:
        load_vehicle(str(path))
    msg = str(info.value)
    assert str(path) in msg and "does not exist" in msg and "devbot" in msg
    with pytest.raises(InputError, match="is a directory"):
        vehicle_from_toml(tmp_path)


# ----------------------------------------------------------------------------- TOML errors


def test_syntax_error_names_file_and_line(tmp_path, devbot_toml):
    lines = devbot_toml.splitlines()
    lines[5] = "mass = = 3"
    msg = _load_error(tmp_path, "\n".join(lines))
    assert ":6: TOML syntax error" in msg
    assert "line 6" in msg


def test_unknown_key_did_you_mean(tmp_path, devbot_toml):
    msg = _load_error(tmp_path, devbot_toml.replace("\nmass = ", "\nmas = "))
    assert "unknown key [vehicle] 'mas'" in msg
    assert "did you mean 'mass'" in msg
    msg = _load_error(tmp_path, devbot_toml.replace("\nFz0 = ", "\nfz0 = ", 1))
    assert "[tyre.front] 'fz0'" in msg and "did you mean 'Fz0'" in msg
    msg = _load_error(tmp_path, devbot_toml.replace("\nk_roll = ", "\nk_rol = "))
    assert "did you mean 'k_roll'" in msg


def test_unknown_key_in_wrong_table(tmp_path, devbot_toml):
    text = devbot_toml.replace("[vehicle]\n", "[vehicle]\nrho_air = 1.2\n")
    msg = _load_error(tmp_path, text)
    assert "'rho_air' belongs in [environment]" in msg


def test_unknown_tables(tmp_path, devbot_toml):
    msg = _load_error(tmp_path, devbot_toml + "\n[tyres.front]\nB = 1.0\n")
    assert "unknown key 'tyres'" in msg and "did you mean 'tyre'" in msg
    msg = _load_error(tmp_path, devbot_toml + "\n[tyre.frnt]\nB = 1.0\n")
    assert "unknown key [tyre] 'frnt'" in msg and "did you mean 'front'" in msg


def test_missing_key(tmp_path, devbot_toml):
    msg = _load_error(tmp_path, _drop(devbot_toml, "vehicle", "inertia_z"))
    assert "[vehicle] is missing key(s) inertia_z" in msg
    assert "Fix: add to [vehicle]: inertia_z = " in msg and "kg m^2" in msg
    msg = _load_error(tmp_path, _drop(devbot_toml, "tyre.rear", "eps"))
    assert "[tyre.rear] is missing key(s) eps" in msg


def test_missing_table(tmp_path, devbot_toml):
    text = (
        devbot_toml.split("[tyre.rear]")[0]
        + "[tyre_simple.front]"
        + (devbot_toml.split("[tyre_simple.front]")[1])
    )
    msg = _load_error(tmp_path, text)
    assert "table [tyre.rear] is missing" in msg and "B, C, E, Fz0, eps" in msg


def test_optional_keys_and_tables(devbot_toml):
    text = _drop(devbot_toml, "vehicle", "safety_margin")
    text = text.replace("[environment]\nrho_air = 1.2041", "[environment]")
    text = re.sub(r"(?m)^g = .*\n", "", text)
    v = vehicle_from_toml_str(text)
    assert v == load_vehicle("devbot")
    no_simple = devbot_toml.split("[tyre_simple.front]")[0]
    v = vehicle_from_toml_str(no_simple)
    assert v.tyre_simple_front is None and v.tyre_simple_rear is None
    half = devbot_toml.split("[tyre_simple.rear]")[0]
    with pytest.raises(InputError, match="one axle only"):
        vehicle_from_toml_str(half)
    nameless = devbot_toml.replace('name = "devbot"\n', "")
    assert vehicle_from_toml_str(nameless, source="my_car.toml").name == "my_car"


@pytest.mark.parametrize(
    ("value", "what"),
    [('"1200"', "the string '1200'"), ("true", "the boolean true"), ("[1.0]", "an array")],
)
def test_wrong_type(tmp_path, devbot_toml, value, what):
    msg = _load_error(tmp_path, _set(devbot_toml, "vehicle", "mass", value))
    assert "[vehicle] mass" in msg
    assert f"expected a number (vehicle mass m, in kg), got {what}" in msg
    assert "mass = 1200.0" in msg


def test_integer_accepted(devbot_toml):
    v = vehicle_from_toml_str(_set(devbot_toml, "vehicle", "mass", "1200"))
    assert v.mass_kg == 1200.0 and isinstance(v.mass_kg, float)


def test_table_of_wrong_type(tmp_path, devbot_toml):
    head, rest = devbot_toml.split("[environment]\n")
    rest = rest.split("\n", 2)[2]  # drop the rho_air and g lines
    msg = _load_error(tmp_path, head.replace("name =", "environment = 3\nname =") + rest)
    assert "[environment] must be a table, got 3" in msg


def test_bad_name(tmp_path, devbot_toml):
    msg = _load_error(tmp_path, devbot_toml.replace('name = "devbot"', "name = 3"))
    assert "name = 3" in msg and "non-empty string" in msg


NONPHYSICAL = [
    ("vehicle", "mass", "0.0", "> 0"),
    ("vehicle", "mass", "-5.0", "> 0"),
    ("vehicle", "lf", "-0.1", "> 0"),
    ("vehicle", "lf", "0.0", "> 0"),
    ("vehicle", "lr", "-0.1", "> 0"),
    ("vehicle", "lr", "0.0", "> 0"),
    ("vehicle", "width", "0.0", "> 0"),
    ("vehicle", "track_width_front", "-1.6", "> 0"),
    ("vehicle", "track_width_rear", "0.0", "> 0"),
    ("vehicle", "safety_margin", "-0.1", ">= 0"),
    ("vehicle", "k_drive_front", "1.5", "in [0, 1]"),
    ("vehicle", "k_brake_front", "-0.1", "in [0, 1]"),
    ("vehicle", "k_roll", "2.0", "in [0, 1]"),
    ("vehicle", "power_max", "0.0", "> 0"),
    ("vehicle", "drive_force_max", "-1.0", "> 0"),
    ("vehicle", "brake_force_max", "-20000.0", "> 0"),
    ("vehicle", "delta_max", "0.0", "in (0, pi/2) rad"),
    ("vehicle", "delta_max", "23.0", "not degrees"),
    ("vehicle", "t_drive", "0.0", "> 0"),
    ("vehicle", "t_brake", "-1.0", "> 0"),
    ("vehicle", "t_delta", "0.0", "> 0"),
    ("vehicle", "v_max", "0.0", "> 0"),
    ("vehicle", "c_roll", "-0.01", ">= 0"),
    ("vehicle", "c_drag", "-1.0", ">= 0"),
    ("vehicle", "h_cog", "-0.4", ">= 0"),
    ("vehicle", "inertia_z", "0.0", "> 0"),
    ("tyre.front", "B", "0.0", "> 0"),
    ("tyre.rear", "C", "-2.0", "> 0"),
    ("tyre.front", "Fz0", "0.0", "> 0"),
    ("tyre.front", "eps", "0.05", "load degression"),
    ("tyre.rear", "eps", "-0.3", "4*Fz0"),
    ("tyre_simple.rear", "eps", "0.01", "in (-0.25, 0]"),
    ("environment", "rho_air", "0.0", "> 0"),
    ("environment", "g", "-9.81", "> 0"),
    ("regularisation", "r_delta", "-1.0", ">= 0"),
    ("regularisation", "r_force", "-1e-9", ">= 0"),
]


@pytest.mark.parametrize(("table", "key", "value", "rule"), NONPHYSICAL)
def test_nonphysical_values(tmp_path, devbot_toml, table, key, value, rule):
    msg = _load_error(tmp_path, _set(devbot_toml, table, key, value))
    assert f"[{table}] {key} = {float(value)!r} is not physical" in msg
    assert rule in msg
    assert "Fix: give a value" in msg


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
@pytest.mark.parametrize(("table", "key"), [("vehicle", "c_lift_front"), ("tyre.front", "E")])
def test_nan_inf_rejected(tmp_path, devbot_toml, table, key, value):
    msg = _load_error(tmp_path, _set(devbot_toml, table, key, value))
    assert f"[{table}] {key}" in msg and "NaN and infinity are not allowed" in msg


def test_mass_centre_above_the_track_width_is_refused(tmp_path, devbot_toml):
    msg = _load_error(tmp_path, _set(devbot_toml, "vehicle", "h_cog", "40.0"))
    assert "[vehicle] h_cog = 40.0" in msg and "lower than the narrower track width" in msg
    assert vehicle_from_toml_str(_set(devbot_toml, "vehicle", "h_cog", "1.2")).h_cog_m == 1.2


def test_discretisation(tmp_path, devbot_toml):
    text = devbot_toml + "\n[discretisation]\nds = 2.0\nsmoothing = 0.0\n"
    assert vehicle_from_toml_str(text).discretisation == Discretisation(2.0, 0.0)
    msg = _load_error(tmp_path, devbot_toml + "\n[discretisation]\nds = 0.0\nsmoothing = 1.0\n")
    assert "[discretisation] ds = 0.0 is not physical" in msg
    msg = _load_error(tmp_path, devbot_toml + "\n[discretisation]\nds = 1.0\n")
    assert "[discretisation] is missing key(s) smoothing" in msg
