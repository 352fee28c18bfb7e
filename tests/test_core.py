"""The cone-program core at scale: scaled residual, degenerate points, the sparse path."""

import numpy as np
import pytest
import scipy.sparse as sp
from programs import random_program

import bilevel
from bilevel import sensitivity as S
from bilevel.core_bench import random_sparse_program


def _block_scaling(program, rng, spread):
    """Positive row scales, uniform within each cone block (what keeps SOC blocks SOC)."""
    d = np.empty(program.m)
    for kind, start, dim in program.layout.blocks.tolist():
        if kind == 2:
            d[start : start + dim] = 10.0 ** rng.uniform(-spread, spread)
        else:
            d[start : start + dim] = 10.0 ** rng.uniform(-spread, spread, dim)
    return d


def _scaled(program, d, e, c):
    """Rows of (A, b) times d, variables divided by e, the objective times c."""
    E = np.diag(e)
    return bilevel.ConeProgram(c * E @ program.P @ E, c * e * program.q,
                               d[:, None] * program.A @ E, d * program.b, program.cones)


@pytest.mark.parametrize("seed", range(6))
def test_kkt_residual_is_invariant_under_diagonal_scaling(seed):
    """Row, variable and objective scalings leave the residual unchanged (no floor active),
    at an inexact point (Clarabel's, before refinement) where every part is nonzero."""
    rng = np.random.default_rng(seed)
    program = random_program(seed).program
    raw = bilevel.solve(program, polish=False)
    x, s, z = raw.x, raw.s.copy(), raw.z.copy()
    s[program.layout.nonneg[:1]] = -1e-6  # a cone violation, so that part counts too
    d, e, c = _block_scaling(program, rng, 3), 10.0 ** rng.uniform(-2, 2, program.n), 1e7
    scaled = _scaled(program, d, e, c)
    for kappa in (0.0, 1e-3):
        want = S.kkt_residual(program, x, s, z, kappa)
        got = S.kkt_residual(scaled, x / e, d * s, c * z / d, kappa * c)
        assert want > 1e-9
        assert got == pytest.approx(want, rel=1e-9)


@pytest.mark.parametrize("seed", range(4))
def test_badly_scaled_programs_are_solved(seed):
    """Rows spread over 10 decades, objective of order 1e7: solved, and the same solution."""
    rng = np.random.default_rng(seed)
    kp = random_program(seed, polyhedral_only=True)
    d, e = _block_scaling(kp.program, rng, 5), 10.0 ** rng.uniform(-1, 1, kp.program.n)
    scaled = _scaled(kp.program, d, e, 1e7)
    sol = bilevel.solve(scaled)
    assert sol.solved and sol.kkt_residual <= 1e-10
    np.testing.assert_allclose(sol.x * e, kp.x, atol=1e-7 * max(1.0, np.abs(kp.x).max()))


def test_scalar_degenerate_point_is_the_mean_of_the_one_sided_derivatives():
    """min x^2/2 s.t. x >= 0 at q = 0: d x / d q is 0 (q up) and -1 (q down)."""
    program = bilevel.ConeProgram(np.eye(1), np.zeros(1), -np.eye(1), np.zeros(1),
                                  [("nonneg", 1)])
    sol = bilevel.solve(program)
    for path in ("dense", "sparse"):
        with S.linear_algebra_path(path):
            d = bilevel.solution_derivative(program, sol, dq=np.ones((1, 1)))
        assert d.degenerate
        assert d.degenerate_blocks == (S.DegenerateBlock(0, "nonneg", (0,)),)
        t = 1e-6
        right = (bilevel.solve(program.replace(q=np.array([t]))).x - sol.x) / t
        left = (sol.x - bilevel.solve(program.replace(q=np.array([-t]))).x) / t
        np.testing.assert_allclose([right[0], left[0]], [0.0, -1.0], atol=1e-8)
        assert d.dx[0, 0] == pytest.approx(0.5 * (right[0] + left[0]), abs=1e-9)


