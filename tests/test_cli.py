"""CLI and the results contract (history.csv, summary.json, fields.pvd, plots, case.toml)."""

import json
import subprocess
import sys
import tomllib

import meshio
import numpy as np
import pytest

from test_case_files import small_case


def _write_toml(path, data):
    def value(v):
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {value(x)}" for k, x in v.items()) + "}"
        return repr(v)
    lines = []
    for k, v in data.items():
        if not isinstance(v, (dict, list)) or (isinstance(v, list) and v and not isinstance(v[0], dict)):
            lines.append(f"{k} = {value(v)}")
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            for kk, vv in v.items():
                lines.append(f"{kk} = {value(vv)}")
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                lines.append(f"[[{k}]]")
                for kk, vv in item.items():
                    lines.append(f"{kk} = {value(vv)}")
    path.write_text("\n".join(lines) + "\n")
    assert tomllib.loads(path.read_text()) == data


def sphshell(*args):
    return subprocess.run([sys.executable, "-m", "sphshell.cli", *args], capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    _write_toml(d / "plate.toml", small_case())
    r = sphshell("run", str(d / "plate.toml"), "--out", str(d / "out"), "--quiet")
    assert r.returncode == 0, r.stderr
    return d / "out"


def test_results_contract(run_dir):
    header = (run_dir / "history.csv").read_text().splitlines()[0].split(",")
    assert header[0] == "time"
    assert header[1:5] == ["tip_w", "root_reaction_x", "root_reaction_y", "root_reaction_z"]
    assert "corner_rotation" in header and "energy_internal" in header
    data = np.loadtxt(run_dir / "history.csv", delimiter=",", skiprows=1)
    assert data.shape[1] == len(header) and data.shape[0] >= 10
    s = json.loads((run_dir / "summary.json").read_text())
    for key in ("case", "sphshell_version", "particles", "steps", "dt", "wall_time_s",
                "energies", "energy_balance_error", "history", "status"):
        assert key in s
    assert s["status"] == "completed" and s["particles"] == 44
    assert s["history"]["tip_w"]["max"] == pytest.approx(data[:, 1].max())
    pvd = (run_dir / "fields.pvd").read_text()
    files = [line.split('file="')[1].split('"')[0] for line in pvd.splitlines() if "file=" in line]
    assert len(files) >= 2
    mesh = meshio.read(run_dir / files[-1])
    assert len(mesh.points) == 44 and "quad" in mesh.cells_dict
    for name in ("displacement", "rotation", "normal", "N", "M", "T", "von_mises_top",
                 "von_mises_bottom"):
        assert name in mesh.point_data
    assert np.allclose(mesh.point_data["displacement"][:, 2].max(), data[-1, 1], rtol=0.5)
    assert (run_dir / "plots" / "root_reaction_z_vs_tip_w.png").exists()
    assert (run_dir / "plots" / "energies.png").exists()
    assert (run_dir / "case.toml").exists()


def test_plot_command_redraws(run_dir):
    (run_dir / "plots" / "energies.png").unlink()
    r = sphshell("plot", str(run_dir))
    assert r.returncode == 0 and (run_dir / "plots" / "energies.png").exists()


def test_check_prints_the_model_summary(tmp_path):
    _write_toml(tmp_path / "plate.toml", small_case())
    r = sphshell("check", str(tmp_path / "plate.toml"))
    assert r.returncode == 0
    assert "particles            44" in r.stdout and "time step" in r.stdout


def test_bad_case_exits_2_with_one_line_and_writes_nothing(tmp_path):
    data = small_case()
    data["supports"][0]["set"] = "nowhere"
    _write_toml(tmp_path / "bad.toml", data)
    out = tmp_path / "out"
    r = sphshell("run", str(tmp_path / "bad.toml"), "--out", str(out))
    assert r.returncode == 2
    assert "supports[0].set" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not out.exists()
    (tmp_path / "broken.toml").write_text("this is = = not toml")
    r = sphshell("check", str(tmp_path / "broken.toml"))
    assert r.returncode == 2 and "not valid TOML" in r.stderr and "Traceback" not in r.stderr
    r = sphshell("check", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and "cannot read" in r.stderr


def test_version():
    r = sphshell("--version")
    assert r.returncode == 0 and r.stdout.startswith("sphshell ")


def test_hourglass_share_and_its_warning():
    """The summary reports the hourglass control's share of the stored energy and warns above
    10 % (the counterpart of Abaqus's artificial-to-internal energy check)."""
    from types import SimpleNamespace

    from sphshell.runner import format_summary, hourglass_share
    assert hourglass_share(SimpleNamespace(internal=9.0, hourglass=1.0)) == 0.1
    assert hourglass_share(SimpleNamespace(internal=0.0, hourglass=0.0)) is None
    base = {"case": "c", "analysis": "static", "status": "completed", "increments": 3,
            "lpf_reached": 1.0, "wall_time_s": 1.0}
    quiet = format_summary({**base, "hourglass_share": 0.08})
    assert "hourglass energy: 8.0 % of the stored energy" in quiet and "warning" not in quiet
    assert "warning: the hourglass control" in format_summary({**base, "hourglass_share": 0.2})


def test_field_writer_writes_off_the_solver_thread_in_order_and_raises_its_errors(tmp_path,
                                                                               monkeypatch):
    """The writer thread writes the files handed over, in order; the .pvd lists them all once
    it is closed; a failed write is raised by the next call, not lost in the thread."""
    from sphshell.build import build_case
    from sphshell.case import load_case
    from sphshell.explicit import ExplicitSolver
    from sphshell.results import FieldWriter
    path = tmp_path / "plate.toml"
    _write_toml(path, small_case())
    built = build_case(load_case(path), path)
    solver = ExplicitSolver(built.model, built.conditions, built.settings)
    fw = FieldWriter(tmp_path / "out", built.model)
    for k in range(3):
        solver.state.t = 0.1 * k
        fw.write(solver)
    fw.close()
    out = tmp_path / "out"
    pvd = (out / "fields.pvd").read_text()
    names = [line.split('file="')[1].split('"')[0] for line in pvd.splitlines() if "file=" in line]
    assert names == [f"fields/step_{k:05d}.vtu" for k in range(3)] == [e[1] for e in fw.entries]
    assert all((out / n).exists() for n in names)
    assert not list((out / "fields").glob("*.tmp.vtu"))

    import meshio
    monkeypatch.setattr(meshio, "write", lambda *a, **k: (_ for _ in ()).throw(OSError("full")))
    fw.write(solver)
    with pytest.raises(OSError, match="full"):
        fw.wait()
    fw.close()  # the error is raised once
