"""Tests of seqlap.friction: maps, patches, scenarios and the per-wheel friction fit."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import needs_shared

from seqlap.errors import InputError
from seqlap.friction import (
    MU_MAX,
    WHEELS,
    CirclePatch,
    FrictionBasis,
    FrictionMap,
    PolygonPatch,
    ScalePatch,
    WheelFrictionFitter,
    fit_wheel_friction,
    load_friction_files,
    load_scenario,
    patches_from_spec,
)
from seqlap.track import Track
from seqlap.vehicle import load_vehicle, vehicle_to_toml

# ----------------------------------------------------------------------------- helpers


def write_tpa(folder: Path, xy: np.ndarray, mu: np.ndarray, order: np.ndarray | None = None):
    """Write a tpamap CSV and tpadata JSON (keys in ``order``) and return both paths."""
    tpamap = folder / "t_tpamap.csv"
    tpadata = folder / "t_tpadata.json"
    lines = ["# x_m;y_m"] + [f"{x:.4f};{y:.4f}" for x, y in xy]
    tpamap.write_text("\n".join(lines) + "\n")
    order = np.arange(len(mu)) if order is None else order
    tpadata.write_text(json.dumps({str(int(i)): [float(mu[i])] for i in order}))
    return tpamap, tpadata


def grid_points(x0: float, y0: float, nx: int, ny: int, h: float = 0.5) -> np.ndarray:
    gx, gy = np.meshgrid(x0 + h * np.arange(nx), y0 + h * np.arange(ny), indexing="ij")
    return np.column_stack([gx.ravel(), gy.ravel()])


def straight_track(n_points: int = 6, ds: float = 3.0, half_width: float = 5.0, heading=0.0):
    """A straight stand-in for seqlap.track.Track through the origin."""
    s = ds * np.arange(n_points)
    tangent = np.array([math.cos(heading), math.sin(heading)])
    normal = np.array([-tangent[1], tangent[0]])
    width = np.full(n_points, half_width)
    return SimpleNamespace(
        x_m=s * tangent[0],
        y_m=s * tangent[1],
        heading_rad=np.full(n_points, heading),
        normal_left=np.tile(normal, (n_points, 1)),
        width_left_m=width,
        width_right_m=width,
        lateral_bounds=lambda hw: (-width + hw, width - hw),
    )


VEHICLE = SimpleNamespace(
    lf_m=1.5,
    lr_m=1.25,
    track_width_front_m=1.6,
    track_width_rear_m=1.4,
    width_m=2.0,
    safety_margin_m=0.25,
)


class FunctionMap:
    """A friction-map stand-in with an analytic mu(x, y) that records its queries."""

    def __init__(self, func):
        self.func = func
        self.queries: list[tuple[np.ndarray, np.ndarray]] = []

    def mu(self, x, y):
        self.queries.append((np.array(x), np.array(y)))
        return self.func(np.asarray(x, dtype=float), np.asarray(y, dtype=float))


# ----------------------------------------------------------------------------- map loading


def test_tpa_map_nearest_cell(tmp_path):
    xy = grid_points(10.0, -3.0, 4, 3)
    mu = 0.5 + 0.01 * np.arange(len(xy))
    rng = np.random.default_rng(0)
    order = rng.permutation(len(xy))  # the JSON need not be in row order
    fmap = FrictionMap.from_tpa(*write_tpa(tmp_path, xy, mu, order))
    np.testing.assert_allclose(fmap.mu(xy[:, 0], xy[:, 1]), mu)
    # random points inside the map: the nearest cell centre, by brute force
    q = rng.uniform([10.0 - 0.24, -3.24], [11.5 + 0.24, -2.0 + 0.24], size=(200, 2))
    nearest = np.argmin(((q[:, None, :] - xy[None, :, :]) ** 2).sum(-1), axis=1)
    np.testing.assert_allclose(fmap.mu(q[:, 0], q[:, 1]), mu[nearest])


def test_mu_keeps_the_input_shape():
    fmap = FrictionMap.from_points([0.0, 0.5, 0.0, 0.5], [0.0, 0.0, 0.5, 0.5], [1, 2, 3, 4])
    assert fmap.mu(np.zeros((2, 3, 4)), np.zeros((2, 3, 4))).shape == (2, 3, 4)
    assert fmap.mu(0.5, 0.5).shape == ()
    assert float(fmap.mu(0.5, 0.5)) == 4.0


def test_grid_map_with_holes_uses_nearest_filled_cell():
    # an L-shaped set of cells; the hole at (0.5, 0.5) is within one cell of three cells
    xy = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0], [0.0, 0.5], [0.0, 1.0]])
    fmap = FrictionMap.from_points(xy[:, 0], xy[:, 1], [1.0, 2.0, 3.0, 4.0, 5.0])
    assert float(fmap.mu(0.5, 0.5)) in (2.0, 4.0)
    assert float(fmap.mu(1.02, 0.01)) == 3.0


def test_outside_map_raises_with_count_and_location(tmp_path):
    xy = grid_points(0.0, 0.0, 3, 3)
    fmap = FrictionMap.from_tpa(*write_tpa(tmp_path, xy, np.full(len(xy), 0.9)))
    # within one cell beyond the edge cell: still the nearest cell
    np.testing.assert_allclose(fmap.mu([-0.7, 1.0 + 0.7, 0.5], [0.5, 0.5, -0.74]), 0.9)
    with pytest.raises(InputError) as err:
        fmap.mu([0.5, 3.0, 5.0], [0.5, 0.5, 0.5])
    message = str(err.value)
    assert "2 of 3 query points are outside" in message
    assert "x=3.00 m, y=0.50 m" in message
    assert "outside_mu" in message


def test_outside_mu_and_infinite_reach(tmp_path):
    xy = grid_points(0.0, 0.0, 3, 3)
    mu = np.arange(9.0) / 10
    paths = write_tpa(tmp_path, xy, mu)
    fixed = FrictionMap.from_tpa(*paths, outside_mu=0.6)
    np.testing.assert_allclose(fixed.mu([0.0, 50.0], [0.0, -7.0]), [0.0, 0.6])
    nearest = FrictionMap.from_tpa(*paths, reach_m=math.inf)
    np.testing.assert_allclose(nearest.mu([50.0, -50.0], [50.0, 0.0]), [mu[8], mu[0]])
    with pytest.raises(InputError, match="outside_mu"):
        FrictionMap.from_tpa(*paths, outside_mu=-0.1)


def test_non_finite_query_raises():
    with pytest.raises(InputError, match="NaN or infinite"):
        FrictionMap.constant(1.0).mu([0.0, np.nan], [0.0, 0.0])


def test_tpa_file_errors(tmp_path):
    xy = grid_points(0.0, 0.0, 2, 2)
    tpamap, tpadata = write_tpa(tmp_path, xy, np.ones(4))
    tpadata.write_text(json.dumps({"0": [1.0], "1": [1.0], "2": [1.0]}))
    with pytest.raises(InputError, match=r"1 of the tpamap's 4 rows have no mu \(first: row 3\)"):
        FrictionMap.from_tpa(tpamap, tpadata)
    tpadata.write_text(json.dumps({"0": [1.0], "1": [-1.0], "2": [1.0], "3": [1.0]}))
    with pytest.raises(InputError, match=r"key '1'.*mu >= 0"):
        FrictionMap.from_tpa(tpamap, tpadata)
    tpadata.write_text(json.dumps({"0": [1.0], "1": [1.0], "2": [1.0], "7": [1.0]}))
    with pytest.raises(InputError, match="row index 7 is outside"):
        FrictionMap.from_tpa(tpamap, tpadata)
    tpadata.write_text('{"0": [1.0],\n "1": [1.0}')
    with pytest.raises(InputError, match=r"t_tpadata.json, line 2 column"):
        FrictionMap.from_tpa(tpamap, tpadata)
    tpamap.write_text("# x_m;y_m\n0;0\n0.5;zero\n")
    with pytest.raises(InputError, match=r"t_tpamap.csv, line 3: expected 2 numbers"):
        FrictionMap.from_tpa(tpamap, tpadata)
    with pytest.raises(InputError, match="file not found"):
        FrictionMap.from_tpa(tmp_path / "missing.csv", tpadata)


def test_duplicate_cells_rejected():
    with pytest.raises(InputError, match=r"rows 0 and 2 .* same cell"):
        FrictionMap.from_points([0.0, 0.5, 0.0], [0.0, 0.0, 0.0], [1.0, 1.0, 0.5])


def test_tpamap_duplicate_cell_blames_the_tpamap(tmp_path):
    tpamap, tpadata = tmp_path / "t_tpamap.csv", tmp_path / "t_tpadata.json"
    tpamap.write_text("# x_m;y_m\n0;0\n0.5;0\n0;0\n")
    tpadata.write_text('{"0": [1.0], "1": [1.0], "2": [0.5]}')
    with pytest.raises(InputError, match=r"t_tpamap\.csv: cells 0 and 2 .* same position") as err:
        FrictionMap.from_tpa(tpamap, tpadata)
    assert "tpadata.json" not in str(err.value)


def test_plain_csv_gridded_and_scattered(tmp_path):
    gridded = tmp_path / "grid.csv"
    gridded.write_text("# x_m,y_m,mu\n0,0,0.8\n1,0,0.9\n0,1,1.0\n1,1,1.1\n")
    fmap = FrictionMap.from_csv(gridded)
    np.testing.assert_allclose(
        fmap.mu([0.1, 0.9, 0.2, 1.3], [0.2, 0.1, 0.9, 1.4]), [0.8, 0.9, 1.0, 1.1]
    )

    scattered = tmp_path / "scattered.csv"  # no header
    pts = np.array([[0.0, 0.0, 0.5], [3.3, 0.1, 0.6], [1.7, 2.9, 0.7], [0.2, 4.4, 0.0]])
    scattered.write_text("\n".join(",".join(f"{v}" for v in row) for row in pts))
    fmap = FrictionMap.from_csv(scattered)
    q = np.array([[0.5, 0.5], [3.0, 0.5], [1.5, 2.5], [0.0, 4.0]])
    np.testing.assert_allclose(fmap.mu(q[:, 0], q[:, 1]), pts[:, 2])
    with pytest.raises(InputError, match="outside"):
        fmap.mu(100.0, 100.0)


def test_scattered_points_with_round_coordinates_are_not_a_grid():
    # the coordinates lie on a 4 m lattice, but no point has a lattice neighbour
    fmap = FrictionMap.from_points([0.0, 8.0, 0.0, 4.0], [0.0, 0.0, 8.0, 4.0], [0.1, 0.2, 0.3, 0.4])
    np.testing.assert_allclose(
        fmap.mu([2.0, 6.5, 1.0, 4.5], [1.0, 0.5, 6.5, 3.0]), [0.1, 0.2, 0.3, 0.4]
    )


def test_plain_csv_errors(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("# x_m,y_m,mu\n0,0,1\n1,0\n")
    with pytest.raises(InputError, match=r"bad.csv, line 3: expected 3 numbers"):
        FrictionMap.from_csv(bad)
    bad.write_text("0,0,1\n1,0,-0.5\n")
    with pytest.raises(InputError, match=r"row 1 .*mu = -0.5"):
        FrictionMap.from_csv(bad)
    bad.write_text("# only a header\n")
    with pytest.raises(InputError, match="no data rows"):
        FrictionMap.from_csv(bad)


def test_constant_map():
    fmap = FrictionMap.constant(0.75)
    np.testing.assert_allclose(fmap.mu([1e6, -3.0], [0.0, 2.0]), 0.75)
    assert fmap.constant_mu == 0.75
    assert fmap.patched([ScalePatch(0.5)]).constant_mu == pytest.approx(0.375)
    assert fmap.patched([CirclePatch(0, 0, 1, 0.2)]).constant_mu is None
    assert FrictionMap.constant(0.0).constant_mu == 0.0
    with pytest.raises(InputError, match=">= 0"):
        FrictionMap.constant(-1.0)


def test_load_friction_files(tmp_path):
    xy = grid_points(0.0, 0.0, 2, 2)
    tpamap, tpadata = write_tpa(tmp_path, xy, np.array([0.5, 0.6, 0.7, 0.8]))
    for paths in ([tpamap, tpadata], [str(tpadata), str(tpamap)]):
        np.testing.assert_allclose(load_friction_files(paths).mu(0.5, 0.5), 0.8)
    plain = tmp_path / "plain.csv"
    plain.write_text("0,0,0.3\n")
    assert float(load_friction_files([plain]).mu(0.1, 0.1)) == 0.3
    assert load_friction_files(["0.9"]).constant_mu == 0.9
    with pytest.raises(InputError, match="needs its tpadata"):
        load_friction_files([tpamap])
    with pytest.raises(InputError, match=r"exactly one ending in \.json"):
        load_friction_files([tpamap, plain])
    with pytest.raises(InputError, match="give one plain CSV"):
        load_friction_files([])


def test_from_spec(tmp_path):
    xy = grid_points(0.0, 0.0, 2, 2)
    write_tpa(tmp_path, xy, np.full(4, 0.95))
    fmap = FrictionMap.from_spec({"tpamap": "t_tpamap.csv", "tpadata": "t_tpadata.json"}, tmp_path)
    assert float(fmap.mu(0.2, 0.2)) == 0.95
    assert FrictionMap.from_spec({"constant": 1.1}, tmp_path).constant_mu == 1.1
    with pytest.raises(InputError, match=r"my.json: key 'friction': expected"):
        FrictionMap.from_spec({"constant": 1.0, "x": 2}, tmp_path, source="my.json: key 'friction'")
    with pytest.raises(InputError, match="constant friction mu must be"):
        FrictionMap.from_spec({"constant": "wet"}, tmp_path)


def test_map_is_immutable():
    fmap = FrictionMap.constant(1.0)
    with pytest.raises(AttributeError):
        fmap.outside_mu = 0.5  # type: ignore[misc]
    values = np.array([1.0, 2.0])
    grid = FrictionMap.from_points([0.0, 1.0], [0.0, 0.0], values)
    values[0] = 7.0  # the map took a copy
    assert float(grid.mu(0.0, 0.0)) == 1.0


# ----------------------------------------------------------------------------- patches


def test_circle_patch_inclusive_boundary():
    fmap = FrictionMap.constant(1.0).patched([CirclePatch(10.0, 0.0, 2.0, 0.4)])
    np.testing.assert_allclose(
        fmap.mu([10.0, 12.0, 12.01, 8.5], [0.0, 0.0, 0.0, 1.3]), [0.4, 0.4, 1.0, 0.4]
    )


def test_polygon_patch():
    square = PolygonPatch(((0, 0), (4, 0), (4, 4), (0, 4)), 0.5)
    assert square.vertices == ((0.0, 0.0), (4.0, 0.0), (4.0, 4.0), (0.0, 4.0))
    fmap = FrictionMap.constant(1.0).patched([square])
    x = np.array([[1.0, 5.0], [3.9, -0.1]])
    y = np.array([[1.0, 1.0], [3.9, 2.0]])
    np.testing.assert_allclose(fmap.mu(x, y), [[0.5, 1.0], [0.5, 1.0]])
    triangle = PolygonPatch(np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]]), 0.1)
    assert triangle.vertices[1] == (2.0, 0.0)
    with pytest.raises(InputError, match="at least 3"):
        PolygonPatch(((0, 0), (1, 1)), 0.5)


@pytest.mark.parametrize(
    ("vertices", "match"),
    [
        # two corners of a square swapped: a bowtie, two triangles instead of the square
        (
            ((0, 0), (4, 4), (4, 0), (0, 4)),
            r"its edge from \[0.0, 0.0\] to \[4.0, 4.0\] crosses the edge from "
            r"\[4.0, 0.0\] to \[0.0, 4.0\]; list the corners in order",
        ),
        (((0, 0), (2, 2), (5, 5)), "encloses no area"),
        (((3, 3), (3, 3), (3, 3)), "encloses no area"),
    ],
)
def test_a_polygon_that_crosses_itself_or_encloses_nothing_is_refused(vertices, match):
    with pytest.raises(InputError, match=match):
        PolygonPatch(vertices, 0.5)


def test_a_polygon_may_repeat_its_first_corner_at_the_end():
    closed = PolygonPatch(((0, 0), (4, 0), (4, 4), (0, 4), (0, 0)), 0.5)
    np.testing.assert_allclose(FrictionMap.constant(1.0).patched([closed]).mu(2.0, 2.0), 0.5)


def test_scale_and_patch_order():
    circle = CirclePatch(0.0, 0.0, 1.0, 0.6)
    scale = ScalePatch(0.5)
    base = FrictionMap.constant(1.0)
    circle_then_scale = base.patched([circle, scale])
    scale_then_circle = base.patched([scale, circle])
    np.testing.assert_allclose(circle_then_scale.mu([0.0, 5.0], [0.0, 0.0]), [0.3, 0.5])
    np.testing.assert_allclose(scale_then_circle.mu([0.0, 5.0], [0.0, 0.0]), [0.6, 0.5])
    # patching in two steps equals patching in one
    two_steps = base.patched([circle]).patched([scale])
    np.testing.assert_allclose(two_steps.mu([0.0, 5.0], [0.0, 0.0]), [0.3, 0.5])
    assert two_steps.patches == (circle, scale)


def test_patched_leaves_base_unchanged(tmp_path):
    xy = grid_points(0.0, 0.0, 5, 5)
    mu = np.linspace(0.8, 1.2, len(xy))
    base = FrictionMap.from_tpa(*write_tpa(tmp_path, xy, mu))
    patched = base.patched([CirclePatch(1.0, 1.0, 0.6, 0.0), ScalePatch(0.9)])
    assert patched is not base
    assert base.patches == ()
    np.testing.assert_allclose(base.mu(xy[:, 0], xy[:, 1]), mu)
    changed = patched.mu(xy[:, 0], xy[:, 1])
    inside = np.hypot(xy[:, 0] - 1.0, xy[:, 1] - 1.0) <= 0.6
    np.testing.assert_allclose(changed[inside], 0.0)
    np.testing.assert_allclose(changed[~inside], 0.9 * mu[~inside])


def test_zero_mu_patch_and_zero_scale():
    fmap = FrictionMap.constant(1.2).patched([CirclePatch(0.0, 0.0, 3.0, 0.0)])
    np.testing.assert_array_equal(fmap.mu([0.0, 2.9, 3.1], [0.0, 0.0, 0.0]), [0.0, 0.0, 1.2])
    np.testing.assert_array_equal(FrictionMap.constant(1.0).patched([ScalePatch(0)]).mu(1, 1), 0.0)


def test_patch_covers_points_outside_the_map():
    base = FrictionMap.from_points([0.0, 0.5], [0.0, 0.0], [1.0, 1.0])
    patched = base.patched([CirclePatch(20.0, 0.0, 1.0, 0.7)])
    np.testing.assert_allclose(patched.mu([0.0, 20.5], [0.0, 0.0]), [1.0, 0.7])
    with pytest.raises(InputError, match="outside"):
        base.patched([ScalePatch(0.9)]).mu(20.5, 0.0)


def test_patch_validation():
    with pytest.raises(InputError, match="radius"):
        CirclePatch(0, 0, -1, 0.5)
    with pytest.raises(InputError, match="circle mu"):
        CirclePatch(0, 0, 1, -0.5)
    with pytest.raises(InputError, match="scale factor"):
        ScalePatch(-0.1)
    with pytest.raises(InputError, match="use CirclePatch"):
        FrictionMap.constant(1.0).patched([{"scale": 0.5}])  # type: ignore[list-item]


def test_patches_from_spec():
    patches = patches_from_spec(
        [
            {"circle": [1, 2, 3], "mu": 0.7},
            {"polygon": [[0, 0], [1, 0], [0, 1]], "mu": 0},
            {"scale": 0.85},
        ],
        "case.json",
    )
    assert patches == (
        CirclePatch(1.0, 2.0, 3.0, 0.7),
        PolygonPatch(((0, 0), (1, 0), (0, 1)), 0.0),
        ScalePatch(0.85),
    )
    assert patches_from_spec([], "case.json") == ()


@pytest.mark.parametrize(
    ("entries", "match"),
    [
        ([{"scale": 0.9}, {"circel": [0, 0, 1], "mu": 0.5}], r"update entry 1: needs exactly one"),
        (
            [{"circle": [0, 0], "mu": 0.5}],
            r"update entry 0: 'circle' must be \[x_m, y_m, radius_m\]",
        ),
        ([{"circle": [0, 0, 1], "mu": -0.5}], r"update entry 0: circle mu must be"),
        ([{"circle": [0, 0, -1], "mu": 0.5}], r"update entry 0: circle radius"),
        ([{"circle": [0, 0, 1]}], r"update entry 0: a circle patch needs a 'mu'"),
        ([{"circle": [0, 0, 1], "mu": 0.5, "when": 3}], r"unknown key\(s\) \['when'\]"),
        ([{"scale": -1}], r"update entry 0: scale factor"),
        ([{"scale": 0.9, "mu": 0.5}], r"unknown key\(s\) \['mu'\]"),
        ([{"polygon": [[0, 0], [1]], "mu": 0.5}], r"update entry 0: 'polygon' must be"),
        ([{"polygon": [[0, 0], [1, 1]], "mu": 0.5}], r"update entry 0: polygon vertices"),
        ([{"scale": True}], r"update entry 0: scale factor"),
        (["scale"], r"update entry 0: must be an object"),
        ({"scale": 0.9}, r"must be a list"),
    ],
)
def test_patches_from_spec_errors(entries, match):
    with pytest.raises(InputError, match=match) as err:
        patches_from_spec(entries, "case.json: key 'update'")
    assert str(err.value).startswith("case.json: key 'update'")


# ----------------------------------------------------------------------------- scenarios


def write_scenario(folder: Path, **overrides) -> Path:
    (folder / "track.csv").write_text("# x_m,y_m,w_tr_right_m,w_tr_left_m\n0,0,5,5\n")
    data = {
        "name": "test_case",
        "track": "track.csv",
        "vehicle": "devbot",
        "friction": {"constant": 1.0},
        "update": [{"circle": [0.0, 0.0, 5.0], "mu": 0.7}, {"scale": 0.9}],
    }
    data.update(overrides)
    data = {k: v for k, v in data.items() if v is not None}
    path = folder / "case.json"
    path.write_text(json.dumps(data))
    return path


def test_load_scenario(tmp_path):
    scenario = load_scenario(write_scenario(tmp_path))
    assert scenario.name == "test_case"
    assert scenario.track_path == (tmp_path / "track.csv").resolve()
    assert scenario.vehicle == "devbot"
    assert scenario.friction.constant_mu == 1.0
    assert scenario.update == (CirclePatch(0, 0, 5, 0.7), ScalePatch(0.9))
    assert scenario.source == tmp_path / "case.json"
    np.testing.assert_allclose(scenario.friction_updated.mu([0.0, 10.0], [0.0, 0.0]), [0.63, 0.9])
    minimal = load_scenario(write_scenario(tmp_path, name=None, update=None))
    assert minimal.name == "case" and minimal.update == ()


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"vehicle": None}, r"missing key\(s\) \['vehicle'\]"),
        ({"speed": 3}, r"unknown key\(s\) \['speed'\]"),
        ({"track": "nowhere.csv"}, r"key 'track': 'nowhere.csv' not found"),
        ({"vehicle": 7}, r"key 'vehicle' must be a non-empty string"),
        ({"friction": {"constant": -1}}, r"key 'friction': constant friction mu must be"),
        ({"friction": {"tpamap": "a.csv"}}, r"key 'friction': expected"),
        ({"friction": {"tpamap": "a.csv", "tpadata": "a.json"}}, r"a.csv: file not found"),
        ({"update": [{"scale": 0.9}, {"cirle": 1}]}, r"key 'update': update entry 1"),
        (
            {"update": [{"polygon": [[0, 0], [4, 4], [4, 0], [0, 4]], "mu": 0.5}]},
            r"key 'update': update entry 0: polygon .* crosses the edge",
        ),
    ],
)
def test_bad_scenarios(tmp_path, overrides, match):
    path = write_scenario(tmp_path, **overrides)
    with pytest.raises(InputError, match=match) as err:
        load_scenario(path)
    assert "case.json" in str(err.value) or "a.csv" in str(err.value)


def test_scenario_not_json(tmp_path):
    path = tmp_path / "case.json"
    path.write_text('{"name": "x",\n  "track": }')
    with pytest.raises(InputError, match=r"case.json, line 2 column \d+: invalid JSON"):
        load_scenario(path)
    path.write_text("[1, 2]")
    with pytest.raises(InputError, match="must be a JSON object"):
        load_scenario(path)
    with pytest.raises(InputError, match="scenario file not found"):
        load_scenario(tmp_path / "missing.json")


def test_a_key_given_twice_is_refused_not_overwritten(tmp_path):
    # json.loads keeps the last of two equal keys: the first update (or mu) was dropped
    path = write_scenario(tmp_path)
    text = path.read_text()
    path.write_text(text[:-1] + ', "update": [{"scale": 0.9}]}')
    with pytest.raises(InputError, match=r"case.json: key 'update' appears twice in one object"):
        load_scenario(path)
    path.write_text(text.replace('"mu": 0.7', '"mu": 0.7, "mu": 0.3'))
    with pytest.raises(InputError, match=r"case.json: key 'mu' appears twice"):
        load_scenario(path)
    (tmp_path / "m_tpamap.csv").write_text("# x_m;y_m\n0;0\n0.5;0\n")
    (tmp_path / "m_tpadata.json").write_text('{"0": [1.0], "1": [0.5], "0": [0.2]}')
    with pytest.raises(InputError, match=r"m_tpadata.json: key '0' appears twice"):
        FrictionMap.from_tpa(tmp_path / "m_tpamap.csv", tmp_path / "m_tpadata.json")


# ----------------------------------------------------------------------------- wheel fit


def test_wheel_positions_on_a_straight_track():
    track = straight_track(n_points=3, heading=0.0)
    fmap = FunctionMap(lambda x, y: np.ones_like(x))
    n_lo, n_hi = np.full(3, -1.0), np.full(3, 1.0)
    basis = FrictionBasis("linear", dn_m=0.5)
    fit_wheel_friction(track, VEHICLE, fmap, basis, n_lo_m=n_lo, n_hi_m=n_hi)
    x, y = fmap.queries[0]  # the samples, wheel-major: (N, 4, M)
    assert x.shape == (3, 4, 5)
    n = np.linspace(-1.0, 1.0, 5)
    k = 2
    np.testing.assert_allclose(x[k, WHEELS.index("fl")], 6.0 + 1.5)
    np.testing.assert_allclose(x[k, WHEELS.index("rr")], 6.0 - 1.25)
    np.testing.assert_allclose(y[k, WHEELS.index("fl")], n + 0.8)
    np.testing.assert_allclose(y[k, WHEELS.index("fr")], n - 0.8)
    np.testing.assert_allclose(y[k, WHEELS.index("rl")], n + 0.7)
    np.testing.assert_allclose(y[k, WHEELS.index("rr")], n - 0.7)


def test_wheel_positions_follow_heading_and_normal():
    track = straight_track(n_points=2, heading=math.pi / 2)  # driving along +y, left is -x
    fmap = FunctionMap(lambda x, y: np.ones_like(x))
    fit_wheel_friction(track, VEHICLE, fmap, n_lo_m=np.full(2, 0.5), n_hi_m=np.full(2, 0.5))
    x, y = fmap.queries[0]
    np.testing.assert_allclose(x[1, :, 0], [-1.3, 0.3, -1.2, 0.2], atol=1e-12)
    np.testing.assert_allclose(y[1, :, 0], [4.5, 4.5, 1.75, 1.75], atol=1e-12)


def test_mu_ref_is_the_map_at_n_zero():
    track = straight_track(n_points=4)
    fmap = FunctionMap(lambda x, y: 1.0 + 0.1 * y + 0.01 * x)
    fit = fit_wheel_friction(track, VEHICLE, fmap)
    wheel_x = track.x_m[:, None] + np.array([1.5, 1.5, -1.25, -1.25])
    wheel_y = np.array([0.8, -0.8, 0.7, -0.7])
    np.testing.assert_allclose(fit.mu_ref, 1.0 + 0.1 * wheel_y + 0.01 * wheel_x)
    assert fit.mu_ref.shape == (4, 4)


def test_default_range_is_the_nlp_bounds():
    track = straight_track(n_points=4, half_width=5.0)
    fit = fit_wheel_friction(track, VEHICLE, FrictionMap.constant(1.0))
    np.testing.assert_allclose(fit.n_lo_m, -5.0 + 1.25)
    np.testing.assert_allclose(fit.n_hi_m, 5.0 - 1.25)


def test_linear_map_is_fitted_exactly():
    track = straight_track(n_points=5)
    slopes = np.array([0.02, -0.03, 0.01, 0.0, 0.05])
    fmap = FunctionMap(lambda x, y: 0.9 + slopes[np.floor((x + 1.4) / 3.0).astype(int)] * y)
    # exact up to the tiny ridge of the normal equations
    for basis in (FrictionBasis("linear"), FrictionBasis("linear", dn_m=0.01)):
        fit = fit_wheel_friction(track, VEHICLE, fmap, basis)
        assert fit.coeffs.shape == (5, 4, 2)
        assert np.all(fit.max_error < 1e-10)
        offsets = np.array([0.8, -0.8, 0.7, -0.7])
        np.testing.assert_allclose(
            fit.coeffs[:, :, 1], np.repeat(slopes[:, None], 4, 1), atol=1e-10
        )
        np.testing.assert_allclose(fit.coeffs[:, :, 0], 0.9 + slopes[:, None] * offsets, atol=1e-10)
        n = np.linspace(fit.n_lo_m, fit.n_hi_m, 7).T
        expected = 0.9 + slopes[:, None, None] * (n[:, :, None] + offsets)
        np.testing.assert_allclose(fit.mu(n), expected, atol=1e-10)
    # the Gaussians fit a straight line well, too (within about 1 % of its 0.375 rise)
    gauss = fit_wheel_friction(track, VEHICLE, fmap)
    assert np.all(gauss.max_error < 5e-3)


def test_gaussians_fit_a_smooth_bump_better_than_a_line():
    track = straight_track(n_points=4, half_width=6.0)
    fmap = FunctionMap(lambda x, y: 1.0 - 0.3 * np.exp(-0.5 * ((y - 1.0) / 1.2) ** 2))
    gauss = fit_wheel_friction(track, VEHICLE, fmap)
    linear = fit_wheel_friction(track, VEHICLE, fmap, FrictionBasis("linear"))
    assert np.all(gauss.rms_error < 2e-3)
    assert np.all(gauss.max_error < 1e-2)
    assert np.all(linear.rms_error > 10 * gauss.rms_error)
    # the errors reported are the errors of mu() on the samples
    n = np.linspace(gauss.n_lo_m, gauss.n_hi_m, 301).T
    offsets = np.array([0.8, -0.8, 0.7, -0.7])
    truth = fmap.func(np.zeros_like(n)[:, :, None], n[:, :, None] + offsets)
    assert np.max(np.abs(gauss.mu(n) - truth)) < 1e-2
    assert gauss.centres_m.shape == (4, 11) and gauss.sigma_m.shape == (4,)
    np.testing.assert_allclose(
        gauss.centres_m[:, [0, -1]], np.column_stack([gauss.n_lo_m, gauss.n_hi_m])
    )


def test_fit_on_a_real_grid_map():
    # a 0.5 m tpamap-like grid that is linear in y: samples see the nearest-cell staircase
    xy = grid_points(-5.0, -8.0, 60, 33)
    fmap = FrictionMap.from_points(xy[:, 0], xy[:, 1], 1.0 + 0.02 * xy[:, 1])
    fit = fit_wheel_friction(straight_track(n_points=6), VEHICLE, fmap, FrictionBasis("linear"))
    np.testing.assert_allclose(fit.coeffs[:, :, 1], 0.02, atol=2e-3)
    assert np.all(fit.max_error < 0.006)  # about half a cell times the slope


def test_zero_width_range():
    track = straight_track(n_points=4)
    fmap = FunctionMap(lambda x, y: 0.8 + 0.05 * y + 0.01 * x)
    n_lo = np.array([-2.0, 0.3, 0.3, -1.0])
    n_hi = np.array([2.0, 0.3, 0.3 + 1e-9, 1.0])
    offsets = np.array([0.8, -0.8, 0.7, -0.7])
    wheel_x = track.x_m[:, None] + np.array([1.5, 1.5, -1.25, -1.25])
    for kind in ("gaussian", "linear"):
        fit = fit_wheel_friction(
            track, VEHICLE, fmap, FrictionBasis(kind), n_lo_m=n_lo, n_hi_m=n_hi
        )
        assert np.all(np.isfinite(fit.coeffs))
        expected = 0.8 + 0.05 * (n_lo[:, None] + offsets) + 0.01 * wheel_x
        np.testing.assert_allclose(fit.mu(n_lo)[1:3], expected[1:3], atol=1e-6)
        assert np.all(fit.sigma_m > 0)
    with pytest.raises(InputError, match=r"empty at 1 grid points \(first k=2"):
        fit_wheel_friction(track, VEHICLE, fmap, n_lo_m=n_lo, n_hi_m=n_hi - np.array([0, 0, 1, 0]))
    with pytest.raises(InputError, match="both n_lo_m and n_hi_m"):
        fit_wheel_friction(track, VEHICLE, fmap, n_lo_m=n_lo)


def test_fit_output_is_read_only_and_mu_checks_shape():
    fit = fit_wheel_friction(straight_track(n_points=3), VEHICLE, FrictionMap.constant(0.9))
    with pytest.raises(ValueError, match="read-only"):
        fit.coeffs[0, 0, 0] = 1.0
    np.testing.assert_allclose(fit.mu(np.zeros(3)), 0.9, atol=2e-3)
    with pytest.raises(InputError, match=r"shape \(3,\) or \(3, M\)"):
        fit.mu(np.zeros(4))


def test_fit_raises_when_wheels_leave_the_map():
    xy = grid_points(-5.0, -1.0, 40, 5)
    fmap = FrictionMap.from_points(xy[:, 0], xy[:, 1], np.ones(len(xy)))
    with pytest.raises(InputError, match="outside the map"):
        fit_wheel_friction(straight_track(n_points=4), VEHICLE, fmap)


def test_basis_validation():
    assert FrictionBasis().n_coeffs == 11
    assert FrictionBasis("linear").n_coeffs == 2
    assert FrictionBasis(n_gauss=5).n_coeffs == 5
    for kwargs, match in [
        ({"kind": "cubic"}, "kind"),
        ({"n_gauss": 0}, "n_gauss"),
        ({"n_gauss": 2.5}, "n_gauss"),
        ({"sigma_m": 0.0}, "sigma_m"),
        ({"dn_m": -0.1}, "dn_m"),
        ({"sigma_scale": 0}, "sigma_scale"),
    ]:
        with pytest.raises(InputError, match=match):
            FrictionBasis(**kwargs)


def test_fixed_sigma_and_single_gaussian():
    track = straight_track(n_points=3)
    fit = fit_wheel_friction(track, VEHICLE, FrictionMap.constant(1.0), FrictionBasis(sigma_m=2.0))
    np.testing.assert_allclose(fit.sigma_m, 2.0)
    one = fit_wheel_friction(track, VEHICLE, FrictionMap.constant(1.0), FrictionBasis(n_gauss=1))
    np.testing.assert_allclose(one.centres_m[:, 0], 0.0)
    assert one.coeffs.shape == (3, 4, 1)


# ----------------------------------------------------------------------------- shared data


BERLIN_DATA = ("berlin_2018", "berlin_2018_varmue09-11", "berlin_2018_varmue08-12")


@needs_shared
def test_berlin_tpamap_loads(shared_data):
    maps = shared_data / "frictionmaps"
    tpamap = maps / "berlin_2018_tpamap.csv"
    expected_range = {
        BERLIN_DATA[0]: (1.0, 1.0),
        BERLIN_DATA[1]: (0.89, 1.09),
        BERLIN_DATA[2]: (0.81, 1.19),
    }
    xy = np.loadtxt(tpamap, delimiter=";", comments="#")
    for name in BERLIN_DATA:
        fmap = FrictionMap.from_tpa(tpamap, maps / f"{name}_tpadata.json")
        values = fmap.mu(xy[:, 0], xy[:, 1])
        assert (values.min(), values.max()) == pytest.approx(expected_range[name])


@needs_shared
def test_shared_scenarios_load(shared_data):
    paths = sorted((shared_data / "scenarios").glob("*.json"))
    assert [p.stem for p in paths] == ["berlin_oil_spot", "berlin_rain_onset", "berlin_wet_apex"]
    scenarios = {p.stem: load_scenario(p) for p in paths}
    for scenario in scenarios.values():
        assert scenario.track_path.name == "berlin_2018.csv" and scenario.vehicle == "devbot"
    oil = scenarios["berlin_oil_spot"]
    assert oil.update == (CirclePatch(133.6, -13.1, 6.0, 0.1),)
    assert float(oil.friction_updated.mu(133.6, -13.1)) == pytest.approx(0.1)
    assert scenarios["berlin_rain_onset"].update == (ScalePatch(0.85),)
    wet = scenarios["berlin_wet_apex"]
    assert wet.friction.constant_mu == 1.0
    assert float(wet.friction_updated.mu(532.3, 264.7)) == 0.7


@needs_shared
def test_berlin_fit_covers_the_drivable_width(shared_data):
    track_module = pytest.importorskip("seqlap.track")
    vehicle_module = pytest.importorskip("seqlap.vehicle")
    track = track_module.Track.from_csv(shared_data / "tracks" / "berlin_2018.csv", ds_m=3.0)
    vehicle = vehicle_module.load_vehicle("devbot")
    maps = shared_data / "frictionmaps"
    fmap = FrictionMap.from_tpa(
        maps / "berlin_2018_tpamap.csv", maps / "berlin_2018_varmue09-11_tpadata.json"
    )
    # every point across the whole drivable width (boundary to boundary) is on the map
    n = np.linspace(-track.width_right_m, track.width_left_m, 60).T
    x = track.x_m[:, None] + n * track.normal_left[:, None, 0]
    y = track.y_m[:, None] + n * track.normal_left[:, None, 1]
    assert np.all(np.isfinite(fmap.mu(x, y)))
    gauss = fit_wheel_friction(track, vehicle, fmap)
    linear = fit_wheel_friction(track, vehicle, fmap, FrictionBasis("linear"))
    assert gauss.coeffs.shape == (track.x_m.size, 4, 11)
    assert np.all(gauss.rms_error < linear.rms_error)
    assert np.all(gauss.rms_error < 3e-3)
    assert np.all((gauss.mu_ref >= 0.89) & (gauss.mu_ref <= 1.09))


def test_eroded_fit_keeps_grip_off_the_edge_of_a_patch() -> None:
    from seqlap.friction import CirclePatch, FrictionBasis, FrictionMap, fit_wheel_friction
    from seqlap.vehicle import load_vehicle

    track = Track.example(ds_m=3.0)
    veh = load_vehicle("devbot")
    k = track.n_points // 2
    spot = CirclePatch(float(track.x_m[k]), float(track.y_m[k]), 3.0, 0.1)
    fmap = FrictionMap.constant(1.0).patched((spot,))
    n_lo, n_hi = track.lateral_bounds(veh.half_width_m)

    def fitted(erode_m: float) -> np.ndarray:
        fit = fit_wheel_friction(
            track, veh, fmap, FrictionBasis(erode_m=erode_m), n_lo_m=n_lo, n_hi_m=n_hi
        )
        grid = np.linspace(n_lo[k], n_hi[k], 81)
        return np.array([fit.mu(np.full(track.n_points, v))[k] for v in grid])  # (81, 4)

    plain, eroded = fitted(0.0), fitted(1.0)
    assert np.mean(eroded) < np.mean(plain) - 0.01  # erosion only takes grip away
    low_plain, low_eroded = plain < 0.55, eroded < 0.55
    assert low_plain.any()
    assert np.all(low_eroded[low_plain])  # where the plain fit is low, so is the eroded
    assert low_eroded.sum() > low_plain.sum()  # and the low region is wider
    with pytest.raises(InputError, match="erode_m"):
        FrictionBasis(erode_m=-1.0)


def test_a_fitter_refits_new_maps_as_a_fresh_fit_does():
    """The fitter keeps the map-independent part: refits of other maps (a patched one
    among them) equal fresh fits, and the first map's fit is not changed by them."""
    track = straight_track(n_points=5, half_width=6.0)
    base = FunctionMap(lambda x, y: 1.0 - 0.3 * np.exp(-0.5 * ((y - 1.0) / 1.2) ** 2))
    other = FunctionMap(lambda x, y: 0.8 + 0.02 * y)
    patched = FrictionMap.constant(1.0).patched((CirclePatch(3.0, 0.0, 2.0, 0.4),))
    for basis in (FrictionBasis(), FrictionBasis("linear", erode_m=0.3)):
        fitter = WheelFrictionFitter(track, VEHICLE, basis)
        first = fitter.fit(base)
        first_coeffs = first.coeffs.copy()
        for fmap in (other, patched, base):
            again, fresh = fitter.fit(fmap), fit_wheel_friction(track, VEHICLE, fmap, basis)
            np.testing.assert_array_equal(again.coeffs, fresh.coeffs)
            np.testing.assert_array_equal(again.mu_ref, fresh.mu_ref)
            np.testing.assert_array_equal(again.max_error, fresh.max_error)
        np.testing.assert_array_equal(first.coeffs, first_coeffs)
        assert not np.array_equal(fitter.fit(other).coeffs, first.coeffs)


