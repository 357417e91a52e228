"""Case files: examples validate, bad input gives one-line errors with the key path."""

import copy
from pathlib import Path

import numpy as np
import pytest

from sphshell.build import build_case
from sphshell.case import CaseError, case_json_schema, load_case, validate_case

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").rglob("*.toml"))

SMALL = {
    "name": "small_plate",
    "geometry": {"type": "plate", "length": 20.0, "width": 6.0, "nx": 11, "ny": 4},
    "section": {"thickness": 1.0},
    "material": {"E": 210000.0, "nu": 0.3, "rho": 7.85e-9},
    "sets": {"root": {"type": "edge", "name": "x0"}, "tip": {"type": "edge", "name": "x1"},
             "corner": {"type": "nearest", "point": [20.0, 6.0, 0.0]}},
    "amplitudes": {"load": {"type": "smooth_step", "duration": 2e-5}},
    "supports": [{"set": "root", "dofs": ["clamped"]}],
    "loads": [{"set": "tip", "force": [0.0, 0.0, 1.0], "amplitude": "load"}],
    "solver": {"duration": 4e-5},
    "output": {"history_interval": 4e-6, "field_interval": 2e-5,
               "history": [{"name": "tip_w", "type": "displacement", "set": "tip",
                            "component": "z"},
                           {"name": "root_reaction", "type": "reaction", "set": "root"},
                           {"name": "corner_rotation", "type": "rotation", "set": "corner",
                            "component": "magnitude"}],
               "plots": [{"x": "tip_w", "y": "root_reaction_z"}]},
}


def small_case():
    return copy.deepcopy(SMALL)


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_every_example_validates_and_builds(path):
    case = load_case(path)
    built = build_case(case, path)
    assert built.model.n > 0 and built.conditions


def test_json_schema_is_exported():
    import json
    schema = json.loads(case_json_schema())
    assert "geometry" in schema["properties"] and "geometry" in schema["required"]
    assert "solver" in schema["properties"] and "static" in schema["properties"]


def _error(data):
    with pytest.raises(CaseError) as exc:
        case = validate_case(data, "bad.toml")
        build_case(case, Path("bad.toml"))
    return str(exc.value)


@pytest.mark.parametrize("mutate, key", [
    (lambda d: d["material"].update(E=-1.0), "material.E"),
    (lambda d: d["material"].update(nu=0.6), "material.nu"),
    (lambda d: d["section"].update(thickness=0.0), "section.thickness"),
    (lambda d: d["geometry"].update(nx=1), "geometry.nx"),
    (lambda d: d["supports"].append({"set": "nowhere", "dofs": ["clamped"]}), "supports[1].set"),
    (lambda d: d["supports"].append({"set": "tip", "dofs": ["uq"]}), "supports[1].dofs[0]"),
    (lambda d: d["loads"][0].update(amplitude="missing"), "loads[0].amplitude"),
    (lambda d: d["solver"].pop("duration"), "solver.duration"),
    (lambda d: d.update(colour="red"), "colour"),
    (lambda d: d["sets"].update(empty={"type": "box", "min": [50, 50, 50], "max": [60, 60, 60]}),
     "sets.empty"),
    (lambda d: d["sets"].update(u={"type": "union", "of": ["root", "ghost"]}), "sets.u.of"),
    (lambda d: d["output"]["plots"].append({"x": "tip_w", "y": "nothing"}), "output.plots[1].y"),
    (lambda d: d.update(displacements=[{"set": "root", "ux": 1.0}]), "displacements[0].ux"),
    (lambda d: d.update(imperfections=[{"type": "analytic", "expression": "open('x')"}]),
     "imperfections[0].expression"),
    (lambda d: d.update(imperfections=[{"type": "analytic", "expression": "q * 2"}]),
     "imperfections[0].expression"),
    (lambda d: d["geometry"].update(type="torus"), "geometry"),
])
def test_bad_input_names_the_key(mutate, key):
    data = small_case()
    mutate(data)
    msg = _error(data)
    assert msg.startswith("bad.toml: ")
    assert f" {key}:" in msg or msg.startswith(f"bad.toml: {key}")
    assert "\n" not in msg


