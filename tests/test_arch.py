"""The paper's semicircular arch (Lin et al. 2013, Sec. 5.2): case files and a short coarse run.

Reference: the project's elastica of the clamped semicircular arch with extension and shear
(sphshell.verification.semicircular_arch_limit_load, EI, EA, kGA of the 20 x 5 mm section):
45 298.5 N at a crown displacement of 47.99 mm. The measured values of the full cases are in
examples/semicircular_arch/README.md.
"""

import re
from pathlib import Path

import numpy as np
import pytest

from sphshell.build import build_case
from sphshell.case import load_case
from sphshell.verification import semicircular_arch_limit_load

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
CASE = EXAMPLES / "semicircular_arch.toml"
VARIANTS = sorted((EXAMPLES / "semicircular_arch").glob("*.toml"))
E, NU, R, H, B = 210000.0, 0.3, 100.0, 5.0, 20.0


def elastica(b=B):
    G = E / (2 * (1 + NU))
    return semicircular_arch_limit_load(R, E * b * H ** 3 / 12, E * b * H, 5 / 6 * G * b * H)


def test_elastica_reference():
    P, d = elastica()
    assert P == pytest.approx(45298.5, rel=1e-5)
    assert d == pytest.approx(47.99, abs=0.01)


def test_case_parses_and_builds():
    built = build_case(load_case(CASE), CASE)
    m = built.model
    assert m.n == 5 * 47
    X = m.positions
    for name in ("end0", "end1", "crown"):
        assert len(built.sets[name]) == 5
    assert np.allclose(X[built.sets["end0"], 0], -R) and np.allclose(X[built.sets["end1"], 0], R)
    assert np.allclose(X[built.sets["crown"]][:, [0, 2]], [0.0, R], atol=1e-9)
    assert np.ptp(X[:, 1]) == pytest.approx(B)
    assert np.allclose(np.hypot(X[:, 0], X[:, 2]), R)
    assert np.allclose(m.thickness, H)
    c = built.case
    assert (c.material.E, c.material.nu, c.material.rho) == (210000.0, 0.3, 7.85e-9)
    assert [s.dofs for s in c.supports] == [["clamped"], ["clamped"]]
    (disp,) = c.displacements  # only uz is prescribed at the crown
    assert disp.set == "crown" and disp.uz == -110.0
    assert disp.ux is None and disp.uy is None and disp.rotation is None
    amp = c.amplitudes[disp.amplitude]
    assert amp.type == "smooth_step" and amp.duration == pytest.approx(0.003)
    assert c.solver.duration == pytest.approx(0.003)
    hist = {h.name: h for h in c.output.history}
    assert hist["crown_displacement"].scale == -1.0 and hist["crown_load"].type == "reaction"
    assert c.output.limit_load.load == "crown_load"
    assert c.output.limit_load.displacement == "crown_displacement"


@pytest.mark.parametrize("path", VARIANTS, ids=[p.stem for p in VARIANTS])
def test_variant_case_files_build(path):
    built = build_case(load_case(path), path)
    size = re.search(r"_(\d+)x(\d+)", path.stem)
    n_width, n_arc = int(size[1]), int(size[2])
    assert built.model.n == n_width * n_arc
    assert len(built.sets["crown"]) == n_width


def test_mesh_file_is_current(tmp_path):
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "make_mesh", EXAMPLES / "semicircular_arch" / "make_mesh.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = mod.make_mesh(tmp_path / "arch.inp")
    assert out.read_text() == (EXAMPLES / "semicircular_arch" / "arch_5x47.inp").read_text()


def test_coarse_arch_limit_load(tmp_path):
    """The paper's 5 x 47 particles, crown pushed 110 mm over 10 ms (a few seconds on one core).

    Measured (h = 1.3 spacing): 43 873 N at 47.6 mm, -3.1 % against the elastica (energy-balance
    error 7e-9 of the external work); the static limit load of the same model is 43 652 N
    (-3.6 %), so the 10 ms loading adds about +0.5 % of inertia. Coarser arcs are worse with
    this smoothing length (5 x 37: -4.2 %, 5 x 31: -5.4 %, 5 x 25: -6.5 %; with h = 1.5 spacing
    5 x 25 gave -3.3 %), because along the arc only one neighbour each side is in the kernel.

    The solver is driven directly, not through runner.run_case: in the first few hundred steps
    of a slow arch run the default normal filter feeds a few N mm into the model while the
    external work is still far smaller, so the runner's divergence check (relative energy
    balance > 5 % after step 100) can stop it depending on where the history samples fall.
    (3 x 25 is not used: there that happens at any sampling.)
    """
    from sphshell.explicit import ExplicitSolver
    from sphshell.results import evaluate_history, history_columns
    from sphshell.runner import history_requests

    text = (EXAMPLES / "semicircular_arch" / "arch_5x47.toml").read_text()
    for old, new in (("duration = 0.003", "duration = 0.01"),
                     ("history_interval = 5e-6", "history_interval = 2e-5")):
        assert old in text
        text = text.replace(old, new)
    case_file = tmp_path / "arch_5x47_10ms.toml"
    case_file.write_text(text)
    built = build_case(load_case(case_file), case_file)
    assert built.model.n == 235
    requests = history_requests(built.case)
    col = {n: k for k, n in enumerate(history_columns(requests))}
    rows = []
    solver = ExplicitSolver(built.model, built.conditions, built.settings)
    solver.run(lambda sv: rows.append(evaluate_history(sv, requests, built.sets)))
    data = np.array(rows)
    assert solver.energies.relative_balance_error < 1e-4
    D, P = data[:, col["crown_displacement"]], data[:, col["crown_load"]]
    assert D[-1] == pytest.approx(110.0)
    i = int(np.argmax(P))
    assert np.min(P[i:]) < 0.9 * P[i]  # a limit point: the load drops afterwards
    P_ref, d_ref = elastica()
    assert P[i] == pytest.approx(P_ref, rel=0.04)
    assert D[i] == pytest.approx(d_ref, rel=0.05)
    assert np.max(np.abs(data[:, col["crown_lateral"]])) < 1e-6  # symmetric path
