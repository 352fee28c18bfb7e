r"""``bilevel bench --test-set DIR``: the core on the Maros-Meszaros QP test set.

The 138 convex QPs of Maros and Meszaros (badly scaled, degenerate, with redundant rows),
as ``.mat`` files in the layout of the ``maros_meszaros_qpbenchmark`` repository
(``P, q, A, l, u, r, n, m``: ``min 1/2 x'Px + q'x + r`` s.t. ``l <= Ax <= u``, bounds with
magnitude 1e20 meaning none). Each problem becomes a :class:`~bilevel.ConeProgram`:
rows with ``l = u`` a zero cone ``Ax + s = u``, finite upper bounds ``Ax + s = u`` and finite
lower bounds ``-Ax + s = -l`` orthant rows. Per problem that fits the size limit:

- Clarabel called directly (default settings) on the converted program: its status;
- :func:`bilevel.solve`: status, scaled KKT residual (:func:`bilevel.kkt_residual`),
  relative objective gap to Clarabel's, time;
- one derivative direction (``dq``, ``db`` random, ``kappa = 0``) against central finite
  differences of :func:`bilevel.solve` (relative error), whether the point is degenerate and
  which blocks.

The files are not shipped (the PyPI package ``qpbenchmark`` carries no data); point ``DIR``
at a checkout of the data directory.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from bilevel.cone_program import ConeProgram

INFINITY = 1e19


def load_maros_meszaros(path: str | Path) -> tuple[ConeProgram, float]:
    """The problem in ``path`` as a ConeProgram, and its objective constant ``r``."""
    import scipy.io as spio

    data = spio.loadmat(str(path))
    P = sp.csc_matrix(data["P"], dtype=float)
    q = np.asarray(data["q"], float).ravel()
    A = sp.csr_matrix(data["A"], dtype=float)
    lo = np.asarray(data["l"], float).ravel()
    up = np.asarray(data["u"], float).ravel()
    r = float(np.asarray(data.get("r", [[0.0]]), float).ravel()[0])
    P = ((P + P.T) * 0.5).tocsc()  # the files store P symmetric; remove rounding asymmetry
    finite_lo, finite_up = np.abs(lo) < INFINITY, np.abs(up) < INFINITY
    eq = finite_lo & finite_up & (lo == up)
    upper = finite_up & ~eq
    lower = finite_lo & ~eq
    blocks = [(A[eq], up[eq], "zero"), (A[upper], up[upper], "nonneg"),
              (-A[lower], -lo[lower], "nonneg")]
    rows = [(M, b, kind) for M, b, kind in blocks if M.shape[0] > 0]
    A_all = sp.vstack([M for M, _, _ in rows], format="csc")
    b_all = np.concatenate([b for _, b, _ in rows])
    cones = [(kind, M.shape[0]) for M, _, kind in rows]
    return ConeProgram(P, q, A_all, b_all, cones), r


def _clarabel(program: ConeProgram) -> tuple[str, float, float]:
    import clarabel

    cones = [clarabel.ZeroConeT(c.dim) if c.kind == "zero" else clarabel.NonnegativeConeT(c.dim)
             for c in program.cones]
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    t0 = time.perf_counter()
    sol = clarabel.DefaultSolver(sp.triu(program.P, format="csc"), program.q,
                                 sp.csc_matrix(program.A), program.b, cones, settings).solve()
    return str(sol.status).split(".")[-1], float(sol.obj_val), time.perf_counter() - t0


def check_problem(path: Path, derivative: bool = True, seed: int = 0) -> dict[str, Any]:
    """One row of the test-set table (see the module docstring)."""
    import bilevel
    from bilevel import sensitivity

    program, _ = load_maros_meszaros(path)
    row: dict[str, Any] = {"name": path.stem, "n": program.n, "m": program.m,
                           "nnz": int(program.P.nnz + program.A.nnz)}
    row["clarabel_status"], clarabel_obj, row["clarabel_s"] = _clarabel(program)
    t0 = time.perf_counter()
    sol = bilevel.solve(program)
    row["solve_s"] = time.perf_counter() - t0
    row.update(status=sol.status.value, kkt_residual=sol.kkt_residual,
               refine_steps=sol.refine_steps, retry=bool(sol.timings.get("retry")),
               path="sparse" if sensitivity.uses_sparse_path(program) else "dense")
    if sol.solved:
        row["objective_gap"] = abs(sol.objective - clarabel_obj) / max(1.0, abs(clarabel_obj))
    if not (derivative and sol.solved):
        return row
    rng = np.random.default_rng(seed)
    dq, db = rng.normal(size=program.n), rng.normal(size=program.m)
    dq *= max(1.0, float(np.abs(program.q).max())) / np.abs(dq).max()
    db *= max(1.0, float(np.abs(program.b).max())) / np.abs(db).max()
    try:
        d = bilevel.solution_derivative(program, sol, dq=dq[:, None], db=db[:, None])
    except Exception as exc:  # reported, not raised: the table is the point
        row["derivative_error"] = f"{type(exc).__name__}: {exc}"
        return row
    row["degenerate"] = d.degenerate
    row["degenerate_blocks"] = len(d.degenerate_blocks)
    t = 1e-7
    plus = bilevel.solve(program.replace(q=program.q + t * dq, b=program.b + t * db))
    minus = bilevel.solve(program.replace(q=program.q - t * dq, b=program.b - t * db))
    if plus.solved and minus.solved:
        fd = (plus.x - minus.x) / (2 * t)
        scale = max(float(np.abs(fd).max()), float(np.abs(d.dx).max()), 1e-12)
        row["derivative_vs_fd"] = float(np.abs(d.dx[:, 0] - fd).max() / scale)
        one_sided = [(plus.x - sol.x) / t, (sol.x - minus.x) / t]
        row["derivative_vs_one_sided"] = float(min(np.abs(d.dx[:, 0] - o).max()
                                                   for o in one_sided) / scale)
    return row


class _Timeout(Exception):
    pass


def _alarm(signum, frame):  # pragma: no cover - signal handler
    raise _Timeout


def run_test_set(directory: str | Path, max_nnz: int = 200_000, max_rows: int = 60_000,
                 derivative: bool = True, names: list[str] | None = None,
                 time_limit: int = 300) -> dict[str, Any]:
    """Run :func:`check_problem` on every file of ``directory`` within the size limits;
    a problem still running after ``time_limit`` seconds (checked between solver calls) is
    recorded as ``timeout``."""
    import signal

    import scipy.io as spio

    files = sorted(Path(directory).glob("*.mat"))
    if names:
        files = [f for f in files if f.stem in names]
    rows, skipped = [], []
    for path in files:
        meta = spio.whosmat(str(path))
        shapes = {name: shape for name, shape, _ in meta}
        n_rows = shapes.get("A", (0, 0))[0] + shapes.get("A", (0, 0))[1]
        data = spio.loadmat(str(path), variable_names=["A", "P"])
        nnz = int(sp.csc_matrix(data["A"]).nnz + sp.csc_matrix(data["P"]).nnz)
        if nnz > max_nnz or n_rows > max_rows:
            skipped.append({"name": path.stem, "nnz": nnz, "rows": n_rows})
            continue
        previous = signal.signal(signal.SIGALRM, _alarm)
        signal.alarm(time_limit)
        try:
            rows.append(check_problem(path, derivative=derivative))
        except _Timeout:
            rows.append({"name": path.stem, "status": "timeout",
                         "error": f"not finished in {time_limit} s"})
        except Exception as exc:  # a crash is a result too
            rows.append({"name": path.stem, "status": "error",
                         "error": f"{type(exc).__name__}: {exc}"})
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, previous)
        print(_line(rows[-1]), flush=True)
    clarabel_solved = [r for r in rows if r.get("clarabel_status") == "Solved"]
    timeouts = [r["name"] for r in rows if r.get("status") == "timeout"]
    both = [r for r in clarabel_solved if r.get("status") == "solved"]
    fd = [r["derivative_vs_fd"] for r in rows if "derivative_vs_fd" in r]
    summary = {
        "problems": len(rows), "skipped": len(skipped), "timeouts": timeouts,
        "clarabel_solved": len(clarabel_solved),
        "solved": sum(r.get("status") == "solved" for r in rows),
        "solved_where_clarabel_solved": len(both),
        "not_solved_where_clarabel_solved": [r["name"] for r in clarabel_solved
                                             if r.get("status") != "solved"],
        "worst_kkt_residual_solved": max((r["kkt_residual"] for r in rows
                                          if r.get("status") == "solved"), default=None),
        "derivative_checks": len(fd),
        "derivative_vs_fd_median": float(np.median(fd)) if fd else None,
        "derivative_vs_fd_within_1e-4": int(sum(e <= 1e-4 for e in fd)),
        "degenerate": sum(bool(r.get("degenerate")) for r in rows),
    }
    return {"summary": summary, "rows": rows, "skipped": skipped,
            "limits": {"max_nnz": max_nnz, "max_rows": max_rows}}


def _line(r: dict[str, Any]) -> str:
    if "error" in r:
        return f"{r['name']:<12} error {r['error']}"
    fd = r.get("derivative_vs_fd")
    return (f"{r['name']:<12} n={r['n']:<6} m={r['m']:<6} clarabel={r['clarabel_status']:<14}"
            f" ours={r['status']:<18} res={r['kkt_residual']:.1e}"
            f" t={r['solve_s']:.2f}s/{r['clarabel_s']:.2f}s"
            + (f" d-vs-fd={fd:.1e}" if fd is not None else "")
            + (" degenerate" if r.get("degenerate") else ""))