def test_a_plot_may_draw_the_time_column():
    """time (a static analysis's lambda) is the history's first column: a plot may use it."""
    data = small_case()
    data["output"]["plots"].append({"x": "tip_w", "y": "time"})
    validate_case(data, "ok.toml")


def test_set_selection(tmp_path):
    data = small_case()
    data["sets"].update({
        "band": {"type": "box", "min": [4.0, -1.0, -1.0], "max": [6.0, 10.0, 1.0]},
        "both": {"type": "union", "of": ["root", "tip"]},
        "root_corner": {"type": "intersection", "of": ["root", "corner_line"]},
        "corner_line": {"type": "edge", "name": "y1"},
        "ring": {"type": "cylinder_band", "coordinate": "r", "min": 0.0, "max": 2.1},
    })
    built = build_case(validate_case(data, "t.toml"), tmp_path / "t.toml")
    X = built.model.positions
    s = built.sets
    assert sorted(set(X[s["band"], 0])) == [4.0, 6.0] and len(s["band"]) == 8
    assert len(s["both"]) == 8
    assert len(s["root_corner"]) == 1 and np.allclose(X[s["root_corner"][0]], [0, 6, 0])
    assert np.allclose(X[s["corner"][0]], [20, 6, 0])
    assert np.all(np.hypot(X[s["ring"], 0], X[s["ring"], 1]) <= 2.1 + 1e-9)


def test_imperfection_perturbs_the_geometry(tmp_path):
    data = small_case()
    data["imperfections"] = [{"type": "analytic", "expression": "0.01 * sin(pi * x / 20)",
                              "direction": "normal"}]
    built = build_case(validate_case(data, "t.toml"), tmp_path / "t.toml")
    X = built.model.positions
    assert np.allclose(X[:, 2], 0.01 * np.sin(np.pi * X[:, 0] / 20))
    assert np.all(np.linalg.norm(built.model.normals, axis=1) == pytest.approx(1.0))


MALFORMED = [
    ({"material": {"E": 0.0, "nu": 0.3, "rho": 1e-9}}, "material.E"),
    ({"material": {"E": 1.0, "nu": -1.0, "rho": 1e-9}}, "material.nu"),
    ({"material": {"E": 1.0, "nu": 0.3, "rho": -1e-9}}, "material.rho"),
    ({"material": {"E": 1.0, "nu": 0.3}}, "material.rho"),
    ({"section": {"thickness": -2.0}}, "section.thickness"),
    ({"section": {}}, "section.thickness"),
    ({"geometry": {"type": "plate", "length": 0.0, "width": 6.0, "nx": 11, "ny": 4}},
     "geometry.length"),
    ({"geometry": {"type": "plate", "length": 20.0, "width": 6.0, "nx": 11}}, "geometry.ny"),
    ({"geometry": {"type": "annulus", "r_inner": 5.0, "r_outer": 2.0, "n_radial": 4,
                   "n_circ": 12}}, "geometry"),
    ({"geometry": {"type": "mesh", "file": "does_not_exist.inp"}}, "geometry.file"),
    ({"solver": {"duration": -1.0}}, "solver.duration"),
    ({"solver": {"duration": 1e-4, "viscosity": -1.0}}, "solver.viscosity"),
    ({"solver": {"duration": 1e-4, "rotary_inertia_scaling": "sometimes"}},
     "solver.rotary_inertia_scaling"),
    ({"solver": {"duration": 1e-4, "dt": 1e-6}}, "solver.dt"),
    ({"supports": [{"set": "root"}]}, "supports[0].dofs"),
    ({"supports": [{"set": "root", "dofs": []}]}, "supports[0].dofs"),
    ({"loads": [{"set": "tip", "force": [1.0, 2.0]}]}, "loads[0].force"),
    ({"loads": [{"set": "nowhere", "force": [1.0, 2.0, 3.0]}]}, "loads[0].set"),
    ({"displacements": [{"set": "tip"}]}, "displacements"),
    ({"amplitudes": {"load": {"type": "ramp"}}}, "amplitudes.load"),
    ({"amplitudes": {"load": {"type": "tabular", "times": [0.0, 0.0], "values": [0.0, 1.0]}}},
     "amplitudes.load"),
    ({"sets": {"root": {"type": "edge", "name": "x7"}}}, "sets.root.name"),
    ({"sets": {"root": {"type": "box", "min": [0, 0], "max": [1, 1, 1]}}}, "sets.root.min"),
    ({"sets": {"root": {"type": "sphere_band", "coordinate": "w", "min": 0, "max": 1}}},
     "sets.root.coordinate"),
    ({"output": {"history_interval": 1.0}}, "output.history_interval"),
    ({"output": {"history": [{"name": "a b", "type": "energy"}]}}, "output.history[0].name"),
    ({"output": {"history": [{"name": "w", "type": "displacement"}]}}, "output.history[0]"),
    ({"output": {"history": [{"name": "w", "type": "energy"}, {"name": "w", "type": "energy"}]}},
     "output.history"),
    ({"output": {"history": [{"name": "w", "type": "displacement", "set": "tip",
                              "mode": "particle", "particle": 99}]}},
     "output.history[0].particle"),
    ({"output": {"history": [{"name": "w", "type": "reaction", "set": "root"}],
                 "limit_load": {"load": "w", "displacement": "w_x"}}}, "output.limit_load.load"),
    ({"imperfections": [{"type": "file", "file": "nope.csv"}]}, "imperfections[0].file"),
    ({"imperfections": [{"type": "analytic"}]}, "imperfections[0]"),
    ({"analysis": "implicit"}, "analysis"),
]