def _degenerate(seed):
    """A polyhedral program with known solution whose first active orthant row is made
    degenerate (s_i = z_i = 0)."""
    kp = random_program(seed, polyhedral_only=True)
    p = kp.program
    row = next(int(i) for i in p.layout.nonneg if kp.z[i] > 0)
    z = kp.z.copy()
    z[row] = 0.0
    return p.replace(q=-p.P @ kp.x - p.A.T @ z), row, kp.x


@pytest.mark.parametrize("path", ["dense", "sparse"])
@pytest.mark.parametrize("seed", range(4))
def test_degenerate_derivative_lies_on_the_line_of_the_one_sided_ones(path, seed):
    """Finite differences from both sides differ (a kink); the least-squares derivative
    lies on the line through them, and the result names the degenerate row."""
    program, row, x = _degenerate(seed)
    sol = bilevel.solve(program)
    assert sol.solved
    np.testing.assert_allclose(sol.x, x, atol=1e-9)
    dq = np.random.default_rng(seed).normal(size=program.n)
    with S.linear_algebra_path(path):
        d = bilevel.solution_derivative(program, sol, dq=dq[:, None])
    assert d.degenerate
    assert [(b.kind, b.rows) for b in d.degenerate_blocks] == [("nonneg", (row,))]
    t = 1e-6
    right = (bilevel.solve(program.replace(q=program.q + t * dq)).x - sol.x) / t
    left = (sol.x - bilevel.solve(program.replace(q=program.q - t * dq)).x) / t
    scale = max(1.0, np.abs(right).max(), np.abs(left).max())
    assert np.abs(right - left).max() > 1e-3 * scale  # the two sides really differ
    gap = right - left
    a = float((d.dx[:, 0] - left) @ gap / (gap @ gap))
    np.testing.assert_allclose(d.dx[:, 0], left + a * gap, atol=1e-6 * scale)


@pytest.mark.parametrize("path", ["dense", "sparse"])
def test_redundant_equality_rows_fall_back_to_least_squares(path):
    """A duplicated equality row makes K singular without any degenerate cone block."""
    kp = random_program(1)
    p = kp.program
    zero = p.layout.zero
    A = np.vstack([p.A[zero[:1]], p.A])
    b = np.concatenate([p.b[zero[:1]], p.b])
    cones = [("zero", 1)] + [(c.kind, c.dim) for c in p.cones]
    program = bilevel.ConeProgram(p.P, p.q, A, b, cones)
    sol = bilevel.solve(program)
    assert sol.solved
    np.testing.assert_allclose(sol.x, kp.x, atol=1e-8)
    dq = np.random.default_rng(0).normal(size=(program.n, 1))
    with S.linear_algebra_path(path):
        d = bilevel.solution_derivative(program, sol, dq=dq)
    assert d.degenerate and d.degenerate_blocks == ()
    t = 1e-6
    fd = (bilevel.solve(program.replace(q=program.q + t * dq[:, 0])).x
          - bilevel.solve(program.replace(q=program.q - t * dq[:, 0])).x) / (2 * t)
    np.testing.assert_allclose(d.dx[:, 0], fd, atol=1e-5 * max(1.0, np.abs(fd).max()))


