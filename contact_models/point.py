"""Point contact: one pusher point (the paper's N_p = 1)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from contact_models.base import ContactModel


class PointContact(ContactModel):
    """A single pusher point with Anitescu's friction cone; no coupling."""

    name = "point"
    parameters = ()

    def __init__(self) -> None:
        super().__init__(n_points=1, width=0.0)

    @classmethod
    def from_config(cls, table: Mapping[str, Any]) -> PointContact:
        return cls()