@pytest.mark.parametrize("patch, key", MALFORMED, ids=[k for _, k in MALFORMED])
def test_malformed_case_file_exit_code_key_and_no_traceback(tmp_path, capsys, patch, key):
    from sphshell.cli import main
    from test_cli import _write_toml
    data = small_case()
    data.update(patch)
    _write_toml(tmp_path / "bad.toml", data)
    code = main(["run", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert f"bad.toml: {key}" in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_coincident_particles_are_an_error(tmp_path):
    data = small_case()
    data["geometry"] = {"type": "annulus", "r_inner": 5.0, "r_outer": 10.0, "n_radial": 4,
                        "n_circ": 24, "slit": True}
    data["sets"] = {"root": {"type": "edge", "name": "inner"},
                    "tip": {"type": "edge", "name": "outer"},
                    "corner": {"type": "nearest", "point": [10.0, 0.0, 0.0]}}
    with pytest.raises(CaseError, match="coincide"):
        build_case(validate_case(data, "t.toml"), tmp_path / "t.toml")


def test_warnings_for_a_large_safety_factor_and_a_thick_shell(tmp_path):
    data = small_case()
    data["solver"]["safety_factor"] = 1.5
    data["section"]["thickness"] = 20.0
    built = build_case(validate_case(data, "t.toml"), tmp_path / "t.toml")
    text = " ".join(built.warnings)
    assert "safety_factor" in text and "thickness" in text


def test_warning_for_a_thin_shell_with_first_order_gradients(tmp_path):
    data = small_case()
    spacing = float(np.median(build_case(validate_case(data, "t.toml"),
                                         tmp_path / "t.toml").model.spacing))
    data["section"]["thickness"] = spacing / 3.0
    built = build_case(validate_case(data, "t.toml"), tmp_path / "t.toml")
    assert any("gradient_order = 2" in w for w in built.warnings)
    data["discretisation"] = {"gradient_order": 2}
    built = build_case(validate_case(data, "t.toml"), tmp_path / "t.toml")
    assert not any("gradient_order = 2" in w for w in built.warnings)
    data["discretisation"] = {"gradient_order": 2, "hourglass_normal": "membrane"}
    built = build_case(validate_case(data, "t.toml"), tmp_path / "t.toml")
    assert built.model.hourglass_normal == "membrane"
    assert any('hourglass_normal = "membrane"' in w for w in built.warnings)