@pytest.mark.parametrize("kappa", [0.0, 1e-4])
def test_sparse_path_on_a_large_program(kappa):
    """A sparse program above DENSE_MAX: solved to the known point, derivative against
    finite differences, adjoint against the forward derivative."""
    kp = random_sparse_program(150, seed=3)
    program = kp.program
    assert S.uses_sparse_path(program) and program.n + program.m > S.DENSE_MAX
    sol = bilevel.solve(program)
    assert sol.solved
    np.testing.assert_allclose(sol.x, kp.x, atol=1e-8)
    rng = np.random.default_rng(0)
    dq, db = rng.normal(size=(program.n, 2)), rng.normal(size=(program.m, 2))
    d = bilevel.solution_derivative(program, sol, dq=dq, db=db, kappa=kappa)
    assert not d.degenerate
    t = 1e-6
    for k in range(2):
        def at(sign, k=k):
            return bilevel.solve(program.replace(q=program.q + sign * t * dq[:, k],
                                                 b=program.b + sign * t * db[:, k]))
        if kappa == 0:
            fd = (at(1).x - at(-1).x) / (2 * t)
            np.testing.assert_allclose(d.dx[:, k], fd, atol=1e-5 * max(1.0, np.abs(fd).max()))
    gx, gz = rng.normal(size=program.n), rng.normal(size=program.m)
    adj = bilevel.solution_adjoint(program, sol, gx=gx, gz=gz, kappa=kappa)
    assert sp.issparse(adj.dA)
    forward = gx @ d.dx + gz @ d.dz
    backward = adj.dq @ dq + adj.db @ db
    np.testing.assert_allclose(backward, forward, rtol=1e-8, atol=1e-8)
    # the same derivative on the dense path
    with S.linear_algebra_path("dense"):
        dense = bilevel.solution_derivative(program, sol, dq=dq, db=db, kappa=kappa)
    np.testing.assert_allclose(d.dx, dense.dx, atol=1e-8 * max(1.0, np.abs(dense.dx).max()))


def test_bench_core_writes_its_table(tmp_path, capsys):
    from bilevel.cli import main

    out = tmp_path / "core.json"
    assert main(["bench", "--core", "--sizes", "10,40", "--quick", "--json", str(out)]) == 0
    import json

    data = json.loads(out.read_text())
    assert [r["n"] for r in data["rows"]] == [10, 40]
    assert all(r["status"] == "solved" and r["error_vs_known"] < 1e-8 for r in data["rows"])
    assert "clarabel_ms" in data["scaling_exponents"]
    assert "scaling exponents" in capsys.readouterr().out


def test_bench_core_rejects_bad_sizes(capsys):
    from bilevel.cli import EXIT_INPUT, main

    assert main(["bench", "--core", "--sizes", "ten"]) == EXIT_INPUT
    assert "--sizes" in capsys.readouterr().err


def test_bench_reports_the_step_fields_of_issue_10(tmp_path, capsys):
    """The main bench's JSON names what it timed: Clarabel alone, update+solve, our step and
    step + A, B per contact law and their ratios, and the point-count table (values are
    measurements, not asserted)."""
    import json

    from bilevel.cli import main

    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--backends", "clarabel", "--no-ilqr",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    for model in ("point", "fdlc"):
        table = data["step"][model]
        assert {"bare_clarabel_us", "clarabel_update_solve_us",
                "assembly_bare_clarabel_us"} <= set(table)
        for law in ("coulomb", "anitescu"):
            row = table["backends"]["clarabel"][law]
            assert row["step_over_bare"] == row["step_us"] / table["bare_clarabel_us"]
            assert row["programs_per_step"] >= 1
            assert (row["rollout_step_over_bare"]
                    == row["rollout_step_us"] / table["bare_clarabel_us"])
            # a fresh step has no earlier solve to start from: one backend call at least;
            # a rollout step next to the last solve of its time step mostly none
            assert 1 <= row["backend_calls_per_step"] <= row["programs_per_step"]
            assert row["rollout_programs_per_step"] >= 1
            assert row["rollout_backend_calls_per_step"] < 0.5
        assert table["backends"]["clarabel"]["anitescu"]["programs_per_step"] == 1
    assert set(data["point_count"]) == {"2", "4"} and data["point_count"]["2"]["over_n2"] == 1
    assert "step+A,B" in capsys.readouterr().out


