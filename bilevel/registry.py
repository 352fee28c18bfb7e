"""Name -> plugin registries, shared by contact models, solver backends and optimizers.

Built-in plugins register at import time; third-party packages add theirs through an
``importlib.metadata`` entry-point group (for example ``bilevel.contact_models``), loaded
lazily the first time a registry is queried.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Generic, TypeVar

from bilevel.errors import PluginNotFound

T = TypeVar("T")


@dataclass(frozen=True)
class Entry(Generic[T]):
    """One registered plugin: its name, the object, and where it came from."""

    name: str
    obj: T
    source: str  # "built-in" or "<distribution> <version>"


class Registry(Generic[T]):
    """A registry of named plugins with entry-point discovery.

    Parameters
    ----------
    kind : str
        Human-readable kind used in error messages ("contact model", "optimizer", ...).
    group : str or None
        Entry-point group scanned for third-party plugins.
    error : callable, optional
        Factory ``error(name, available) -> Exception`` for unknown names.
    """

    def __init__(
        self,
        kind: str,
        group: str | None = None,
        error: Callable[[str, list[str]], Exception] | None = None,
    ):
        self.kind = kind
        self.group = group
        self._entries: dict[str, Entry[T]] = {}
        self._error = error or (lambda name, avail: PluginNotFound(kind, name, avail))
        self._entry_points_loaded = False

    def register(self, name: str, obj: T, source: str = "built-in") -> T:
        """Register ``obj`` under ``name``; a second registration of a name replaces it."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"{self.kind} name must be a non-empty string, got {name!r}")
        self._entries[name] = Entry(name, obj, source)
        return obj

    def _load_entry_points(self) -> None:
        if self._entry_points_loaded or self.group is None:
            return
        self._entry_points_loaded = True
        for ep in metadata.entry_points(group=self.group):
            if ep.name in self._entries:
                continue
            obj = ep.load()
            dist = getattr(ep, "dist", None)
            source = f"{dist.name} {dist.version}" if dist is not None else ep.value
            self._entries[ep.name] = Entry(ep.name, obj, source)

    def reload(self) -> None:
        """Forget loaded entry points and scan the group again (after installing a plugin)."""
        self._entries = {k: e for k, e in self._entries.items() if e.source == "built-in"}
        self._entry_points_loaded = False

    def get(self, name: str) -> T:
        """Return the plugin registered as ``name`` or raise the registry's lookup error."""
        self._load_entry_points()
        try:
            return self._entries[name].obj
        except KeyError:
            raise self._error(name, self.names()) from None

    def names(self) -> list[str]:
        self._load_entry_points()
        return sorted(self._entries)

    def entries(self) -> list[Entry[T]]:
        self._load_entry_points()
        return [self._entries[k] for k in sorted(self._entries)]

    def __contains__(self, name: object) -> bool:
        self._load_entry_points()
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {self.names()!r})"


def describe(registry: Registry[Any]) -> list[tuple[str, str]]:
    """``[(name, source), ...]`` for ``bilevel list``."""
    return [(e.name, e.source) for e in registry.entries()]
