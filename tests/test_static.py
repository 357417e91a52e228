"""Static analyses and linear buckling through case files (analysis = "static" | "buckle")."""

import json
from pathlib import Path

import meshio
import numpy as np
import pytest

from sphshell.build import build_case
from sphshell.case import load_case, validate_case
from sphshell.runner import run_analysis
from sphshell.verification import clamped_elastica_load_ratio

ROOT = Path(__file__).resolve().parents[1]
COLUMN = ROOT / "examples" / "euler_column.toml"


def _variant(tmp_path, src, name, header, tail=""):
    """The example with extra top-level keys (and tables at the end), beside the original."""
    text = src.read_text()
    path = src.parent / f".test_{name}.toml"
    path.write_text(header + "\n" + text.replace(f'name = "{load_case(src).name}"',
                                                 f'name = "{name}"') + "\n" + tail + "\n")
    return path


@pytest.fixture(scope="module")
def buckle_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("buckle")
    try:
        path = _variant(out, COLUMN, "column_buckle", 'analysis = "buckle"')
        summary = run_analysis(build_case(load_case(path), path), out, progress=False)
    finally:
        path.unlink()
    return out, summary


def test_analysis_buckle_turns_the_column_into_a_linear_buckling_analysis(buckle_dir):
    out, s = buckle_dir
    f = s["buckling_factors"]
    assert f == sorted(f) and f[0] > 0
    # 50 x 5 particles (with the case's L/1000 imperfection): -1.1 % against 4 pi^2 EI/L^2
    assert s["buckling_loads"][0] == pytest.approx(21589.8, rel=0.02)
    assert s["buckling_load_reference"] == "axial_force"
    mesh = meshio.read(out / "fields" / "mode_01.vtu")
    w = mesh.point_data["displacement"][:, 2]
    assert np.max(np.abs(w)) == pytest.approx(1.0)
    # first mode of the clamped column: one full wave, largest at mid-span
    x = mesh.points[:, 0]
    assert abs(x[np.argmax(np.abs(w))] - 100.0) < 10.0
    assert json.loads((out / "summary.json").read_text())["analysis"] == "buckle"


def test_imperfection_from_a_buckling_mode(buckle_dir, tmp_path):
    out, _ = buckle_dir
    data = {k: v for k, v in __import__("tomllib").loads(COLUMN.read_text()).items()}
    data["imperfections"] = [{"type": "mode", "file": str(out), "mode": 1, "amplitude": 0.3}]
    built = build_case(validate_case(data, tmp_path / "c.toml"), tmp_path / "c.toml")
    assert np.max(np.abs(built.model.positions[:, 2])) == pytest.approx(0.3, rel=1e-6)


def _static_column(tmp_path, name, static_table):
    """The example column run statically with the given [static] table: (summary, end
    shortening, axial force) of the converged increments."""
    try:
        path = _variant(tmp_path, COLUMN, name, 'analysis = "static"', static_table)
        s = run_analysis(build_case(load_case(path), path), tmp_path / "out", progress=False)
    finally:
        path.unlink()
    d = np.loadtxt(tmp_path / "out" / "history.csv", delimiter=",", skiprows=1)
    header = (tmp_path / "out" / "history.csv").read_text().splitlines()[0].split(",")
    return s, d[:, header.index("end_shortening")], d[:, header.index("axial_force")]


def test_static_column_path_against_the_elastica(tmp_path):
    s, D, P = _static_column(tmp_path, "column_static",
                             "[static]\nlpf_max = 0.25\ninitial_increment = 0.002")
    assert s["status"] == "completed" and s["lpf_reached"] == pytest.approx(0.25)
    sel = D > 2.0
    ref = 21589.8 * clamped_elastica_load_ratio(D[sel] / 200.0)
    # 50 x 5 with the case's L/1000 imperfection: -3.6 % at 2 mm (about 1.6 % of it is the
    # imperfection, w0/w), -2.9 % at 15 mm: the discrete model is softer (see the README)
    assert np.max(np.abs(P[sel] / ref - 1)) < 0.04


