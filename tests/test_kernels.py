"""Compiled, plain and sparse implementations of the lower-level numerics agree.

The plain numpy code in ``bilevel.sensitivity`` is the reference; the compiled kernels
(numba, the same algorithms) must reproduce it to 1e-12 on random programs with every cone
placement, SOC blocks, degenerate points and the box task's step programs. The sparse path
solves an equivalent symmetric system (QDLDL) and reaches the central point by other Newton
steps, so it agrees to the conditioning of the KKT systems: 1e-9 here.
"""

import os
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp
from programs import random_program

import bilevel
from bilevel import sensitivity as S
from bilevel.solvers import make_backend

TOL = {"compiled": 1e-12, "sparse": 1e-9}
PATHS = ("compiled", "sparse")


def _run(path, fn):
    """``fn()`` with the given implementation forced."""
    if path == "plain":
        with S.use_compiled(False), S.linear_algebra_path("dense"):
            return fn()
    if path == "compiled":
        with S.use_compiled(True), S.linear_algebra_path("dense"):
            return fn()
    with S.linear_algebra_path("sparse"):
        return fn()


def _close(got, want, tol):
    got, want = np.asarray(got, float), np.asarray(want, float)
    scale = max(1.0, float(np.abs(want).max()) if want.size else 1.0)
    np.testing.assert_allclose(got, want, rtol=0, atol=tol * scale)


def _everything(program, x, s, z, p=3, seed=0):
    """Residual, refinement, central point and KKT derivative/adjoint at (x, s, z)."""
    rng = np.random.default_rng(seed)
    n, m = program.n, program.m
    out = {"residual": S.kkt_residual(program, x, s, z),
           "residual_kappa": S.kkt_residual(program, x, s, z, 1e-3)}
    xr, sr, zr, res, steps = S.refine(program, x.copy(), s.copy(), z.copy())
    out.update(refined=(xr, sr, zr), refine_residual=res, refine_steps=steps)
    system = S.KKTSystem(program, xr, sr, zr)
    out["degenerate"] = system.degenerate
    out["degenerate_blocks"] = system.degenerate_blocks
    out["exact"] = system.solve_reduced(rng.normal(size=(n, p)), rng.normal(size=(m, p)))
    try:
        xc, sc, zc, _ = S.central_point(program, xr, sr, zr, 1e-4)
    except bilevel.SolverError:
        out["central"] = None
        return out
    out["central"] = (xc, sc, zc)
    smooth = S.KKTSystem(program, xc, sc, zc)
    dA = rng.normal(size=(m, n, p)) * (rng.random((m, n, p)) < 0.3)
    dq, db = rng.normal(size=(n, p)), rng.normal(size=(m, p))
    out["smooth"] = smooth.jacobian(S.SparseDirections.from_dense(dq=dq, dA=dA, db=db))
    adj = smooth.adjoint(gx=rng.normal(size=n), gz=rng.normal(size=m), gs=rng.normal(size=m))
    dP_adj = adj.dP.toarray() if sp.issparse(adj.dP) else adj.dP
    dA_adj = adj.dA.toarray() if sp.issparse(adj.dA) else adj.dA
    # the sparse path returns dP, dA on the patterns of P and A only
    P_mask, A_mask = (np.asarray(program.P) != 0), (np.asarray(program.A) != 0)
    out["adjoint"] = (adj.dq, adj.db, dP_adj * P_mask, dA_adj * A_mask)
    return out


def _compare(got, want, path):
    tol = TOL[path]
    for key in ("residual", "residual_kappa"):
        # residuals of ~1e-16 agree to rounding; larger ones to 1e-12 relative
        assert got[key] == pytest.approx(want[key], rel=1e-9, abs=1e-14), key
    assert got["refine_residual"] <= 1e-13 and want["refine_residual"] <= 1e-13
    for a, b in zip(got["refined"], want["refined"]):
        _close(a, b, tol)
    assert got["degenerate"] == want["degenerate"]
    assert got["degenerate_blocks"] == want["degenerate_blocks"]
    for a, b in zip(got["exact"], want["exact"]):
        _close(a, b, tol)
    assert (got["central"] is None) == (want["central"] is None)
    if want["central"] is not None:
        for key in ("central", "smooth", "adjoint"):
            for a, b in zip(got[key], want[key]):
                _close(a, b, tol)


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("seed", range(8))
def test_random_programs_agree_with_plain(path, seed):
    """Every cone placement (tests/programs.py), SOC(2..6) blocks, from Clarabel's point."""
    program = random_program(seed).program
    raw = bilevel.solve(program, polish=False)
    want = _run("plain", lambda: _everything(program, raw.x, raw.s, raw.z, seed=seed))
    got = _run(path, lambda: _everything(program, raw.x, raw.s, raw.z, seed=seed))
    _compare(got, want, path)


