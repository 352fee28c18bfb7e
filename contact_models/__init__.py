"""Contact-model plugins, registered by name.

Built in: ``point`` (one pusher point) and ``fdlc`` (Force-Distributed Line Contact with
N >= 2 points). A third-party package adds its own model without editing this repository
by declaring an entry point in the ``bilevel.contact_models`` group::

    [project.entry-points."bilevel.contact_models"]
    my_model = "my_package.module:MyContactModel"

where ``MyContactModel`` subclasses :class:`contact_models.base.ContactModel` and
implements ``from_config(table)``. A plugin that cannot be imported or is not such a class
fails only when its name is used (see :mod:`bilevel.registry`); ``bilevel list`` shows it
as broken.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from bilevel.errors import PluginNotFound
from bilevel.registry import Registry
from contact_models.base import ConeRows, ContactModel, Coupling, PointGeometry
from contact_models.fdlc import FDLC
from contact_models.point import PointContact

__all__ = [
    "FDLC",
    "ConeRows",
    "ContactModel",
    "Coupling",
    "PointContact",
    "PointGeometry",
    "get_contact_model_class",
    "make_contact_model",
    "registry",
]


def _check_model_class(obj: object) -> str | None:
    """Why ``obj`` cannot be a contact-model plugin (None: it can)."""
    if isinstance(obj, type) and issubclass(obj, ContactModel):
        return None
    return f"is not a contact_models.base.ContactModel subclass (got {obj!r})"


registry: Registry[type[ContactModel]] = Registry(
    "contact model",
    "bilevel.contact_models",
    lambda name, avail: PluginNotFound("contact model", name, avail),
    check=_check_model_class,
)
registry.register("point", PointContact)
registry.register("fdlc", FDLC)


def get_contact_model_class(name: str) -> type[ContactModel]:
    """The class registered as ``name``; an unknown name lists the registered ones, a broken
    plugin raises :class:`~bilevel.errors.BrokenPluginError` naming its distribution."""
    return registry.get(name)


def make_contact_model(name: str, table: Mapping[str, Any] | None = None) -> ContactModel:
    """Build the model ``name`` from a ``[contact_model]`` config table."""
    cls = get_contact_model_class(name)
    model = cls.from_config(dict(table or {}))
    if not isinstance(model, ContactModel):
        raise TypeError(f"contact model {name!r} did not build a ContactModel: {model!r}")
    return model