def test_a_long_first_step_does_not_jump_across_the_knee(tmp_path):
    """The case's default first increment (1.2 mm) is three times the shortening at the knee
    (0.41 mm): it used to converge on the unstable side (68 kN, a negative eigenvalue), record
    a spurious bifurcation and switch back. The step is now cut to the eigenvalue's crossing."""
    s, D, P = _static_column(tmp_path, "column_static_knee", "[static]\nlpf_max = 0.1")
    assert s["status"] == "completed"
    assert np.all(np.diff(D) > 0)  # one path, forward
    assert P.max() < 1.02 * 21589.8  # no state beyond the knee on the unstable side
    assert not any(c["kind"] == "bifurcation" for c in s["critical_points"])


def test_response_step_resolves_an_approaching_extremum():
    from sphshell.static import response_step

    def y(s):  # a peak of 100 at s = 10, curvature -2
        return 100.0 - (s - 10.0) ** 2

    near = [(s, y(s)) for s in (4.0, 6.0, 8.0)]  # the vertex is 2 ahead, one step
    ds = response_step(near, 1e-3, 2.0)
    # |y''| ds^2 / 8 = tol |y|: 2 ds^2 / 8 = 1e-3 * 96
    assert ds == pytest.approx(np.sqrt(8e-3 * 96.0 / 2.0))
    far = [(s, y(s)) for s in (-20.0, -18.0, -16.0)]  # 26 ahead: no restriction yet
    assert response_step(far, 1e-3, 2.0) == np.inf
    past = [(s, y(s)) for s in (11.0, 13.0, 15.0)]  # falling: the peak is behind
    assert response_step(past, 1e-3, 2.0) == np.inf
    straight = [(s, 3.0 * s) for s in (1.0, 2.0, 3.0)]
    assert response_step(straight, 1e-3, 1.0) == np.inf
    assert response_step(near, 0.0, 2.0) == np.inf  # switched off


def test_static_arch_passes_its_limit_point():
    path = ROOT / "examples" / "semicircular_arch_static.toml"
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        s = run_analysis(build_case(load_case(path), path), Path(tmp), progress=False)
        d = np.loadtxt(Path(tmp) / "history.csv", delimiter=",", skiprows=1)
    assert s["status"] == "completed" and s["lpf_reached"] == pytest.approx(1.0)
    lim = s["limit_load"]
    # 5 x 47 particles (h = 1.3 spacing): 43 649 N, -3.6 % against the elastica with extension
    # and shear (45.3 kN); the explicit 10 ms run of the same model gives 43 873 N
    assert lim["value"] == pytest.approx(45298.5, rel=0.045)
    assert 40.0 < lim["displacement"] < 55.0
    assert d[-1, 1] == pytest.approx(110.0, rel=1e-3)  # continued to 110 mm
    # Until session 12 this test also asserted that both neighbours of the largest sample lie
    # within 0.5 % of it, as a check of the step control near an extremum (response_step).
    # Where the samples fall depends on the factorisations' roundoff: on session 12's CPU they
    # were -0.05 / -0.56 % with the control and -0.38 / -0.59 % with it switched off
    # (response_tolerance = 0), so on this model the control does not bind and the check tested
    # the CPU, not the control; test_response_step_resolves_an_approaching_extremum tests it.