def test_a_fitter_refits_only_what_new_patches_change():
    """A map that extends the last one with patches is refitted from the kept samples:
    the same result as a fresh fit, to the bit, for every kind of patch and basis; a
    map that does not extend it (another base, or patches not on top) is fitted in
    full."""
    track = straight_track(n_points=40, half_width=6.0)
    x_mid = float(track.x_m[20])
    base = FrictionMap.from_points(
        np.repeat(np.linspace(-5.0, 125.0, 27), 9),
        np.tile(np.linspace(-10.0, 10.0, 9), 27),
        0.7 + 0.3 * np.random.default_rng(3).random(243),
    )
    circle = CirclePatch(x_mid, 1.0, 2.5, 0.4)
    polygon = PolygonPatch(((x_mid + 5, -3.0), (x_mid + 9, -3.0), (x_mid + 7, 2.0)), 0.2)
    far = CirclePatch(x_mid, 500.0, 3.0, 0.1)  # reaches no wheel: nothing to refit
    sequence = [
        base,
        base.patched((circle,)),
        base.patched((circle, polygon)),
        base.patched((circle, polygon, far)),
        base.patched((circle, polygon, far, ScalePatch(0.85))),
        base.patched((polygon,)),  # not on top of the last: fitted in full
        FrictionMap.constant(0.9).patched((circle,)),  # another base
        FrictionMap.constant(0.9).patched((circle, circle)),
    ]
    for basis in (FrictionBasis(), FrictionBasis("linear"), FrictionBasis(erode_m=0.4)):
        fitter = WheelFrictionFitter(track, VEHICLE, basis)
        for fmap in sequence:
            again, fresh = fitter.fit(fmap), fit_wheel_friction(track, VEHICLE, fmap, basis)
            for name in ("coeffs", "mu_ref", "rms_error", "max_error"):
                np.testing.assert_array_equal(getattr(again, name), getattr(fresh, name))
    # the circle's refit touched only the grid points whose wheels it covers
    fitter = WheelFrictionFitter(track, VEHICLE, FrictionBasis())
    plain, patched = fitter.fit(base), fitter.fit(base.patched((circle,)))
    moved = np.any(plain.coeffs != patched.coeffs, axis=(1, 2))
    assert 0 < moved.sum() < 10 and moved[20]


