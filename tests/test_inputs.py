"""Input validation (issue 14): every physical and numerical key has a finite range, checked
through the CLI; problem size before allocation; check-gradients' verdict; the annotated
default study generated from the schema; small CLI items; a fuzz test of config validation."""

from __future__ import annotations

import math
import subprocess
import sys
import typing
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import bilevel
from bilevel import ConeProgram, ConfigError, InvalidInputError, InvalidProgramError, SolverError
from bilevel.cli import main
from bilevel.config import Config, annotated_defaults_toml, resolve
from bilevel.optimizers import ILQROptions

ROOT = Path(__file__).resolve().parents[1]
BILEVEL = str(Path(sys.executable).with_name("bilevel"))


def _one_error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.startswith("bilevel: error: ") and err.count("\n") == 1, err
    return err


# ----------------------------------------------------------------------------- ranges


def _bounds(metadata) -> tuple[float | None, bool, float | None, bool]:
    lo = hi = None
    lo_closed = hi_closed = True
    for item in metadata:
        for inner in getattr(item, "metadata", None) or [item]:
            if getattr(inner, "ge", None) is not None:
                lo, lo_closed = inner.ge, True
            if getattr(inner, "gt", None) is not None:
                lo, lo_closed = inner.gt, False
            if getattr(inner, "le", None) is not None:
                hi, hi_closed = inner.le, True
            if getattr(inner, "lt", None) is not None:
                hi, hi_closed = inner.lt, False
    return lo, lo_closed, hi, hi_closed


def _out_of_range(lo, lo_closed, hi, hi_closed) -> list[float]:
    values = []
    if lo is not None:
        values.append(lo / 10 if lo > 0 and lo_closed else lo if not lo_closed else lo - 1)
    if hi is not None:
        values.append(hi * 10 if hi > 0 and hi_closed else hi if not hi_closed else hi + 1)
    return values


def _numeric_cases() -> list[tuple[str, str, str]]:
    """(key, TOML value, field named in the error) for every numeric key of the schema:
    inf, nan and one value beyond each bound; list keys get the bad value as an element."""
    from bilevel.config import config_model
    from bilevel.tasks import get_task_class

    cases = []
    # the default task's schema: its own [task] and [cost] keys with the common ones
    for table, table_field in config_model(get_task_class("box_rotation")).model_fields.items():
        for key, field in table_field.annotation.model_fields.items():
            annotation = field.annotation
            args = [a for a in typing.get_args(annotation) if a is not type(None)]
            listed = typing.get_origin(annotation) is list or (
                args and typing.get_origin(args[0]) is list)
            if listed:
                inner = typing.get_args(annotation if typing.get_origin(annotation) is list
                                        else args[0])[0]
                base = typing.get_args(inner)[0] if typing.get_args(inner) else inner
                bounds = _bounds(list(typing.get_args(inner)[1:]))
            else:
                base, bounds = annotation, _bounds(field.metadata)
            if base not in (int, float):
                continue
            assert bounds[0] is not None and bounds[2] is not None, f"{table}.{key} unbounded"
            values = ["inf", "-inf", "nan"] + [repr(v) for v in _out_of_range(*bounds)]
            for value in values:
                if listed:
                    cases.append((f"{table}.{key}", f"[{value}]", f"{table}.{key}.0"))
                else:
                    cases.append((f"{table}.{key}", value, f"{table}.{key}"))
    for name, option in ILQROptions.model_fields.items():  # the optimizer's own options
        if name.startswith("control_") or option.annotation not in (int, float):
            continue  # +-inf are allowed control bounds; strings and flags are not numbers
        cases += [(f"optimizer.{name}", v, f"optimizer.{name}") for v in ("inf", "nan", "-1")]
    return cases


NUMERIC_CASES = _numeric_cases()


def test_every_numeric_key_is_covered():
    keys = {key for key, _, _ in NUMERIC_CASES}
    for required in ("task.time_step", "task.box_mass", "task.pusher_mass", "task.gravity",
                     "task.mu_surface", "task.mu_pusher", "task.horizon", "gradient.kappa",
                     "solver.kkt_tolerance", "optimizer.cost_tolerance", "contact_model.n_points",
                     "study.goals_deg", "optimizer.kappa_schedule", "cost.sdf_weight"):
        assert required in keys


