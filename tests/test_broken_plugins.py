"""Broken third-party plugins, installed as real distributions (a module and a .dist-info
with entry_points.txt in a temporary site directory): each fails only when it is asked for,
with an error naming its distribution and entry point; `bilevel list` shows it."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import pytest

import contact_models
from bilevel import BrokenPluginError, ConfigError
from bilevel.cli import main
from bilevel.config import resolve
from bilevel.dynamics import make_dynamics
from bilevel.errors import PluginWarning

BILEVEL = str(Path(sys.executable).with_name("bilevel"))

# the shadowing plugin warns on every registry scan; the first test checks that warning
pytestmark = pytest.mark.filterwarnings("ignore::bilevel.errors.PluginWarning")

MODULE = textwrap.dedent(
    '''
    from contact_models.point import PointContact


    def not_a_model():
        """A function where a ContactModel subclass belongs."""


    class Shadow(PointContact):
        """A valid model that takes the name of a built-in."""
    '''
)

#: (distribution, version, entry-point lines of group bilevel.contact_models)
DISTRIBUTIONS = [
    ("broken-plugins", "0.1", ["missing = no_such_module_xyz:Thing",
                               "notamodel = tiny_broken_plugins:not_a_model",
                               "point = tiny_broken_plugins:Shadow",
                               "twice = tiny_broken_plugins:Shadow"]),
    ("other-plugins", "2.0", ["twice = tiny_broken_plugins:Shadow"]),
]


def _install(site: Path) -> Path:
    site.mkdir()
    (site / "tiny_broken_plugins.py").write_text(MODULE)
    for name, version, lines in DISTRIBUTIONS:
        info = site / f"{name.replace('-', '_')}-{version}.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: "
                                       f"{version}\n")
        (info / "entry_points.txt").write_text("[bilevel.contact_models]\n" + "\n".join(lines)
                                               + "\n")
    return site


@pytest.fixture
def broken(tmp_path, monkeypatch):
    site = _install(tmp_path / "site")
    monkeypatch.syspath_prepend(str(site))
    contact_models.registry.reload()
    yield site
    monkeypatch.delitem(sys.modules, "tiny_broken_plugins", raising=False)
    contact_models.registry.reload()


def test_built_in_models_work_next_to_broken_plugins(broken, tmp_path, capsys):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dyn = make_dynamics({})
        assert dyn.n_points == 1
    # the shadowing plugin is reported, and the built-in wins
    assert any(issubclass(w.category, PluginWarning) and "broken-plugins 0.1" in str(w.message)
               and "'point' is the name of a built-in" in str(w.message) for w in caught)
    assert contact_models.get_contact_model_class("point") is contact_models.PointContact
    assert make_dynamics({"contact_model": {"name": "fdlc"}}).n_points == 2
    study = tmp_path / "tiny.toml"
    study.write_text("[study]\ngoals_deg = [5.0]\n[task]\nhorizon = 3\n[optimizer]\n"
                     "kappa_schedule = [1e-3]\nfriction_smoothing_schedule = [0.0]\n"
                     "max_iterations = 2\n")
    assert main(["run", str(study), "--out", str(tmp_path / "out"), "--no-figures"]) == 0
    assert main(["check-gradients", str(study), "--steps", "1",
                 "--set", "study.contact_models=['point']"]) == 0
    assert "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize("name, reason", [
    ("missing", "cannot be loaded: ModuleNotFoundError: No module named 'no_such_module_xyz'"),
    ("notamodel", "is not a contact_models.base.ContactModel subclass (got <function"),
    ("twice", "is declared by more than one distribution: "),
])
def test_a_broken_plugin_fails_when_asked_for_naming_distribution(broken, name, reason):
    with pytest.raises(BrokenPluginError) as err:
        contact_models.get_contact_model_class(name)
    message = str(err.value)
    assert reason in message
    assert "distribution" in message and "entry point" in message
    assert "broken-plugins 0.1" in message and f"'{name} = " in message
    if name == "twice":
        assert "other-plugins 2.0" in message
    with pytest.raises(ConfigError) as config_err:
        resolve({"contact_model": {"name": name}})
    assert config_err.value.field == "contact_model.name" and reason in str(config_err.value)
    assert name in {e.name for e in contact_models.registry.broken()}


def test_bilevel_list_shows_broken_and_shadowing_plugins(broken):
    env = {**os.environ, "PYTHONPATH": str(broken)}
    result = subprocess.run([BILEVEL, "list"], capture_output=True, text=True, env=env,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()

    def line(start: str) -> str:
        found = [x for x in lines if x.strip().startswith(start)]
        assert found, result.stdout
        return found[0]

    assert "ModuleNotFoundError" in line("missing") and "BROKEN" in line("missing")
    assert "broken-plugins 0.1" in line("missing")
    assert "is not a contact_models.base.ContactModel subclass" in line("notamodel")
    assert "more than one distribution" in line("twice") and "other-plugins 2.0" in line("twice")
    shadow = [x for x in lines if x.strip().startswith("point") and "IGNORED" in x]
    assert shadow and "has the name of a built-in" in shadow[0]
    assert any(x.strip().startswith("point") and x.strip().endswith("built-in") for x in lines)
    assert "Traceback" not in result.stderr
    warning = [x for x in result.stderr.splitlines() if x]
    assert warning == [x for x in warning if x.startswith("bilevel: warning: ")], result.stderr
