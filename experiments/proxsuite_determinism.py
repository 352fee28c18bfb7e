"""Does a ProxQP answer depend on where the allocator put ProxQP's buffers?

Records the backend calls of one capped plan (the FDLC 20 degree plan with the ``proxsuite``
backend, ``--iterations`` iLQR iterations), then replays them, in this process, through
ProxQP solvers kept per time step as the backend keeps them, once for every allocation seed:
between two calls the replay keeps a few arrays of seeded sizes alive, which moves where
later allocations land and nothing else. It prints, per ProxQP configuration, how many
distinct answers (a hash of every call's ``x``) the replays gave and the time per call.

    python experiments/proxsuite_determinism.py --seeds 5 --out proxsuite_determinism.json

One distinct answer means the configuration does not depend on the allocation pattern; the
backend's default (``dense_backend="PrimalLDLT"``) has to give one.
"""

from __future__ import annotations

import argparse
import hashlib
import time
from typing import Any

import numpy as np
import scipy.sparse as sp
from proxsuite import proxqp

from bilevel.io import write_json
from bilevel.solvers import proxsuite_
from bilevel.solvers.polyhedral import polyhedral_form, to_qp
from bilevel.study import plan_runs, run_one

#: (dense backend, warm start with the previous result, a fresh solver for every call)
VARIANTS = {
    "PrimalDualLDLT, warm-started": ("PrimalDualLDLT", True, False),
    "PrimalDualLDLT, updated, cold": ("PrimalDualLDLT", False, False),
    "PrimalLDLT, warm-started (default)": ("PrimalLDLT", True, False),
    "PrimalLDLT, updated, cold": ("PrimalLDLT", False, False),
    "PrimalDualLDLT, fresh solver per call": ("PrimalDualLDLT", False, True),
    "proxqp.dense.solve (a fresh Automatic solver)": ("dense.solve", False, True),
    "proxqp.sparse.solve (a fresh sparse solver)": ("sparse.solve", False, True),
}


def record_calls(iterations: int) -> list[tuple[Any, tuple]]:
    """``(key, qp arguments)`` of every backend call of the capped plan, in order."""
    calls: list[tuple[Any, tuple]] = []
    solve_raw = proxsuite_.ProxsuiteBackend.solve_raw

    def logged(self, program, key=None):
        form = polyhedral_form(program.cones, "proxsuite")
        qp = to_qp(program, form)
        lower = np.full(form.n_in, -np.inf) if form.n_in else None
        calls.append((key, (np.array(qp.P, dtype=float), np.array(qp.q, dtype=float),
                            qp.A_eq, qp.b_eq, qp.G, lower, qp.h)))
        return solve_raw(self, program, key)

    spec = plan_runs({"study": {"goals_deg": [20.0], "contact_models": ["fdlc"]},
                      "solver": {"name": "proxsuite"},
                      "optimizer": {"max_iterations": iterations, "goal_retries": 0}})[0]
    proxsuite_.ProxsuiteBackend.solve_raw = logged
    try:
        run_one(spec)
    finally:
        proxsuite_.ProxsuiteBackend.solve_raw = solve_raw
    return calls


def replay(calls, dense_backend: str, warm: bool, fresh: bool, seed: int) -> tuple[str, float]:
    """Hash of every answer's ``x`` and seconds per call, with seeded allocations between."""
    rng = np.random.default_rng(seed)
    if dense_backend.endswith(".solve"):
        return _replay_solve_function(calls, dense_backend, rng)
    backend = proxqp.dense.DenseBackend.__members__[dense_backend]
    slots: dict[Any, Any] = {}
    kept, digest, seconds = [], hashlib.sha256(), 0.0
    for key, args in calls:
        args = tuple(None if a is None else a.copy() for a in args)
        kept.append([np.empty(int(k)) for k in rng.integers(1, 300, rng.integers(0, 4))])
        dims = (args[0].shape[0], 0 if args[2] is None else args[2].shape[0],
                0 if args[4] is None else args[4].shape[0])
        t0 = time.perf_counter()
        qp = None if fresh else slots.get(key)
        if qp is not None and (qp.model.dim, qp.model.n_eq, qp.model.n_in) == dims:
            qp.update(*args, update_preconditioner=False)
        else:
            qp = proxqp.dense.QP(*dims, dense_backend=backend)
            for name, value in proxsuite_._DEFAULTS.items():
                setattr(qp.settings, name, value)
            qp.init(*args)
            slots[key] = qp
        qp.solve()
        seconds += time.perf_counter() - t0
        if qp.results.info.status == proxqp.QPSolverOutput.PROXQP_SOLVED:
            if warm:
                qp.settings.initial_guess = proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        else:
            slots.pop(key, None)
        digest.update(np.array(qp.results.x).tobytes())
    return digest.hexdigest()[:16], seconds / len(calls)


def _replay_solve_function(calls, name: str, rng) -> tuple[str, float]:
    """:func:`replay` through ``proxqp.dense.solve`` / ``proxqp.sparse.solve`` (what
    ``qpsolvers`` calls for ProxQP), cold, with the backend's tolerances."""
    sparse = name.startswith("sparse")
    solve = proxqp.sparse.solve if sparse else proxqp.dense.solve
    kept, digest, seconds = [], hashlib.sha256(), 0.0
    for _, args in calls:
        args = [None if a is None else a.copy() for a in args]
        kept.append([np.empty(int(k)) for k in rng.integers(1, 300, rng.integers(0, 4))])
        t0 = time.perf_counter()
        if sparse:
            args = [sp.csc_matrix(a) if i in (0, 2, 4) and a is not None else a
                    for i, a in enumerate(args)]
        results = solve(*args, eps_abs=proxsuite_._DEFAULTS["eps_abs"],
                        eps_rel=proxsuite_._DEFAULTS["eps_rel"])
        seconds += time.perf_counter() - t0
        digest.update(np.array(results.x).tobytes())
    return digest.hexdigest()[:16], seconds / len(calls)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=25, help="iLQR iterations recorded")
    parser.add_argument("--seeds", type=int, default=5, help="allocation patterns replayed")
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args()
    calls = record_calls(args.iterations)
    print(f"{len(calls)} backend calls recorded ({args.iterations} iLQR iterations)")
    rows = {}
    for name, (dense_backend, warm, fresh) in VARIANTS.items():
        runs = [replay(calls, dense_backend, warm, fresh, seed) for seed in range(args.seeds)]
        rows[name] = {"distinct_answers": len({h for h, _ in runs}),
                      "us_per_call": 1e6 * float(np.median([s for _, s in runs]))}
        print(f"{name:40s} {rows[name]['distinct_answers']} distinct answers in {args.seeds} "
              f"replays, {rows[name]['us_per_call']:.1f} us per call")
    if args.out:
        write_json(args.out, {"calls": len(calls), "seeds": args.seeds, "variants": rows})


if __name__ == "__main__":
    main()