@pytest.mark.parametrize("key, value, field", NUMERIC_CASES)
def test_each_bad_value_through_the_cli(key, value, field, capsys):
    assert main(["run", "--dry-run", "--set", f"{key}={value}"]) == 2
    assert field in _one_error(capsys)


@pytest.mark.parametrize("override, field", [
    ("task.pusher_mass=1e-300", "task.pusher_mass"),  # "converged" without moving the box
    ("contact_model.width=0.03", "contact_model.width"),  # wider than the box face
    ("study.contact_models=['point'] --set contact_model.name=fdlc", "contact_model.name"),
    ("contact_model.name=nosuch", "contact_model.name"),
])
def test_physical_nonsense_is_rejected(override, field, capsys):
    argv = ["run", "--dry-run"]
    for part in override.split(" --set "):
        argv += ["--set", part]
    assert main(argv) == 2
    assert field in _one_error(capsys)


def test_contact_model_name_and_study_models_agree(tmp_path, capsys):
    # a name alone makes a one-model study; both must agree; config.toml shows both
    study = tmp_path / "s.toml"
    study.write_text("[study]\ngoals_deg = [5.0]\n[contact_model]\nname = \"fdlc\"\n")
    assert main(["run", str(study), "--dry-run", "--out", str(tmp_path / "o")]) == 0
    assert capsys.readouterr().out.endswith("(a new directory): fdlc2_goal5\n")
    cfg = resolve({"contact_model": {"name": "fdlc"}})
    assert cfg.study.contact_models == ["fdlc"]
    cfg = resolve({"study": {"contact_models": ["fdlc", "point"]}})
    assert cfg.contact_model.name == "fdlc"
    assert resolve(cfg.to_dict()).to_dict() == cfg.to_dict()
    with pytest.raises(ConfigError, match="contact_model.name: 'point' is not in"):
        resolve({"study": {"contact_models": ["fdlc"]}, "contact_model": {"name": "point"}})


def test_problem_size_is_checked_before_allocation(capsys):
    import tracemalloc

    from contact_models import FDLC

    tracemalloc.start()
    for argv in (["--set", "contact_model.n_points=1000", "--set", "study.contact_models=['fdlc']"],
                 ["--set", "study.n_points=[2, 1000]"], ["--set", "task.horizon=100000"]):
        assert main(["run", "--dry-run", *argv]) == 2
        _one_error(capsys)
    with pytest.raises(ConfigError, match=r"contact_model.n_points: fdlc needs an integer in "
                       r"\[2, 64\], got 1000"):
        FDLC(n_points=1000)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 50e6  # the 1000-point model would need 64 GB
    from bilevel.config import MAX_POINTS

    assert FDLC.max_points == MAX_POINTS  # the schema bound and the model's agree


# ----------------------------------------------------------------------------- check-gradients


@pytest.mark.parametrize("eps", ["0", "-1e-7", "nan", "inf"])
def test_check_gradients_rejects_a_bad_step(eps, capsys):
    assert main(["check-gradients", "--eps", eps]) == 2
    assert "--eps" in _one_error(capsys)


def test_check_gradients_fails_above_tolerance_or_when_nothing_is_checked(capsys, monkeypatch):
    args = ["check-gradients", "--steps", "2", "--set", "study.contact_models=['point']"]
    assert main(args) == 0
    assert main([*args, "--tolerance", "1e-300"]) == 3
    assert "FAILED: above the tolerance" in capsys.readouterr().out
    from bilevel import cli

    monkeypatch.setattr(cli, "gradient_errors", lambda *a: (float("nan"), float("nan"), True))
    assert main(args) == 3
    assert "nothing was checked: all 2 steps are kinks" in capsys.readouterr().err


# ----------------------------------------------------------------------------- lower level


def test_cone_program_rejects_an_indefinite_p():
    P = np.array([[1.0, 2.0], [2.0, 1.0]])  # eigenvalues 3, -1: Clarabel said "solved"
    args = (np.zeros(2), -np.eye(2), np.zeros(2), [("nonneg", 2)])
    with pytest.raises(InvalidProgramError, match="smallest eigenvalue is -1") as err:
        ConeProgram(P, *args)
    assert err.value.field == "P"
    with pytest.raises(InvalidProgramError, match=r"P\[1, 1\] = -1"):
        ConeProgram(sp.csc_array(np.diag([1.0, -1.0])), *args)
    big = sp.diags(np.r_[np.ones(1500), -1.0]).tocsc()  # too large for the full check
    with pytest.raises(InvalidProgramError, match=r"P\[1500, 1500\]"):
        ConeProgram(big, np.zeros(1501), sp.csc_array((0, 1501)), np.zeros(0), [])
    rng = np.random.default_rng(0)
    L = rng.normal(size=(6, 3))
    ConeProgram(L @ L.T, np.zeros(6), -np.eye(6), np.zeros(6), [("nonneg", 6)])  # PSD, rank 3