def _degenerate(seed):
    """A polyhedral random program whose first active orthant row is made degenerate
    (``s_i = z_i = 0``) by removing its dual from ``q``; returns (program, row, x, s, z)."""
    kp = random_program(seed, polyhedral_only=True)
    p = kp.program
    layout = p.layout
    row = next(int(i) for i in layout.nonneg if kp.z[i] > 0)
    z = kp.z.copy()
    z[row] = 0.0
    q = -p.P @ kp.x - p.A.T @ z
    return p.replace(q=q), row, kp.x, kp.s, z


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize("seed", range(4))
def test_degenerate_points_agree_with_plain(path, seed):
    program, row, x, s, z = _degenerate(seed)
    want = _run("plain", lambda: _everything(program, x, s, z, seed=seed))
    got = _run(path, lambda: _everything(program, x, s, z, seed=seed))
    assert want["degenerate"]
    assert [b.rows for b in want["degenerate_blocks"]] == [(row,)]
    _compare(got, want, path)


def _box_points():
    out = []
    for model, n_points in (("point", None), ("fdlc", 2), ("fdlc", 8), ("fdlc", 32)):
        cfg = {"contact_model": {"name": model}}
        if n_points:
            cfg["contact_model"]["n_points"] = n_points
        dyn = bilevel.make_dynamics(cfg)
        u = np.tile([5.0, 0.0], dyn.n_points)
        x = dyn.x0
        for t in range(3):
            out.append(pytest.param(dyn, x, u, id=f"{model}{n_points or ''}-t{t}"))
            x = dyn.step(x, u)
    return out


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize(("dyn", "x", "u"), _box_points())
def test_box_task_programs_agree_with_plain(path, dyn, x, u):
    """The box steps, including the body at rest (b = 0, x = 0: the residual floors)."""
    program = dyn.program(x, u)
    raw = make_backend("clarabel").solve_raw(program)
    want = _run("plain", lambda: _everything(program, raw.x, raw.s, raw.z, p=dyn.nx))
    got = _run(path, lambda: _everything(program, raw.x, raw.s, raw.z, p=dyn.nx))
    assert want["refine_residual"] <= 1e-13
    _compare(got, want, path)


def test_box_step_and_jacobians_agree_with_plain():
    dyn = bilevel.make_dynamics({"contact_model": {"name": "fdlc", "n_points": 4}})
    u = np.tile([5.0, 1.0], 4)
    x = dyn.step(dyn.x0, u)
    results = []
    for compiled in (True, False):
        with S.use_compiled(compiled):
            dyn.clear_cache()
            results.append((dyn.step(x, u), *dyn.jacobians(x, u, kappa=1e-5)))
    for a, b in zip(*results):
        _close(a, b, TOL["compiled"])


def test_environment_variable_selects_the_plain_path():
    code = ("import bilevel.sensitivity as S, sys; "
            "sys.exit(0 if not S.compiled_enabled() else 1)")
    env = {**os.environ, "BILEVEL_COMPILED": "0"}
    assert subprocess.run([sys.executable, "-c", code], env=env).returncode == 0
    env["BILEVEL_COMPILED"] = "1"
    assert subprocess.run([sys.executable, "-c", code], env=env).returncode == 1


def test_use_compiled_restores_the_setting():
    before = S.compiled_enabled()
    with S.use_compiled(not before):
        assert S.compiled_enabled() is (not before)
    assert S.compiled_enabled() is before


def test_bad_path_is_rejected():
    with pytest.raises(ValueError, match="path"), S.linear_algebra_path("gpu"):
        pass