@needs_shared
def test_the_benchmark_scenarios_outside_shared_load_and_change_friction() -> None:
    """``benchmarks/scenarios/*.json`` (``benchmarks/other_scenarios.py``) stay valid:
    each names a shared track and an update that changes the map somewhere on it."""
    folder = Path(__file__).resolve().parents[1] / "benchmarks" / "scenarios"
    paths = sorted(folder.glob("*.json"))
    assert len(paths) >= 10
    for path in paths:
        sc = load_scenario(path)
        track = Track.from_csv(sc.track_path, ds_m=3.0)
        x, y = np.asarray(track.x_m), np.asarray(track.y_m)
        after = sc.friction.patched(tuple(sc.update))
        assert np.any(after.mu(x, y) != sc.friction.mu(x, y)), path.name


# ------------------------------------------------- input sweep: mu range, scenario keys


@pytest.mark.parametrize(
    "make",
    [
        lambda: FrictionMap.constant(50.0),
        lambda: CirclePatch(0.0, 0.0, 5.0, 70.0),
        lambda: PolygonPatch(((0.0, 0.0), (1.0, 0.0), (0.0, 1.0)), 3.5),
        lambda: patches_from_spec([{"circle": [0, 0, 5], "mu": 95}], "scenario.json"),
    ],
)
def test_mu_above_mu_max_is_refused(make) -> None:
    # 70 or 95 is a percentage, not a friction coefficient: it used to plan (or not
    # converge in IPOPT's 3000 iterations) without a word
    with pytest.raises(InputError, match=r"above 3 is no tyre-road friction coefficient"):
        make()
    assert FrictionMap.constant(MU_MAX).constant_mu == MU_MAX  # the bound itself is allowed


