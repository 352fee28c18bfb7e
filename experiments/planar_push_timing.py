"""Per-step timings of the planar-push task: the compiled kernels against the plain numpy path.

Run: ``python experiments/planar_push_timing.py``. Medians (30 repetitions) over 8 states of a
solved plan (goal (100 mm, 50 mm, 45 deg)), per friction model and contact model, both paths
side by side in one process. Columns, in microseconds per step: the program's assembly, the
assembly plus the data derivatives, ``dynamics.step`` (fresh solve and refinement) and
``dynamics.jacobians`` at ``kappa = 1e-5`` (fresh solve, central point, KKT derivative).
``bilevel bench`` is the project's benchmark; this script only compares the two task paths.
"""

import statistics
import time

import numpy as np

from bilevel.dynamics import make_dynamics
from bilevel.sensitivity import use_compiled
from bilevel.study import plan_runs, run_one


def median_us(fn, repeats=30):
    fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(samples)


def timings(friction, model):
    cfg = {"task": {"name": "planar_push", "support_friction": friction},
           "study": {"contact_models": [model], "goals": [[0.1, 0.05, 45.0]]}}
    spec = plan_runs(cfg)[0]
    _, arrays, _ = run_one(spec)
    S, U = arrays["states"], arrays["controls"]
    pairs = [(S[t], U[t]) for t in np.linspace(0, len(U) - 1, 8).round().astype(int)]
    dyn = make_dynamics(spec.config)
    task, zero = dyn.task, np.zeros(dyn.nq)

    def program():
        for x, u in pairs:
            task._geometry_cache.clear()
            task.program(x[: dyn.nq], zero, u)

    def derivatives():
        for x, u in pairs:
            task._geometry_cache.clear()
            task.data_derivatives(task.program(x[: dyn.nq], zero, u)[1], False)

    def step():
        for x, u in pairs:
            dyn.clear_cache()
            dyn.step(x, u)

    def jacobians():
        for x, u in pairs:
            dyn.clear_cache()
            dyn.jacobians(x, u, kappa=1e-5)

    out = {}
    for label, flag in (("compiled", True), ("plain", False)):
        with use_compiled(flag):
            out[label] = [median_us(f) / len(pairs)
                          for f in (program, derivatives, step, jacobians)]
    return out


if __name__ == "__main__":
    print(f"{'friction':<10} {'model':<6} {'path':<9} {'program':>9} {'prog+deriv':>11} "
          f"{'step':>9} {'step+A,B':>9}  [us per step]")
    for friction in ("ellipsoid", "corners"):
        for model in ("point", "fdlc"):
            for label, v in timings(friction, model).items():
                print(f"{friction:<10} {model:<6} {label:<9} {v[0]:>9.1f} {v[1]:>11.1f} "
                      f"{v[2]:>9.1f} {v[3]:>9.1f}")
