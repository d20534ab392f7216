"""Named registries of pluggable parts, one per kind, extended by Python entry points.

A third-party distribution adds a part by declaring an entry point in group ``lfplatform.<kind>``
(for example ``lfplatform.fusion``) whose name is the part's name and whose value is the class.
Entry points are loaded lazily: only when a registry is first asked for a name it does not hold.
"""

from __future__ import annotations

import warnings
from importlib import import_module
from importlib.metadata import entry_points
from typing import Any, Callable, Iterator

from lfplatform.errors import UserError


class RegistryError(UserError, KeyError):
    """Unknown or duplicate name; its message is one line meant for the user."""

    def __str__(self) -> str:  # KeyError quotes its message; we want it plain
        return str(self.args[0])


class Registry:
    """Maps names to objects (classes or factories) of one kind."""

    def __init__(self, kind: str, builtin_module: str | None = None) -> None:
        self.kind = kind
        self._builtin_module = builtin_module
        self._objects: dict[str, Any] = {}
        self._origins: dict[str, str] = {}
        self._entry_points_loaded = False

    def register(self, name: str, origin: str = "builtin") -> Callable[[Any], Any]:
        """Decorator: ``@FUSION.register("proposed")``. A name may be registered once."""

        def decorator(obj: Any) -> Any:
            self.add(name, obj, origin)
            return obj

        return decorator

    def add(self, name: str, obj: Any, origin: str = "builtin") -> None:
        if name in self._objects:
            raise RegistryError(
                f"{self.kind} '{name}' is already registered (by {self._origins[name]}); pick another name"
            )
        self._objects[name] = obj
        self._origins[name] = origin

    def _load_entry_points(self) -> None:
        if self._entry_points_loaded:
            return
        self._entry_points_loaded = True
        if self._builtin_module is not None:
            import_module(self._builtin_module)  # its decorators register the builtin parts
        for ep in entry_points(group=f"lfplatform.{self.kind}"):
            origin = ep.dist.name if ep.dist is not None else ep.value
            if ep.name in self._objects:
                if self._origins[ep.name] != origin:  # the same distribution seen twice on sys.path is no conflict
                    warnings.warn(f"lfplatform: ignoring {self.kind} plugin '{ep.name}' from {origin}: the name is "
                                  f"already registered by {self._origins[ep.name]}; rename the entry point")
                continue
            try:
                obj = ep.load()
            except Exception as err:  # a broken third-party plugin must not take the platform down
                warnings.warn(f"lfplatform: skipping {self.kind} plugin '{ep.name}' from {origin}: {err}")
                continue
            self.add(ep.name, obj, origin)

    def get(self, name: str) -> Any:
        if name not in self._objects:
            self._load_entry_points()
        if name not in self._objects:
            raise RegistryError(
                f"unknown {self.kind} '{name}'; available: {', '.join(self.names()) or '(none)'}"
            )
        return self._objects[name]

    def names(self) -> list[str]:
        self._load_entry_points()
        return sorted(self._objects)

    def origin(self, name: str) -> str:
        self.get(name)
        return self._origins[name]

    def __contains__(self, name: str) -> bool:
        return name in self.names()

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())


FUSION = Registry("fusion", "lfplatform.model.fusion")
CURRICULUM = Registry("curriculum", "lfplatform.curriculum")
HEAD = Registry("head", "lfplatform.model.heads")
SOURCE = Registry("source", "lfplatform.sources")

REGISTRIES: dict[str, Registry] = {r.kind: r for r in (FUSION, CURRICULUM, HEAD, SOURCE)}