def _degenerate_lp(seed, n=6, m=14, active=9):
    """An LP ``min q'x, Ax + s = b, s >= 0`` with rows over 8 decades whose solution is a
    vertex that is primal degenerate (``active`` > n rows active) and dual degenerate
    (only n - 1 of them with a positive multiplier): what LP-like Maros-Meszaros programs
    look like. Returns the program and the central-path point at a duality measure of
    1e-3 of the objective (where an interior-point solver stops on such programs)."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, n)) * 10.0 ** rng.uniform(-4, 4, (m, 1))
    x = rng.normal(size=n)
    rows = rng.permutation(m)[:active]
    s = rng.uniform(0.5, 2.0, m) * np.abs(A).max(axis=1)
    s[rows] = 0.0
    z = np.zeros(m)
    z[rows[: n - 1]] = rng.uniform(0.5, 2.0, n - 1)
    program = bilevel.ConeProgram(np.zeros((n, n)), -A.T @ z, A, A @ x + s, [("nonneg", m)])
    sol = bilevel.solve(program)
    assert sol.solved
    kappa = 1e-3 * max(abs(sol.objective), 1.0) / m
    return program, S.central_point(program, sol.x, sol.s, sol.z, kappa)[:3], sol.objective


@pytest.mark.parametrize("seed", [1, 4, 5, 6, 7, 8, 9, 10, 11, 12])
def test_continued_refinement_reaches_the_solution_where_the_projection_picks_wrong(seed):
    """From an interior point of a degenerate, badly scaled LP, projecting and polishing
    stalls (the projection takes the wrong side of complementarity in some rows), also at
    the rows' own scales; following the central path to kappa -> 0 first reaches it."""
    program, (x, s, z), objective = _degenerate_lp(seed)
    assert S.refine(program, x, s, z)[3] > 1e-6
    assert S._equilibrated_refine(program, x, s, z)[3] > 1e-6
    xc, sc, zc, residual, steps = S.continued_refine(program, x, s, z)
    assert residual <= 1e-10 and steps > 0
    assert residual == pytest.approx(S.kkt_residual(program, xc, sc, zc), rel=1e-12)
    assert program.objective(xc) == pytest.approx(objective, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("seed", [1, 6, 12])
def test_finish_never_returns_a_point_worse_than_the_backends(seed):
    """Where no polish reaches the tolerance (and both make the backend's point worse),
    the result is the backend's own point, reported inaccurate with its residual."""
    from bilevel.solution import Status
    from bilevel.solvers import RawSolution, finish

    program, (x, s, z), _ = _degenerate_lp(seed)
    raw_residual = S.kkt_residual(program, x, s, z)
    assert min(S.refine(program, x, s, z)[3],
               S._equilibrated_refine(program, x, s, z)[3]) > raw_residual
    sol = finish(program, RawSolution(x=x, z=z, s=s, status=Status.SOLVED), "test")
    assert sol.status is Status.INACCURATE
    assert sol.kkt_residual == raw_residual
    np.testing.assert_array_equal(sol.x, x)


def test_solve_with_falls_back_to_the_central_path_last():
    """A backend that stops at such an interior point (and has no tightened copy): the
    central-path fallback finishes it, and says so."""
    from bilevel.solution import Status
    from bilevel.solvers import RawSolution, solve_with

    program, (x, s, z), objective = _degenerate_lp(1)

    class StopsEarly:
        def solve_raw(self, program):
            return RawSolution(x=x.copy(), z=z.copy(), s=s.copy(), status=Status.SOLVED)

    sol = solve_with(StopsEarly(), program, "stops-early")
    assert sol.solved and sol.kkt_residual <= 1e-10
    assert sol.timings.get("central_path") == 1.0
    assert sol.objective == pytest.approx(objective, rel=1e-9, abs=1e-9)
    assert sol.objective == pytest.approx(program.objective(sol.x))


def test_rows_at_the_rounding_level_of_the_largest_terms_are_not_held_to_more():
    """A row whose terms all vanish is measured against 1e-6 of the largest row of its
    kind (``RELATIVE_FLOOR``): an error of 1e-16 of the largest terms (rounding) passes
    the 1e-10 tolerance, one of 1e-13 does not."""
    # min (x0 - 1e3)^2 / 2  s.t.  x0 + x1 = 1e3 (both terms ~1e3), x1 >= 0 (all terms 0)
    program = bilevel.ConeProgram(np.diag([1.0, 0.0]), np.array([-1e3, 0.0]),
                                  np.array([[1.0, 1.0], [0.0, -1.0]]), np.array([1e3, 0.0]),
                                  cones=[("zero", 1), ("nonneg", 1)])
    x, s, z = np.array([1e3, 0.0]), np.zeros(2), np.array([0.0, 0.0])
    assert S.kkt_residual(program, x, s, z) == 0.0
    for error, passes in ((1e-16, True), (1e-13, False)):
        s_off = np.array([0.0, error * 1e3])  # the bound row's slack, off by `error` x 1e3
        residual = S.kkt_residual(program, x, s_off, z)
        assert (residual <= 1e-10) == passes, (error, residual)
        assert residual == pytest.approx(error * 1e3 / (S.RELATIVE_FLOOR * 2e3), rel=1e-12)


def test_upper_triangle_is_scipy_triu_array_for_array():
    """Clarabel gets exactly the arrays ``sp.triu`` would give (duplicates summed, explicit
    zeros kept), so the faster upper triangle cannot change a solve."""
    from bilevel.solvers.clarabel_ import _upper_triangle

    rng = np.random.default_rng(0)
    for _ in range(100):
        n = int(rng.integers(1, 30))
        M = sp.random(n, n, density=rng.uniform(0, 1), random_state=rng, format="coo")
        k = min(3, M.nnz)  # three duplicate entries, two of them explicit zeros
        M = sp.coo_matrix((np.concatenate([M.data, [0.0, 0.0, 1.5][:k]]),
                           (np.concatenate([M.row, M.row[:k]]),
                            np.concatenate([M.col, M.col[:k]]))), shape=(n, n))
        want, got = sp.triu(sp.csc_matrix(M), format="csc"), _upper_triangle(sp.csc_matrix(M))
        for attribute in ("indptr", "indices", "data"):
            np.testing.assert_array_equal(getattr(got, attribute), getattr(want, attribute))


def test_least_squares_newton_step_solves_a_consistent_singular_system():
    """Iterated Tikhonov through the quasi-definite system: on a rank-deficient consistent
    system it meets the equations, with about the minimum norm (its sweeps stay in the row
    space of J)."""
    from bilevel.sparse_kkt import _least_squares_step

    rng = np.random.default_rng(3)
    left, right = rng.normal(size=(40, 25)), rng.normal(size=(25, 40))
    J = sp.csc_array(left @ right)  # rank 25 of 40
    rhs = J @ rng.normal(size=40)
    d = _least_squares_step(J, rhs)
    assert np.abs(J @ d - rhs).max() <= 1e-8 * np.abs(rhs).max()
    minimum_norm = np.linalg.lstsq(J.toarray(), rhs, rcond=None)[0]
    assert np.linalg.norm(d) <= 1.01 * np.linalg.norm(minimum_norm)


def test_sparse_newton_step_falls_back_where_the_symmetric_solve_misses(monkeypatch):
    """Where the symmetric system's answer misses the Newton equations (seen on degenerate
    LP vertices of the test set, QSHIP04L), the step is the least-squares one and meets
    them."""
    from bilevel import sparse_kkt
    from bilevel.sparse_kkt import _newton_step

    rng = np.random.default_rng(4)
    n, m = 30, 40
    P = sp.csc_array((n, n))
    A = sp.csc_array(rng.normal(size=(m, n)))
    d = np.ones(m)
    d[:20] = 0.0  # 20 active rows of 30 variables: J is singular
    D = sp.csc_array(sp.diags(d))
    E = D - sp.identity(m, format="csc")
    J = sp.block_array([[P, A.T @ E], [A, D]], format="csc")
    rhs = J @ rng.normal(size=n + m)
    monkeypatch.setattr(sparse_kkt.SymmetricSystem, "solve",
                        lambda self, r1, r2: (np.full(n, 1e3), np.full(m, 1e3)))  # a miss
    dx, dw, _ = _newton_step(P, A, D, rhs[:n], rhs[n:], None)
    assert np.abs(J @ np.concatenate([dx, dw]) - rhs).max() <= 1e-8 * np.abs(rhs).max()


def _newton_data(seed: int, active: np.ndarray):
    """A small strictly convex Newton system ``J = [[P, A'E], [A, D]]`` with orthant rows
    ``active`` (D = 0 there, 1 elsewhere)."""
    rng = np.random.default_rng(seed)
    n, m = 20, 30
    G = rng.normal(size=(n, n))
    P = sp.csc_array(G @ G.T + np.eye(n))
    A = sp.csc_array(rng.normal(size=(m, n)) * (rng.random((m, n)) < 0.3))
    d = np.ones(m)
    d[active] = 0.0
    D = sp.csc_array(sp.diags(d))
    J = sp.block_array([[P, A.T @ (D - sp.identity(m))], [A, D]], format="csc")
    return P, A, D, J, rng.normal(size=n + m)


def test_chord_newton_step_reuses_the_factorization_where_it_converges(monkeypatch):
    """A second Newton step with a nearby D (two active rows' D moved from 0 to 1e-3) takes
    the previous factorization as preconditioner, factors nothing, and meets the Newton
    equations to CHORD_TOLERANCE of their size."""
    from bilevel import sparse_kkt
    from bilevel.sparse_kkt import CHORD_TOLERANCE, _newton_step

    P, A, D, J, rhs = _newton_data(5, np.arange(10))
    n = P.shape[0]
    _, _, first = _newton_step(P, A, D, rhs[:n], rhs[n:], None)
    d2 = D.diagonal().copy()
    d2[[3, 7]] = 1e-3
    D2 = sp.csc_array(sp.diags(d2))
    J2 = sp.block_array([[P, A.T @ (D2 - sp.identity(A.shape[0]))], [A, D2]], format="csc")
    factorizations = []
    real = sparse_kkt.qdldl.Solver
    monkeypatch.setattr(sparse_kkt.qdldl, "Solver",
                        lambda *a, **k: factorizations.append(1) or real(*a, **k))
    dx, dw, system = _newton_step(P, A, D2, rhs[:n], rhs[n:], first)
    assert factorizations == [] and system._factor is first._factor
    miss = np.abs(J2 @ np.concatenate([dx, dw]) - rhs).max()
    assert 0 < miss <= CHORD_TOLERANCE * np.abs(rhs).max()


def test_chord_newton_step_factors_anew_where_the_active_set_moved():
    """Where D changed much (ten rows switched between active and inactive) the chord
    does not converge: the step is factored anew and solves the equations exactly."""
    from bilevel import sparse_kkt
    from bilevel.sparse_kkt import _newton_step

    P, A, D, _, rhs = _newton_data(6, np.arange(10))
    _, _, D2, J2, _ = _newton_data(6, np.arange(10, 20))
    n = P.shape[0]
    _, _, first = _newton_step(P, A, D, rhs[:n], rhs[n:], None)
    dx, dw, system = _newton_step(P, A, D2, rhs[:n], rhs[n:], first)
    assert system._sweeps == sparse_kkt.REFINEMENT_SWEEPS  # a factored system, no chord
    assert np.abs(J2 @ np.concatenate([dx, dw]) - rhs).max() <= 1e-12 * np.abs(rhs).max()
