"""Name -> plugin registries, shared by contact models, solver backends, optimizers and tasks.

Built-in plugins register at import time; third-party packages add theirs through an
``importlib.metadata`` entry-point group (for example ``bilevel.contact_models``). The group
is scanned (metadata only, nothing imported) the first time a registry is queried, and a
plugin is imported only when it is asked for by name (or by :meth:`Registry.entries`, which
``bilevel list`` uses). So that one broken third-party package cannot break the rest:

* a plugin whose import fails, or whose object the registry's ``check`` rejects (e.g. a
  contact model that is not a ``ContactModel``), is recorded as broken; only asking for that
  name raises :class:`~bilevel.errors.BrokenPluginError`, whose message names the
  distribution, the entry point and the reason. :meth:`Registry.broken` lists them.
* a plugin named like a built-in is ignored (the built-in wins), reported once with a
  :class:`~bilevel.errors.PluginWarning` and listed by :meth:`Registry.shadowed`.
* a name declared by two distributions is broken (ambiguous) until one is removed.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Generic, TypeVar

from bilevel.errors import BrokenPluginError, PluginNotFound, PluginWarning

T = TypeVar("T")

BUILT_IN = "built-in"


@dataclass(frozen=True)
class Entry(Generic[T]):
    """One registered plugin: its name, the object, and where it came from.

    ``source`` is ``"built-in"`` or ``"<distribution> <version>"``; ``entry_point`` is
    ``"name = module:attr"`` for plugins; ``error`` (broken plugins) says why it cannot be
    used, and then ``obj`` is None.
    """

    name: str
    obj: T | None
    source: str
    entry_point: str = ""
    error: str = ""

    @property
    def broken(self) -> bool:
        return bool(self.error)

    def describe(self) -> str:
        """``source`` plus, for plugins, the entry point: for messages and ``bilevel list``."""
        if not self.entry_point:
            return self.source
        return f"distribution {self.source}, entry point '{self.entry_point}'"


def _source(ep: metadata.EntryPoint) -> str:
    dist = getattr(ep, "dist", None)
    return f"{dist.name} {dist.version}" if dist is not None else "(unknown distribution)"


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
    check : callable, optional
        ``check(obj) -> reason or None``: why a loaded plugin object cannot be used (e.g.
        "is not a ContactModel subclass"), or None when it can. Applied to entry points and
        to :meth:`register`.
    """

    def __init__(
        self,
        kind: str,
        group: str | None = None,
        error: Callable[[str, list[str]], Exception] | None = None,
        check: Callable[[Any], str | None] | None = None,
    ):
        self.kind = kind
        self.group = group
        self._error = error or (lambda name, avail: PluginNotFound(kind, name, avail))
        self._check = check
        self._entries: dict[str, Entry[T]] = {}
        self._reset_plugins()

    def _reset_plugins(self) -> None:
        self._scanned = False
        self._pending: dict[str, tuple[metadata.EntryPoint, str]] = {}  # not imported yet
        self._broken: dict[str, Entry[T]] = {}
        self._shadowed: list[Entry[T]] = []

    def register(self, name: str, obj: T, source: str = BUILT_IN) -> T:
        """Register ``obj`` under ``name``; a second registration of a name replaces it.

        Raises
        ------
        ValueError
            Empty name, or ``obj`` rejected by the registry's ``check``.
        """
        if not isinstance(name, str) or not name:
            raise ValueError(f"{self.kind} name must be a non-empty string, got {name!r}")
        reason = self._check(obj) if self._check is not None else None
        if reason:
            raise ValueError(f"{self.kind} {name!r} {reason}")
        self._entries[name] = Entry(name, obj, source)
        self._broken.pop(name, None)
        self._pending.pop(name, None)
        return obj

    # ------------------------------------------------------------------ entry points
    def _scan(self) -> None:
        """Read the group's entry points (metadata only: nothing is imported here)."""
        if self._scanned or self.group is None:
            return
        self._scanned = True
        try:
            found = list(metadata.entry_points(group=self.group))
        except Exception as exc:  # noqa: BLE001 - a corrupt installed distribution
            warnings.warn(f"cannot read the {self.group!r} entry points: {exc}", PluginWarning,
                          stacklevel=3)
            return
        for ep in found:
            source = _source(ep)
            label = f"{ep.name} = {ep.value}"
            built_in = self._entries.get(ep.name)
            if built_in is not None and built_in.source == BUILT_IN:
                entry = Entry(ep.name, None, source, label,
                              f"ignored: the name of a built-in {self.kind}")
                self._shadowed.append(entry)
                warnings.warn(f"{self.kind} plugin {entry.describe()} is ignored: "
                              f"{ep.name!r} is the name of a built-in {self.kind}",
                              PluginWarning, stacklevel=3)
            elif ep.name in self._pending or ep.name in self._broken:
                if ep.name in self._pending:
                    first_ep, first_source = self._pending.pop(ep.name)
                    first = f"{first_source} ('{first_ep.name} = {first_ep.value}')"
                else:
                    first = self._broken[ep.name].describe()
                self._broken[ep.name] = Entry(
                    ep.name, None, source, label,
                    f"is declared by more than one distribution: {first} and {source} "
                    f"('{label}'); uninstall one of them")
            elif ep.name not in self._entries:
                self._pending[ep.name] = (ep, source)

    def _load(self, name: str) -> None:
        """Import the pending plugin ``name``; a failure makes it broken, never raises."""
        ep, source = self._pending.pop(name)
        label = f"{ep.name} = {ep.value}"
        try:
            obj = ep.load()
        except Exception as exc:  # noqa: BLE001 - any failure of third-party code
            self._broken[name] = Entry(name, None, source, label,
                                       f"cannot be loaded: {type(exc).__name__}: {exc}")
            return
        reason = self._check(obj) if self._check is not None else None
        if reason:
            self._broken[name] = Entry(name, None, source, label, reason)
            return
        self._entries[name] = Entry(name, obj, source, label)

    def reload(self) -> None:
        """Forget loaded entry points and scan the group again (after installing a plugin)."""
        self._entries = {k: e for k, e in self._entries.items() if e.source == BUILT_IN}
        self._reset_plugins()

    # ------------------------------------------------------------------ queries
    def get(self, name: str) -> T:
        """Return the plugin registered as ``name``.

        Raises
        ------
        BrokenPluginError
            ``name`` is a plugin that cannot be loaded or used (the message names the
            distribution, the entry point and the reason).
        PluginNotFound (or the registry's error)
            No plugin of that name.
        """
        self._scan()
        if name in self._pending:
            self._load(name)
        entry = self._entries.get(name)
        if entry is not None:
            return entry.obj  # type: ignore[return-value]
        broken = self._broken.get(name)
        if broken is not None:
            raise BrokenPluginError(self.kind, name, broken.describe(), broken.error,
                                    self.names())
        raise self._error(name, self.names())

    def names(self) -> list[str]:
        """Registered names, built-in and plugins (plugins not yet imported included; broken
        ones left out)."""
        self._scan()
        return sorted(set(self._entries) | set(self._pending))

    def entries(self) -> list[Entry[T]]:
        """The usable plugins; imports every pending one (broken ones go to :meth:`broken`)."""
        self._scan()
        for name in list(self._pending):
            self._load(name)
        return [self._entries[k] for k in sorted(self._entries)]

    def broken(self) -> list[Entry[T]]:
        """Plugins that cannot be used, with the reason (after :meth:`entries`: all of them)."""
        self._scan()
        return [self._broken[k] for k in sorted(self._broken)]

    def shadowed(self) -> list[Entry[T]]:
        """Plugins ignored because a built-in has their name."""
        self._scan()
        return list(self._shadowed)

    def __contains__(self, name: object) -> bool:
        self._scan()
        return name in self._entries or name in self._pending

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {self.names()!r})"


def describe(registry: Registry[Any]) -> list[tuple[str, str]]:
    """``[(name, source), ...]`` for ``bilevel list``."""
    return [(e.name, e.source) for e in registry.entries()]