def test_mu_above_mu_max_in_files_names_the_row(tmp_path) -> None:
    xy = grid_points(0.0, 0.0, 3, 3)
    mu = np.full(len(xy), 0.9)
    mu[4] = 95.0
    with pytest.raises(InputError, match=r"t_tpadata\.json: key '4': mu = 95\.0 is above 3"):
        FrictionMap.from_tpa(*write_tpa(tmp_path, xy, mu))
    csv = tmp_path / "map.csv"
    rows = [f"{x},{y},{m}" for (x, y), m in zip(xy, mu, strict=True)]
    csv.write_text("# x_m,y_m,mu\n" + "\n".join(rows) + "\n")
    with pytest.raises(InputError, match=r"map\.csv: data row 4 \(0-based\) has mu = 95"):
        FrictionMap.from_csv(csv)


def test_a_scale_past_mu_max_is_refused_by_the_fit() -> None:
    track = straight_track()
    vehicle = load_vehicle("devbot")
    base = FrictionMap.constant(1.0)
    fit_wheel_friction(track, vehicle, base.patched([ScalePatch(2.0)]))  # mu 2: fine
    with pytest.raises(InputError, match=r"mu = 50 at x=.* is above 3.*scale factor"):
        fit_wheel_friction(track, vehicle, base.patched([ScalePatch(50.0)]))