def _backends() -> list[str]:
    from test_backends import ALL  # every installed backend

    return ALL


@pytest.mark.parametrize("name", _backends())
def test_programs_without_constraint_rows(name):
    P = np.array([[2.0, 0.5], [0.5, 1.0]])
    q = np.array([1.0, -1.0])
    program = ConeProgram(P, q, np.zeros((0, 2)), np.zeros(0), [])
    sol = bilevel.solve(program, solver=name)
    if name == "cvxpy:SCS":  # SCS cannot take m = 0: reported with its reason, not raised
        assert sol.status is bilevel.Status.NUMERICAL_ERROR
        assert "m must be a positive integer" in sol.backend_status
        return
    assert sol.solved, (sol, sol.backend_status)
    np.testing.assert_allclose(sol.x, -np.linalg.solve(P, q), atol=1e-10)
    d = bilevel.solution_derivative(program, sol, dq=np.eye(2))
    np.testing.assert_allclose(d.dx, -np.linalg.inv(P), atol=1e-10)
    g = bilevel.solution_adjoint(program, sol, gx=np.ones(2))
    np.testing.assert_allclose(g.dq, -np.linalg.solve(P, np.ones(2)), atol=1e-10)


def test_solver_errors_keep_the_backend_reason():
    # quadprog needs P positive definite; the box step's epigraph variable has no P entry
    dyn = bilevel.make_dynamics({"solver": {"name": "qpsolvers:quadprog"}})
    with pytest.raises(SolverError) as err:
        dyn.step(dyn.x0, np.array([5.0, 0.0]))
    assert "positive definite" in str(err.value) and "qpsolvers:quadprog" in str(err.value)
    assert "positive definite" in err.value.backend_status


def test_solve_rejects_what_is_not_a_program():
    with pytest.raises(InvalidInputError, match="program: must be a bilevel.ConeProgram, got str"):
        bilevel.solve("hello")


# ----------------------------------------------------------------------------- annotated defaults


def test_box_rotation_toml_is_the_schema_with_every_default():
    text = annotated_defaults_toml()
    path = ROOT / "experiments" / "box_rotation.toml"
    assert path.read_text() == text, (
        f"{path} is out of date: python -m bilevel.config > experiments/box_rotation.toml")
    from bilevel.config import tomllib

    data = tomllib.loads(text)
    resolved = resolve({}).to_dict()
    for table, values in resolved.items():
        for key, value in values.items():
            if value is None or (table, key) == ("contact_model", "name"):
                assert f"# {key} = (unset)" in text  # TOML has no null: documented
                continue
            written = data[table][key]
            assert written == (list(value) if isinstance(value, tuple) else value), (table, key)
    # every key carries its description, and bounded keys their range
    assert "# time step h [s], paper; solves fail at 1e-6 s. Range: [1e-4, 1.0]" in text
    assert "gradient_tolerance = 1e-6" in text and "fd_step = 1e-7" in text
    assert "initial_force = 1.0" in text and "yaw_reference = false" in text
    assert resolve(data).to_dict() == resolved


# ----------------------------------------------------------------------------- small CLI items


@pytest.mark.parametrize("argv, needle", [
    (["run", "--address", "tcp://127.0.0.1:1", "--dry-run"], "--address is only used with"),
    (["run", "--workers", "0", "--dry-run"], "--workers: must be an integer >= 1"),
    (["bench", "--backends", "nosuch", "--quick"], "unknown solver 'nosuch'"),
    (["bench", "--backends", ",", "--quick"], "give at least one solver name"),
    (["check-gradients", "--steps", "0"], "--steps: must be an integer >= 1"),
])
def test_small_cli_inputs(argv, needle, capsys):
    assert main(argv) == 2
    assert needle in _one_error(capsys)


