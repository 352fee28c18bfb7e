"""A third-party task, installed as a real distribution, runs on the generic dynamics.

The toy task is a block sliding along x with Coulomb friction on the floor, pushed by the
contact model's points from its left face: written against the Task interface only, with
no edit of the dynamics, the optimizer, the study runner or the CLI.
"""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from bilevel import ConfigError, tasks
from bilevel.dynamics import make_dynamics

PLUGIN_MODULE = textwrap.dedent(
    '''
    import numpy as np
    from pydantic import Field

    from bilevel.cone_program import ConeProgram, NonnegativeCone
    from bilevel.sensitivity import SparseDirections
    from bilevel.tasks.base import CostTable, StateLayout, StepData, Task, TaskTable
    from contact_models.base import PointGeometry


    class SlideTable(TaskTable):
        name: str = "slide"
        block_mass: float = Field(2.0, gt=0)
        mu_floor: float = Field(0.5, ge=0)
        half_width: float = Field(0.01, gt=0)


    class SlideCost(CostTable):
        position_weight: float = 1e4


    class Slide(Task):
        """q = [x_block, p_1, ..., p_N]; the block's left face is at x_block - half_width."""

        name = "slide"
        Table = SlideTable
        CostTable = SlideCost
        goal_fields = ("goal_m",)
        metric_fields = ("final_error_m",)
        default_goals = (0.01,)

        def __init__(self, table, contact_model):
            self.table, self.contact_model = table, contact_model
            self.h = table.time_step
            self.n_points = N = contact_model.n_points
            self.nq, self.nu = 1 + 2 * N, 2 * N
            self.layout = StateLayout(self.nq, N, (0, 1), (1, self.nq), 0, (0, 1))
            x = -table.half_width - table.pusher_radius
            self.q0 = np.concatenate([[0.0], np.column_stack(
                [np.full(N, x), contact_model.offsets()]).ravel()])
            masses = table.pusher_mass * contact_model.mass_fractions()
            self.M = np.diag(np.concatenate([[table.block_mass], np.repeat(masses, 2)]))
            self.n, self.m = self.nq + 1, 2 + 2 * N
            self.cones = (NonnegativeCone(2), NonnegativeCone(2 * N))
            self.contact_rows = slice(2, self.m)
            self.structure = (np.ones((self.n, self.n), bool), np.ones((self.m, self.n), bool))

        def contact_geometry(self, q, derivatives=False):
            N = self.n_points
            i = np.arange(N)
            cols = np.stack([np.zeros(N, int), 1 + 2 * i, 2 + 2 * i], axis=1)
            px = q[1::2]
            phi = q[0] - self.table.half_width - px - self.table.pusher_radius
            Jn = np.tile([1.0, -1.0, 0.0], (N, 1))  # separation rate v_block - v_px
            Jt = np.tile([0.0, 0.0, -1.0], (N, 1))
            zeros = np.zeros((N, 3, 3))
            return PointGeometry(phi, cols, Jn, Jt, Jn.copy(), zeros, zeros)

        def program(self, q, v_prev, u):
            h, nq = self.h, self.nq
            rows = self.contact_model.contact_cones(self.contact_geometry(q), h,
                                                    self.table.mu_pusher)
            P = np.zeros((self.n, self.n))
            P[:nq, :nq] = self.M
            qv = np.zeros(self.n)
            qv[:nq] = -self.M @ v_prev
            qv[1:nq] -= h * u
            qv[nq] = h * self.table.mu_floor * self.table.block_mass * self.table.gravity
            A = np.zeros((self.m, self.n))
            A[0, nq] = A[1, nq] = -1.0  # sigma -+ v_block >= 0
            A[0, 0], A[1, 0] = -1.0, 1.0
            A[self.contact_rows, :nq] = -rows.dense(nq)
            b = np.concatenate([[0.0, 0.0], rows.g])
            program = ConeProgram(P, qv, A, b, self.cones, structure=self.structure)
            return program, StepData(q, v_prev, u, rows)

        def data_derivatives(self, data, velocity):
            nq, nu, h = self.nq, self.nu, self.h
            off_u = 2 * nq if velocity else nq
            p = off_u + nu
            dq = np.zeros((self.n, p))
            if velocity:
                dq[:nq, nq:2 * nq] = -self.M
            dq[1:nq, off_u:] = -h * np.eye(nu)
            rows = data.pieces
            db = np.zeros((self.m, p))
            for r in range(rows.n_rows):
                db[2 + r, rows.cols[r]] += rows.dg[r]
            return SparseDirections(p, dq=dq, db=db)

        def signed_distance(self, q, derivatives=False):
            g = self.contact_geometry(np.asarray(q, float))
            return g.phi, (g.dense_dphi(self.nq) if derivatives else None)

        @classmethod
        def parse_goals(cls, raw, field):
            return [float(g) for g in raw]

        @classmethod
        def goal_id(cls, goal):
            return f"x{goal * 1e3:g}mm"

        @classmethod
        def goal_row(cls, goal):
            return {"goal_m": goal}

        def make_cost(self, dynamics, goal, cost, horizon):
            from bilevel.costs import QuadraticCost

            x_goal = dynamics.x0.copy()
            x_goal[0] = goal
            Q = np.zeros(dynamics.nx)
            Q[0] = cost.position_weight
            return QuadraticCost(np.diag(Q * 1e-2), 1e-4 * np.eye(self.nu), np.diag(Q), x_goal)

        def metrics(self, states, controls, readouts, goal, layout, cost):
            return {"final_error_m": float(states[-1, 0] - goal)}
    '''
)