def test_a_negative_number_for_friction_says_so_not_file_not_found() -> None:
    # the constant's own error used to be swallowed: "-0.8: file not found"
    with pytest.raises(InputError, match=r"constant friction mu must be .* >= 0, got -0\.8"):
        load_friction_files(["-0.8"])
    assert load_friction_files(["0.8"]).constant_mu == pytest.approx(0.8)


def _scenario(folder: Path, **changes) -> Path:
    (folder / "track.csv").write_text("# x_m,y_m,w_tr_right_m,w_tr_left_m\n0,0,5,5\n")
    data = {"track": "track.csv", "vehicle": "devbot", "friction": {"constant": 1.0}}
    data.update(changes)
    path = folder / "case.json"
    path.write_text(json.dumps(data))
    return path


def test_scenario_vehicle_is_checked_with_the_file_and_key(tmp_path) -> None:
    with pytest.raises(InputError, match=r"case\.json: key 'vehicle': unknown vehicle preset "
                       r"'devbt' \(did you mean 'devbot'\?\)"):  # fmt: skip
        load_scenario(_scenario(tmp_path, vehicle="devbt"))
    with pytest.raises(InputError, match=r"key 'vehicle': 'cars/mine\.toml' not found"):
        load_scenario(_scenario(tmp_path, vehicle="cars/mine.toml"))


def test_scenario_vehicle_file_is_relative_to_the_scenario(tmp_path, monkeypatch) -> None:
    (tmp_path / "cars").mkdir()
    (tmp_path / "cars" / "mine.toml").write_text(vehicle_to_toml(load_vehicle("devbot")))
    path = _scenario(tmp_path, vehicle="cars/mine.toml")
    monkeypatch.chdir(tmp_path / "cars")  # not where the scenario is
    scenario = load_scenario(path)
    assert Path(scenario.vehicle) == (tmp_path / "cars" / "mine.toml").resolve()
    assert load_vehicle(scenario.vehicle).mass_kg == 1200.0


def test_scenario_friction_files_missing_names_the_key(tmp_path) -> None:
    spec = {"tpamap": "no_tpamap.csv", "tpadata": "no_tpadata.json"}
    with pytest.raises(InputError, match=r"case\.json: key 'friction': .*no_tpamap\.csv"):
        load_scenario(_scenario(tmp_path, friction=spec))
