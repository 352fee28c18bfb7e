"""A third-party contact model, installed as a real distribution, found by entry points."""

import textwrap

import numpy as np
import pytest

import contact_models
from bilevel import ConfigError, PluginNotFound
from bilevel.dynamics import make_dynamics

PLUGIN_MODULE = textwrap.dedent(
    '''
    import numpy as np
    from contact_models.base import ContactModel


    class Comb(ContactModel):
        """N independent points at a fixed spacing (no springs)."""

        name = "comb"
        parameters = ("n_points", "spacing")

        def __init__(self, n_points=3, spacing=0.002):
            super().__init__(n_points, (n_points - 1) * spacing)

        @classmethod
        def from_config(cls, table):
            return cls(int(table.get("n_points", 3)), float(table.get("spacing", 0.002)))
    '''
)


@pytest.fixture
def installed_plugin(tmp_path, monkeypatch):
    """Write a distribution (module + .dist-info with entry_points.txt) onto sys.path."""
    (tmp_path / "tiny_comb_plugin.py").write_text(PLUGIN_MODULE)
    info = tmp_path / "tiny_comb_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: tiny-comb-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[bilevel.contact_models]\ncomb = tiny_comb_plugin:Comb\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    contact_models.registry.reload()
    yield
    monkeypatch.delitem(__import__("sys").modules, "tiny_comb_plugin", raising=False)
    contact_models.registry.reload()


def test_entry_point_plugin_is_discovered_and_simulates(installed_plugin):
    names = contact_models.registry.names()
    assert {"point", "fdlc", "comb"} <= set(names)
    source = {e.name: e.source for e in contact_models.registry.entries()}
    assert source["comb"] == "tiny-comb-plugin 0.1"
    assert source["point"] == "built-in"
    dyn = make_dynamics({"contact_model": {"name": "comb", "n_points": 3, "spacing": 0.002}})
    assert dyn.n_points == 3 and dyn.nu == 6
    np.testing.assert_allclose(dyn.points(dyn.x0)[:, 1], [-0.002, 0.0, 0.002])
    u = np.array([30.0, 0.0, 0.0, 0.0, 30.0, 0.0])  # push on the two outer points only
    x_next = dyn.step(dyn.x0, u)
    assert np.all(np.isfinite(x_next)) and abs(x_next[0]) < 1e-10
    forces = dyn.contact_forces(dyn.x0, u)
    np.testing.assert_allclose(forces[:, 0], [30.0, 0.0, 30.0], atol=1e-6)
    # the plugin's own parameter is accepted only because the plugin declares it
    with pytest.raises(ConfigError, match="contact_model.colour"):
        make_dynamics({"contact_model": {"name": "comb", "colour": 1}})


def test_without_the_plugin_the_name_is_unknown_and_lists_the_registered():
    contact_models.registry.reload()
    with pytest.raises(PluginNotFound) as err:
        contact_models.get_contact_model_class("comb")
    assert "point" in str(err.value) and "fdlc" in str(err.value)
    with pytest.raises(ConfigError, match="contact_model.name"):
        make_dynamics({"contact_model": {"name": "comb"}})