def test_single_threaded_blas_limits_and_restores():
    threadpoolctl = pytest.importorskip("threadpoolctl")

    def blas_threads():
        return [i["num_threads"] for i in threadpoolctl.threadpool_info()
                if i["user_api"] == "blas"]

    before = blas_threads()
    with S.single_threaded_blas():
        assert all(n == 1 for n in blas_threads())
    assert blas_threads() == before


@pytest.mark.parametrize("seed", range(6))
def test_dense_and_sparse_lu_give_the_same_factorization(seed):
    """Up to DENSE_LU_MAX rows the LU is computed densely: same pivots, same singularity
    verdict, and solutions (plain and transposed) that agree to rounding, on sparse, badly
    scaled and singular matrices in random column orders."""
    kernels = pytest.importorskip("bilevel.kernels")
    rng = np.random.default_rng(seed)
    singular_seen = 0
    for _ in range(60):
        N = int(rng.integers(1, kernels.DENSE_LU_MAX + 1))
        M = rng.standard_normal((N, N)) * (rng.random((N, N)) < 0.4)
        M += np.diag(rng.standard_normal(N)) * (rng.random() < 0.8)
        M *= np.exp(rng.uniform(-8, 8, (N, 1)))  # rows over 7 decades
        if rng.random() < 0.2:
            M[int(rng.integers(N))] = 0.0  # a structurally singular matrix
        order = rng.permutation(N).astype(np.int64)
        dense, info_d, singular_d = kernels._dense_lu_factor(M, order)
        sparse, info_s, singular_s = kernels._sparse_lu_factor(M, order)
        assert (info_d, singular_d) == (info_s, singular_s)
        singular_seen += singular_d
        if info_d:
            continue
        np.testing.assert_array_equal(dense[0], sparse[0])  # the same pivot rows
        rhs = rng.standard_normal((N, 3))
        for trans in (False, True):
            want = kernels.lu_solve(sparse, rhs, trans)
            got = kernels.lu_solve(dense, rhs, trans)
            np.testing.assert_allclose(got, want, rtol=0,
                                       atol=1e-11 * max(1.0, np.abs(want).max()))
    assert singular_seen > 0


def _sliding_step(model, n_points, law="coulomb"):
    cfg = {"contact_model": {"name": model}, "task": {"contact_friction": law}}
    if n_points:
        cfg["contact_model"]["n_points"] = n_points
    dyn = bilevel.make_dynamics(cfg)
    u = np.tile([2.0, 8.0], dyn.n_points)  # pushing and sliding along the face
    x = dyn.step(dyn.step(dyn.x0, u), u)
    return dyn, x, u


@pytest.mark.parametrize(("model", "n_points", "law"), [
    ("point", None, "coulomb"), ("fdlc", 2, "coulomb"), ("fdlc", 32, "coulomb"),
    ("fdlc", 2, "anitescu")])
@pytest.mark.parametrize("kappa", [0.0, 1e-5])
def test_fused_step_jacobians_agree_with_plain(model, n_points, law, kappa, monkeypatch):
    """The Jacobians of a step in one compiled call (central point, KKT factor, directions
    and, for Coulomb's law, the fixed point's chain rule) reproduce the plain numpy route."""
    import bilevel.dynamics as D

    dyn, x, u = _sliding_step(model, n_points, law)
    fused = []

    def spy(*args, **kwargs):
        fused.append(S.central_derivative(*args, **kwargs))
        return fused[-1]

    monkeypatch.setattr(D, "central_derivative", spy)
    results = []
    for compiled in (True, False):
        with S.use_compiled(compiled):
            dyn.clear_cache()
            step = dyn.solved_step(x, u)
            results.append(dyn.jacobians(x, u, kappa=kappa))
    assert len(fused) == 1 and fused[0] is not None
    assert step.coulomb == (law == "coulomb")
    if step.coulomb:  # a sliding point: the chain rule is not the identity
        shift = dyn.task.coulomb_shift(step.data, step.solution.x[: dyn.nq], True, False)
        assert shift.d_velocity.any()
    for a, b in zip(*results):
        _close(a, b, TOL["compiled"])