def test_under_supported_static_model_names_the_free_dofs(tmp_path, capsys):
    from sphshell.cli import main
    from test_case_files import small_case
    from test_cli import _write_toml
    data = small_case()
    data["analysis"] = "static"
    data["supports"] = [{"set": "root", "dofs": ["uz", "r1", "r2"]}]  # in-plane motion free
    _write_toml(tmp_path / "free.toml", data)
    code = main(["run", str(tmp_path / "free.toml"), "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "supports: under-supported" in err
    assert "ux" in err or "uy" in err
    assert not (tmp_path / "out").exists()


def test_limit_load_interpolates_sparse_static_samples():
    from sphshell.results import limit_load
    D = np.array([0.0, 10.0, 20.0, 30.0, 40.0, 50.0])
    P = 100.0 - (D - 27.0) ** 2 / 10.0  # peak 100 at D = 27, samples at 20 and 30
    plain = limit_load(D, P)
    assert plain["value"] == pytest.approx(P[3]) and plain["displacement"] == 30.0
    fine = limit_load(D, P, interpolate=True)
    assert fine["value"] == pytest.approx(100.0) and fine["displacement"] == pytest.approx(27.0)
    assert fine["index"] == plain["index"]


def test_limit_load_interpolates_a_peak_between_two_near_equal_samples():
    from sphshell.results import limit_load
    D = np.array([0.0, 41.6, 45.2, 49.1, 53.3, 59.2])
    P = 43650.0 - 12.0 * (D - 47.3) ** 2  # the vertex between the samples at 45.2 and 49.1
    r = limit_load(D, P, interpolate=True)
    assert r["value"] == pytest.approx(43650.0) and r["displacement"] == pytest.approx(47.3)


def test_limit_load_interpolation_rejects_a_kinked_unevenly_sampled_peak():
    from sphshell.results import limit_load
    D = np.array([0.0, 10.0, 20.0, 21.0])
    P = np.array([0.0, 50.0, 100.0, 60.0])  # a parabola through the last three overshoots to 179
    r = limit_load(D, P, interpolate=True)
    assert r["value"] == 100.0 and r["displacement"] == 20.0


def test_full_and_modified_newton_follow_the_same_path(tmp_path, monkeypatch):
    """Both iterations converge to the same equilibrium states (tolerance 1e-6 on the force);
    the modified one factorises the tangent less often."""
    import sphshell.static as static
    from sphshell.static import StaticSettings, StaticSolver
    count = {"n": 0}

    def counting(real):
        def init(self, *args):
            count["n"] += 1  # attempts: a failed band Cholesky counts as one
            real(self, *args)
        return init

    for factors in (static.OrderedFactors, static.BandCholesky):
        monkeypatch.setattr(factors, "__init__", counting(factors.__init__))
    path = _variant(tmp_path, COLUMN, "column_newton", 'analysis = "static"')
    try:
        built = build_case(load_case(path), path)
    finally:
        path.unlink()
    x1 = built.sets["loaded_end"]
    ends, lus = {}, {}
    for mode in ("full", "modified"):
        count["n"] = 0
        sv = StaticSolver(built.model, built.conditions,
                          StaticSettings(newton=mode, lpf_max=0.05, initial_increment=0.002))
        res = sv.run()
        assert res.converged and sv.lpf == pytest.approx(0.05)
        ends[mode] = float(np.sum(sv.ws.reaction_force[x1, 0]))
        lus[mode] = count["n"] / len(res.lpf)
    assert ends["modified"] == pytest.approx(ends["full"], rel=1e-5)
    assert lus["modified"] < 0.5 * lus["full"]  # factorisations per increment


def test_perfect_column_switches_onto_the_buckled_branch(tmp_path):
    """Without imperfection the arc length passes the bifurcation on the straight path; the
    lowest tangent eigenvalue changes sign, its mode (mode 1, not the nearer-to-zero mode 2) is
    injected, and the path goes on along the buckled branch at about the buckling load
    (linear buckling of this model: 21 311 N)."""
    import tomllib
    from sphshell.case import validate_case
    from sphshell.static import StaticSettings, StaticSolver
    data = tomllib.loads(COLUMN.read_text())
    data.pop("imperfections")
    data["analysis"] = "static"
    built = build_case(validate_case(data, tmp_path / "c.toml"), tmp_path / "c.toml")
    x1, mid = built.sets["loaded_end"], built.sets["midspan"]
    rows = []

    def monitor(sv):
        rows.append((-float(np.sum(sv.ws.reaction_force[x1, 0])),
                     float(np.mean(sv.state.x[mid, 2] - sv.model.positions[mid, 2]))))

    sv = StaticSolver(built.model, built.conditions,
                      StaticSettings(lpf_max=0.05, initial_increment=0.002))
    res = sv.run(monitor)
    kinds = [c.kind for c in res.critical_points]
    assert res.converged and kinds == ["bifurcation"]
    P, w = np.array(rows).T
    P_c = res.critical_points[0].lpf * P[1] / res.lpf[0]  # the straight path is linear in lambda
    assert P_c == pytest.approx(21311.0, rel=0.01)
    branch = np.abs(w) > 1.0
    assert branch.sum() >= 5 and np.abs(w[-1]) > 10.0  # the column bows out
    assert np.all(np.abs(P[branch] / 21311.0 - 1) < 0.03)  # at about the buckling load


def test_static_column_with_the_fe_imperfection_within_one_percent_of_calculix(tmp_path):
    """examples/euler_column_static.toml: the column with the imperfection of the CalculiX S8R
    100 x 5 reference curve (mode 1, 0.01 h), arc length to 60 mm, 50 x 5 particles. Issue 3/5:
    within 1 % of an FE shell reference; measured: at most 0.81 % below it over 2-60 mm
    (-0.35 % at 2 mm, -0.40 % at 10 mm, -0.81 % at 60 mm). With the explicit example's L/1000
    imperfection instead the same comparison gave -1.67 % at 2 mm: w0/w of the lateral
    deflection, an imperfection effect, not a model error. 100 x 10: at most 0.31 %."""
    path = ROOT / "examples" / "euler_column_static.toml"
    s = run_analysis(build_case(load_case(path), path), tmp_path, progress=False)
    assert s["status"] == "completed" and s["lpf_reached"] == pytest.approx(1.0)
    d = np.loadtxt(tmp_path / "history.csv", delimiter=",", skiprows=1)
    header = (tmp_path / "history.csv").read_text().splitlines()[0].split(",")
    D, P = d[:, header.index("end_shortening")], d[:, header.index("axial_force")]
    assert D[-1] == pytest.approx(60.0, rel=1e-6)
    ref = np.loadtxt(ROOT / "examples" / "references" / "euler_column_calculix_S8R_100x5.csv",
                     delimiter=",", skiprows=1)
    sel = (D >= 2.0) & (D <= 60.0)
    err = P[sel] / np.interp(D[sel], ref[:, 0], ref[:, 1]) - 1
    assert np.max(np.abs(err)) < 0.01
    assert np.max(np.abs(err)) == pytest.approx(0.0081, abs=5e-4)  # what 50 x 5 measures
    e = s["energies"]  # external work over converged increments: measured -0.005 %
    assert abs(e["balance_error"]) < 5e-4 * e["external_work"]
    # against the inextensible, shear-rigid elastica: -1.1 % at 2-10 mm, -2.26 % at 60 mm (the
    # 2 % target of the issue is not met at 60 mm; CalculiX itself is -1.3 % there)
    el = P[sel] / (21589.8 * clamped_elastica_load_ratio(D[sel] / 200.0)) - 1
    assert np.max(np.abs(el)) < 0.025
    # against the extensible, shear-deformable (Reissner) beam, whose linear moment-curvature
    # law is a fair reference while the fibre strains stay moderate (6 % at 30 mm, 9 % at 60):
    # measured -0.60 / -0.48 / -0.51 / -0.69 / -0.90 % at 2 / 5 / 10 / 20 / 30 mm (w0 / w of the
    # imperfection is 0.4 % at 2 mm, 0.26 % at 5 mm; CalculiX: -0.25 / -0.12 / -0.11 / -0.22 /
    # -0.36 %; 100 x 10: -0.57 / -0.42 / -0.39 / -0.44 / -0.53 %)
    from sphshell.verification import clamped_column_path
    E, b, h = 210000.0, 10.0, 5.0
    mid = (D >= 2.0) & (D <= 30.0)
    beam = clamped_column_path(200.0, E * b * h ** 3 / 12, EA=E * b * h,
                               kGA=5 / 6 * E / 2.6 * b * h, shortening=D[mid])
    err_beam = P[mid] / beam["load"] - 1
    assert np.all(err_beam < 0) and np.max(np.abs(err_beam)) < 0.01


def test_ordered_factors_solve_and_eigenpairs_in_the_original_ordering():
    """The LU in a fixed fill-reducing ordering gives the solution and the eigenpairs nearest
    zero of the unpermuted matrix (symmetric indefinite, with stored zeros in its pattern)."""
    import scipy.sparse as sp
    from sphshell.static import OrderedFactors, fill_reducing_order
    rng = np.random.default_rng(3)
    n = 60
    A = sp.random(n, n, density=0.08, random_state=rng)
    A = (A + A.T + sp.diags(np.linspace(-2.0, 5.0, n))).tocsc()  # symmetric indefinite
    rows, cols = A.nonzero()
    for i, j in list(zip(rows, cols))[::7]:
        A[i, j] = A[j, i] = 0.0  # stored zeros stay in the pattern
    assert A.count_nonzero() < A.nnz
    order = fill_reducing_order(A)
    assert sorted(order) == list(range(n))
    Ap = A[order][:, order].tocsc()
    f = OrderedFactors(Ap, order)
    b = rng.standard_normal(n)
    assert np.allclose(A @ f.solve(b), b, atol=1e-10)
    vals, vecs = f.eigenpairs_nearest_zero(3)
    dense = np.linalg.eigvalsh(A.toarray())
    nearest = np.sort(dense[np.argsort(np.abs(dense))[:3]])
    assert np.allclose(np.sort(vals), nearest, atol=1e-9)
    for lam, v in zip(vals, vecs.T):
        assert np.linalg.norm(A @ v - lam * v) < 1e-8


def _band_of(A, order, general=False):
    """LAPACK band storage of A[order][:, order]: the lower band (dpbtrf), or the general band
    with room for the fill (dgbtrf)."""
    B = A[order][:, order].tocoo()
    b = int(np.max(np.abs(B.row - B.col)))
    if general:
        ab = np.zeros((3 * b + 1, A.shape[0]), order="F")
        ab[2 * b + B.row - B.col, B.col] = B.data
        return ab
    ab = np.zeros((b + 1, A.shape[0]), order="F")
    low = B.row >= B.col
    ab[B.row[low] - B.col[low], B.col[low]] = B.data[low]
    return ab


def test_band_cholesky_solves_and_finds_the_eigenpairs_nearest_zero():
    """Band Cholesky in the reverse Cuthill-McKee ordering of the pattern gives the solution and
    the eigenpairs nearest zero of the unpermuted positive definite matrix; it refuses an
    indefinite one, which the band LU solves, and whose sparse LU tells by its pivots (inertia)
    that it is not positive definite."""
    import scipy.sparse as sp
    from sphshell.static import (BandCholesky, BandLU, NotPositiveDefinite, OrderedFactors,
                                 SubmatrixMaps, band_layout, fill_reducing_order)
    rng = np.random.default_rng(5)
    n = 80
    R = sp.random(n, n, density=0.05, random_state=rng)
    A = (R + R.T).tocsc()
    shift = float(np.max(np.abs(np.linalg.eigvalsh(A.toarray())))) + 0.5
    P = (A + sp.diags(np.full(n, shift))).tocsc()  # positive definite, lowest eigenvalue >= 0.5
    order, b = band_layout(P)
    assert sorted(order) == list(range(n)) and 0 < b < n - 1
    f = BandCholesky(_band_of(P, order), order)
    rhs = rng.standard_normal(n)
    assert np.allclose(P @ f.solve(rhs), rhs, atol=1e-10) and f.positive_definite
    vals, vecs = f.eigenpairs_nearest_zero(3)
    dense = np.linalg.eigvalsh(P.toarray())
    assert np.allclose(np.sort(vals), dense[:3], atol=1e-9)
    for lam, v in zip(vals, vecs.T):
        assert np.linalg.norm(P @ v - lam * v) < 1e-8
    # shifted to put one eigenvalue below zero: no Cholesky; the LU's inertia says so
    low = float(dense[0])
    Q = (P - sp.diags(np.full(n, low + 0.5 * (dense[1] - low)))).tocsc()
    with pytest.raises(NotPositiveDefinite):
        BandCholesky(_band_of(Q, order), order)
    general = _band_of(Q, order, general=True)
    # the solver forms the general band from the lower one, by symmetry
    assert np.array_equal(SubmatrixMaps.general_band(_band_of(Q, order)), general)
    g = BandLU(general, b, order)
    assert np.allclose(Q @ g.solve(rhs), rhs, atol=1e-9)
    vals, _ = g.eigenpairs_nearest_zero(2)
    dense_q = np.linalg.eigvalsh(Q.toarray())
    assert np.allclose(np.sort(vals), np.sort(dense_q[np.argsort(np.abs(dense_q))[:2]]),
                       atol=1e-9)
    ordering = fill_reducing_order(Q)
    assert OrderedFactors(Q[ordering][:, ordering].tocsc(), ordering).positive_definite in (
        False, None)  # None: the LU interchanged rows, its pivots do not tell
    ordering = fill_reducing_order(P)
    assert OrderedFactors(P[ordering][:, ordering].tocsc(), ordering).positive_definite


def test_band_arrays_are_reused_only_once_their_factors_are_dropped():
    """The band of K_FF goes into a pooled array that no live factors hold: two factorisations
    held at once get two arrays, each solving its own system; a dropped one's array is reused,
    zeroed outside the pattern (the same band as a new array)."""
    import scipy.sparse as sp
    from sphshell.static import BandCholesky, SubmatrixMaps, band_layout
    rng = np.random.default_rng(7)
    n = 40
    R = sp.random(n, n, density=0.1, random_state=rng)
    A = (R + R.T + sp.diags(np.full(n, 10.0))).tocsr()
    A.sort_indices()
    free = np.ones(n, bool)
    free[[0, 7]] = False
    maps = SubmatrixMaps(A, free, ~free)
    order, b = band_layout(maps.free_free_csr(A))
    maps.set_band(order, b)
    first = maps.free_free_band(A)
    fresh = first.copy()
    f1 = BandCholesky(first, order)
    f2 = BandCholesky(maps.free_free_band(A * 2.0), order)
    assert f1.c is not f2.c
    rhs = rng.standard_normal(n - 2)
    K = A[free][:, free]
    assert np.allclose(K @ f1.solve(rhs), rhs) and np.allclose(2.0 * K @ f2.solve(rhs), rhs)
    held = id(f1.c)  # (the pool keeps the array alive: its id stays its own)
    del f1, first
    again = maps.free_free_band(A)
    assert id(again) == held and np.array_equal(again, fresh)
    assert np.allclose(2.0 * K @ f2.solve(rhs), rhs)  # untouched by the reuse


def test_band_layout_lays_a_strip_out_along_its_length():
    """A strip of 7 x 90 nodes (5 unknowns each, coupled within 4 spacings, numbered at
    random): the spectral ordering of the nodes runs along the strip (its Fiedler vector), and
    band_layout keeps each node's unknowns together and takes it, as it is narrower than
    reverse Cuthill-McKee on the unknowns (measured: half-bandwidths 169-174 and 184; 144 in
    the strip's row order)."""
    import scipy.sparse as sp
    from scipy.spatial import cKDTree
    from sphshell.static import band_layout, half_bandwidth, spectral_order
    rng = np.random.default_rng(3)
    xy = np.array([(i, j) for i in range(90) for j in range(7)], float)[rng.permutation(630)]
    pairs = cKDTree(xy).query_pairs(4.0, output_type="ndarray")
    G = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(630, 630))
    G = (G + G.T + sp.identity(630)).tocsr()
    nodes = spectral_order(G)
    along = xy[nodes, 0] if xy[nodes[0], 0] < xy[nodes[-1], 0] else xy[nodes[::-1], 0]
    assert np.all(np.diff(along) >= -1.0)  # monotone along the strip, to one row
    E = sp.kron(G, np.ones((5, 5))).tocsr()
    groups = np.repeat(np.arange(630), 5)
    order_rcm, b_rcm = band_layout(E)
    order, b = band_layout(E, groups)
    assert sorted(order) == list(range(5 * 630)) and b == half_bandwidth(E, order)
    assert np.all(np.diff(groups[order].reshape(-1, 5), axis=1) == 0)  # unknowns together
    row_order = np.lexsort((np.arange(5 * 630), np.repeat(7 * xy[:, 0] + xy[:, 1], 5)))
    assert half_bandwidth(E, row_order) == 144
    assert b < b_rcm and b <= 1.25 * 144  # measured 169-174 and 184
    assert band_layout(E, groups)[1] == b  # the same order again (a fixed start vector)


def test_arch_path_is_positive_definite_and_needs_no_eigenvalue_computation(monkeypatch):
    """Under the crown's prescribed displacement the arch's K_FF stays positive definite to
    110 mm (the limit point is one of the crown load, not of K_FF): the band Cholesky factors
    tell so at every converged increment, and no eigenvalue is computed along the path."""
    import sphshell.static as static
    from sphshell.static import StaticSettings, StaticSolver
    path = ROOT / "examples" / "semicircular_arch_static.toml"
    built = build_case(load_case(path), path)
    calls = {"n": 0}
    real = static.StaticSolver._lowest_of

    def counting(self, lu):
        calls["n"] += 1
        return real(self, lu)

    monkeypatch.setattr(static.StaticSolver, "_lowest_of", counting)
    sv = StaticSolver(built.model, built.conditions,
                      StaticSettings(lpf_max=0.6, initial_increment=0.01))
    assert sv.use_band
    res = sv.run()
    assert res.converged and sv.lpf == pytest.approx(0.6)
    assert all(e == np.inf for e in res.lowest_eigenvalue) and calls["n"] == 0


def test_band_and_sparse_lu_factors_follow_the_same_path(monkeypatch):
    """The arch's path with its band Cholesky factors and with the sparse LU (the factors of
    models whose band would be too large): the same increments and states; the LU's pivots
    tell, as the Cholesky factors do, that K_FF stays positive definite."""
    import sphshell.static as static
    from sphshell.static import StaticSettings, StaticSolver
    path = ROOT / "examples" / "semicircular_arch_static.toml"
    built = build_case(load_case(path), path)
    runs = {}
    for ratio in (static.BAND_STORAGE_RATIO, 0.0):
        monkeypatch.setattr(static, "BAND_STORAGE_RATIO", ratio)
        sv = StaticSolver(built.model, built.conditions,
                          StaticSettings(lpf_max=0.3, initial_increment=0.01))
        assert sv.use_band == (ratio > 0)
        res = sv.run()
        assert res.converged and all(e == np.inf for e in res.lowest_eigenvalue)
        runs[ratio > 0] = (res.lpf, res.iterations, sv.state.x.copy())
    # the same increments; the accelerated corrections (a least-squares fit of the last
    # iterates) carry the two factorisations' roundoff, so that an increment's residual may
    # cross the tolerance one iteration apart (measured: 14 and 13 iterations at one of 8 on the
    # earlier sessions' CPU, 13 and 14 at the 9th of 11 on session 12's). The next step's length
    # follows the iteration count, so the increments are the same up to the first that differs
    # (lambda there within the tolerance, 2.7e-10 measured; the next one 0.56 % apart) and
    # both paths end at lpf_max in the same state (2.4e-9 mm)
    (lpf_b, its_b, x_b), (lpf_lu, its_lu, x_lu) = runs[True], runs[False]
    assert abs(len(its_b) - len(its_lu)) <= 1
    k = min(len(its_b), len(its_lu))
    first = next((i for i in range(k) if its_b[i] != its_lu[i]), k - 1)
    assert abs(its_b[first] - its_lu[first]) <= 1
    assert np.allclose(lpf_b[:first + 1], lpf_lu[:first + 1], rtol=1e-9)
    assert np.allclose(x_b, x_lu, rtol=0, atol=1e-8)  # both end at lpf_max


def test_modified_newton_rejects_a_stale_step_that_raises_the_residual():
    """A thin cantilever under an end load: the tangent of the unloaded strip turns the
    membrane residual of the bent predictor into bending (measured: 150 -> 1.2e8). The stale
    step is undone and retaken with the tangent of its state, so that modified Newton converges
    on its own (before: every increment failed after 11 factorisations and was redone by full
    Newton)."""
    from sphshell.static import StaticSettings, StaticSolver
    path = ROOT / "examples" / "cantilever_end_shear.toml"
    built = build_case(load_case(path), path)
    sv = StaticSolver(built.model, built.conditions,
                      StaticSettings(method="newton", lpf_max=0.1, initial_increment=0.05,
                                     detect_bifurcation=False))
    for _ in range(2):
        ok, iterations, _ = sv._increment(0.0, (np.zeros(int(sv.free.sum())), 0.0))
        assert ok and iterations <= 12  # measured 8


@pytest.mark.parametrize("where", ["increment", "output"])
def test_interrupted_static_run_resumes_to_the_same_path(tmp_path, monkeypatch, where):
    """Ctrl-C in the middle of the arch's arc-length path (past its limit point), in an
    increment or while its converged state is being written out, leaves a checkpoint of the
    last converged increment; --resume continues from it and reproduces the uninterrupted run's
    history and limit load."""
    import sphshell.runner as runner
    import sphshell.static as static
    from sphshell.runner import run_analysis
    case = ROOT / "examples" / "semicircular_arch_static.toml"
    built = build_case(load_case(case), case)
    whole = run_analysis(built, tmp_path / "whole", progress=False)
    ref = np.genfromtxt(tmp_path / "whole" / "history.csv", delimiter=",", skip_header=1)

    owner, name = ((static.StaticSolver, "_increment") if where == "increment"
                   else (runner, "evaluate_history"))
    real, calls = getattr(owner, name), {"n": 0}

    def interrupted(*args, **kw):
        calls["n"] += 1
        if calls["n"] == 16:  # lambda about 0.4, past the limit point
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(owner, name, interrupted)
    first = run_analysis(built, tmp_path / "cut", progress=False, checkpoint_every=0.0)
    assert first["status"] == "interrupted" and (tmp_path / "cut" / "checkpoint.npz").exists()
    cut = np.genfromtxt(tmp_path / "cut" / "history.csv", delimiter=",", skip_header=1)
    assert 5 < len(cut) < len(ref)
    monkeypatch.setattr(owner, name, real)
    resumed = run_analysis(built, tmp_path / "cut", progress=False, resume=True)
    assert resumed["status"] == "completed"
    again = np.genfromtxt(tmp_path / "cut" / "history.csv", delimiter=",", skip_header=1)
    assert again.shape == ref.shape
    assert np.allclose(again, ref, rtol=1e-9, atol=1e-9)
    assert resumed["limit_load"]["value"] == pytest.approx(whole["limit_load"]["value"],
                                                          rel=1e-9)
    assert resumed["increments"] == whole["increments"]
    assert resumed["iterations"] == whole["iterations"]


def test_acceleration_off_in_the_case_file_gives_the_same_limit_load(run_variant):
    """``[static] acceleration = 0`` reaches the solver: plain modified Newton on the 5 x 47
    arch (to lambda 0.55, past the limit point) follows another sequence of increments to the
    same limit load (measured: 43 651.7 N in 19 increments accelerated, 43 652.7 N in 18 plain)."""
    src = ROOT / "examples" / "semicircular_arch_static.toml"
    runs = {}
    for depth in (4, 0):
        mesh = 'file = "semicircular_arch/arch_5x47.inp"'
        summary, h = run_variant(src, [("max_increments = 300",
                                        f"max_increments = 300\nacceleration = {depth}\n"
                                        "lpf_max = 0.55"),
                                       (mesh, mesh.replace('"semi', f'"{src.parent}/semi'))],
                                 f"arch_aa{depth}")
        assert summary["status"] == "completed"
        runs[depth] = summary
    a, b = runs[4]["limit_load"]["value"], runs[0]["limit_load"]["value"]
    assert a != b and a == pytest.approx(b, rel=5e-4)  # another path, the same limit