def test_config_paths(tmp_path, capsys):
    assert main(["run", str(tmp_path), "--dry-run"]) == 2
    assert "is a directory, not a TOML study file" in _one_error(capsys)
    binary = tmp_path / "bad.toml"
    binary.write_bytes(b"\xff\xfe[study]")
    assert main(["run", str(binary), "--dry-run"]) == 2
    assert "is not UTF-8 text" in _one_error(capsys)


def test_list_into_a_closed_pipe_ends_quietly():
    proc = subprocess.Popen([BILEVEL, "list"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before the first line is written
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 0
    assert "Broken pipe" not in err and "BrokenPipeError" not in err and "Traceback" not in err


# ----------------------------------------------------------------------------- fuzz

SCHEMA_KEYS = {table: list(field.annotation.model_fields) for table, field in
               Config.model_fields.items()}
SCHEMA_KEYS["optimizer"] += list(ILQROptions.model_fields)
DEFAULTS = resolve({}).to_dict()

toml_text = st.text(st.characters(blacklist_categories=("Cs",)), max_size=12)
toml_scalars = st.one_of(
    st.booleans(), st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True), toml_text,
    st.sampled_from(["point", "fdlc", "clarabel", "ilqr", "dynamic", "qpsolvers:osqp",
                     "proxsuite", "../x", ""]),
    st.dates(), st.datetimes(),
)
toml_values = st.recursive(
    toml_scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(toml_text, inner, max_size=3),
    max_leaves=8,
)


def _near(value):
    """Values close to a valid one: the default itself, scaled, or with a changed list."""
    if isinstance(value, bool) or value is None:
        return st.just(value)
    if isinstance(value, (int, float)):
        return st.sampled_from([value, value * 2, value / 2, -value, 0, type(value)(1)])
    if isinstance(value, (list, tuple)):
        return st.lists(st.sampled_from(list(value) or [0.0]), max_size=len(value) + 1)
    return st.just(value)


@st.composite
def toml_documents(draw) -> dict:
    tables = draw(st.lists(st.sampled_from([*SCHEMA_KEYS] * 4 + ["nope"]), max_size=4,
                           unique=True))
    doc = {}
    for table in tables:
        keys = SCHEMA_KEYS.get(table, []) + ["colour"]
        chosen = draw(st.lists(st.sampled_from(keys), max_size=4, unique=True))
        doc[table] = {}
        for key in chosen:
            default = DEFAULTS.get(table, {}).get(key)
            doc[table][key] = draw(_near(default) | toml_values if default is not None
                                   else toml_values)
    return doc


def _toml_string(text: str) -> str:
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml(value) -> str:
    """A small TOML writer for the fuzz documents, independent of bilevel's."""
    import datetime

    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, (datetime.date, datetime.datetime)):
        return value.isoformat()
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return "{" + ", ".join(f"{_toml_string(k)} = {_toml(v)}" for k, v in value.items()) + "}"


OVERRIDE_KEYS = ["study.goals_deg", "task.horizon", "solver.settings.max_iter",
                 "contact_model.n_points", "optimizer.max_iterations", "cost.sdf_weight",
                 "solver.name", "x", "study..name"]


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(doc=toml_documents(),
       overrides=st.lists(st.tuples(st.sampled_from(OVERRIDE_KEYS), toml_values), max_size=1))
def test_fuzz_config_validation_never_raises_a_traceback(doc, overrides, tmp_path_factory,
                                                         capsys):
    """Random TOML study files (schema keys with values near the defaults or of any TOML
    type, unknown tables and keys) and --set values: exit 0 or one error line, never a
    traceback."""
    import tomllib

    text = "\n".join(f"[{table}]\n" + "\n".join(f"{_toml_string(k)} = {_toml(v)}"
                                                  for k, v in keys.items())
                     for table, keys in doc.items())
    tomllib.loads(text)  # the writer above is correct TOML
    folder = tmp_path_factory.mktemp("fuzz")
    path = folder / "study.toml"
    path.write_text(text, encoding="utf-8")
    argv = ["run", str(path), "--dry-run", "--out", str(folder / "out")]
    for key, value in overrides:
        argv += ["--set", f"{key}={_toml(value)}"]
    code = main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert code in (0, 2), err
    if code == 2:
        assert err.startswith("bilevel: error: ") and err.count("\n") == 1, err