@pytest.fixture
def installed_task(tmp_path, monkeypatch):
    """Write a distribution (module + .dist-info with entry_points.txt) onto sys.path."""
    (tmp_path / "tiny_slide_task.py").write_text(PLUGIN_MODULE)
    info = tmp_path / "tiny_slide_task-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: tiny-slide-task\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[bilevel.tasks]\nslide = tiny_slide_task:Slide\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    tasks.registry.reload()
    yield tmp_path
    monkeypatch.delitem(sys.modules, "tiny_slide_task", raising=False)
    tasks.registry.reload()


def test_entry_point_task_is_discovered_and_steps(installed_task):
    assert {"box_rotation", "slide"} <= set(tasks.registry.names())
    source = {e.name: e.source for e in tasks.registry.entries()}
    assert source["slide"] == "tiny-slide-task 0.1" and source["box_rotation"] == "built-in"
    dyn = make_dynamics({"task": {"name": "slide", "block_mass": 2.0},
                         "contact_model": {"name": "fdlc"}})
    assert dyn.nx == 5 and dyn.nu == 4
    # friction limit mu m g = 0.5 * 2 * 9.81 = 9.81 N: below it the block stays ...
    u_below = np.array([4.0, 0.0, 4.0, 0.0])
    x1 = dyn.step(dyn.x0, u_below, 0)
    assert abs(x1[0]) < 1e-10
    np.testing.assert_allclose(dyn.contact_forces(dyn.x0, u_below)[:, 0], 4.0, atol=1e-6)
    # ... above it the block and the pusher move together: (F - mu m g) h^2 / (m + m_p)
    u_above = np.array([15.0, 0.0, 15.0, 0.0])
    x1 = dyn.step(dyn.x0, u_above, 0)
    expected = (30.0 - 9.81) * 0.05**2 / (2.0 + 10.0)
    assert x1[0] == pytest.approx(expected, rel=1e-8)
    # the generic Jacobians on the new task match central finite differences
    A, B = dyn.jacobians(dyn.x0, u_above, 0, kappa=0.0)
    eps = 1e-6
    B_fd = np.column_stack([(dyn.step(dyn.x0, u_above + e, 0) - dyn.step(dyn.x0, u_above - e, 0))
                            / (2 * eps) for e in eps * np.eye(4)])
    np.testing.assert_allclose(B, B_fd, atol=1e-8)
    # the task's own table validates its own keys
    with pytest.raises(ConfigError, match="task.colour"):
        make_dynamics({"task": {"name": "slide", "colour": 1}})
    with pytest.raises(ConfigError, match="task.block_mass"):
        make_dynamics({"task": {"name": "slide", "block_mass": -1.0}})


def test_entry_point_task_runs_a_study_through_the_cli(installed_task, tmp_path):
    out = tmp_path / "out"
    env_path = str(installed_task)
    cmd = [sys.executable, "-m", "bilevel.cli", "run", "--no-figures", "--out", str(out),
           "--set", "task.name=slide", "--set", 'study.contact_models=["point"]',
           "--set", "task.horizon=4", "--set", "optimizer.kappa_schedule=[1e-4]",
           "--set", "optimizer.friction_smoothing_schedule=[0.0]",
           "--set", "optimizer.max_iterations=20"]
    listed = subprocess.run([sys.executable, "-m", "bilevel.cli", "list"], capture_output=True,
                            text=True, env={**__import__("os").environ, "PYTHONPATH": env_path})
    assert "slide" in listed.stdout and "tiny-slide-task 0.1" in listed.stdout
    run = subprocess.run(cmd, capture_output=True, text=True,
                         env={**__import__("os").environ, "PYTHONPATH": env_path})
    assert run.returncode == 0, run.stderr
    summary = (out / "summary.csv").read_text().splitlines()
    assert summary[0].split(",")[:4] == ["id", "model", "n_points", "goal_m"]
    row = dict(zip(summary[0].split(","), summary[1].split(",")))
    assert row["id"] == "point_x10mm"
    assert abs(float(row["final_error_m"])) < 1e-3  # pushed 10 mm to within 1 mm


def test_unknown_task_lists_the_registered():
    with pytest.raises(ConfigError, match="task.name") as err:
        make_dynamics({"task": {"name": "nosuch"}})
    assert "box_rotation" in str(err.value)


def test_embedded_default_study_is_the_schema_defaults_and_the_annotated_file():
    """`bilevel run` with no config pins no task-specific key (so `--set task.name=...`
    works), and experiments/box_rotation.toml spells out exactly that configuration."""
    from pathlib import Path

    from bilevel.config import load, resolve

    assert load(None) == {}
    annotated = resolve(load(Path(__file__).parent.parent / "experiments/box_rotation.toml"))
    assert annotated.to_dict() == resolve({}).to_dict()


def test_resolved_configs_pickle():
    """A resolved config (its class is built per task) survives pickling, as process pools
    and Dask need."""
    import pickle

    from bilevel.config import resolve

    cfg = resolve({"contact_model": {"name": "fdlc"}, "task": {"horizon": 5}})
    back = pickle.loads(pickle.dumps(cfg))
    assert type(back) is type(cfg) and back.to_dict() == cfg.to_dict()
