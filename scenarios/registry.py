"""One registry for every pluggable kind: hidden-agent generators, risk models, methods, protocols,
metrics and executor backends.

A ``Registry`` is a ``dict`` of name -> entry (so ``name in R``, ``R[name]`` and ``R.items()`` read
as they always did) with the rules every kind shares:

- a name is a non-empty string (folded to lower case where the kind says so);
- a name (or an alias) is taken once: registering another entry under it raises ``ValueError``, while
  registering the same entry again (a module imported twice) is a no-op;
- ``lookup`` first imports the modules that register the built-in entries, so a caller never has to
  know which module holds what; a module that needs a heavy dependency is imported only when one of
  its names is asked for (``lazy``);
- an unknown name raises ``UnknownName``, listing the known ones. It is a ``KeyError`` (a mapping
  miss) and a ``ValueError`` (a bad config value) at once, so either ``except`` catches it.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable, Iterable, Mapping
from typing import Any, TypeVar

T = TypeVar("T")


def did_you_mean(name: str, known: Iterable[str]) -> str:
    """`` (did you mean 'noap'?)`` for a typo of one of ``known`` (difflib's close matches), else ""."""
    matches = difflib.get_close_matches(str(name).lower(), [str(k) for k in known], n=3, cutoff=0.6)
    if not matches:
        return ""
    return " (did you mean " + " or ".join(repr(m) for m in matches) + "?)"


class UnknownName(KeyError, ValueError):
    """A name no registry entry answers to; its message lists the known names."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class Registry(dict[str, T]):
    """Name -> entry of one pluggable kind.

    Args:
        kind: what the entries are, as an error message names them (``method``, ``metric``, ...).
        modules: modules whose import registers the built-in entries (imported on the first lookup).
        lazy: name -> module that registers it, imported only when that name is asked for.
        casefold: names are case-insensitive (stored lower case).
    """

    def __init__(self, kind: str, *, modules: Iterable[str] = (), lazy: Mapping[str, str] | None = None,
                 casefold: bool = False) -> None:
        super().__init__()
        self.kind = kind
        self.modules = tuple(modules)
        self.lazy = dict(lazy or {})
        self.casefold = casefold
        self.aliases: dict[str, str] = {}

    def key(self, name: str) -> str:
        """``name`` as stored; a name that is not a non-empty string raises ValueError."""
        if not isinstance(name, str) or not name:
            raise ValueError(f"{self.kind} name must be a non-empty string, got {name!r}")
        return name.lower() if self.casefold else name

    def add(self, name: str, entry: T, aliases: Iterable[str] = ()) -> T:
        """Register ``entry`` as ``name`` (and ``aliases``); returns ``entry``."""
        key = self.key(name)
        alias_keys = tuple(self.key(a) for a in aliases)
        clash = [n for n in (key, *alias_keys) if self._holder(n) not in (None, key)]
        if key in self and self[key] != entry:
            clash.insert(0, key)
        if clash:
            raise ValueError(f"{self.kind} {', '.join(map(repr, dict.fromkeys(clash)))} is registered twice")
        self[key] = entry
        self.aliases.update(dict.fromkeys(alias_keys, key))
        return entry

    def decorator(self, name: str, prepare: Callable[[str, Any], T] | None = None,
                  aliases: Iterable[str] = ()) -> Callable[[Any], Any]:
        """A decorator registering what it decorates as ``name``; ``prepare(key, target)`` makes the entry
        (default: the target itself). The decorator returns the target unchanged."""
        key = self.key(name)

        def register(target: Any) -> Any:
            self.add(key, prepare(key, target) if prepare is not None else target, aliases)
            return target

        return register

    def remove(self, name: str) -> None:
        """Forget ``name`` and its aliases (for entries defined in tests or notebooks)."""
        key = self.key(name)
        self.pop(key, None)
        for alias in [a for a, target in self.aliases.items() if target == key]:
            del self.aliases[alias]

    def load(self) -> None:
        """Import the modules that register the built-in entries."""
        for module in self.modules:
            importlib.import_module(module)

    def known(self) -> list[str]:
        """Every name ``lookup`` accepts: names, aliases and the lazily imported names."""
        self.load()
        return sorted(set(self) | set(self.aliases) | set(self.lazy))

    def lookup(self, name: str) -> T:
        """The entry of ``name`` (or of an alias of it); an unknown name raises ``UnknownName``."""
        key = self.key(name)
        if key not in self and key not in self.aliases:
            self.load()
            if key in self.lazy and key not in self:
                importlib.import_module(self.lazy[key])
        key = self.aliases.get(key, key)
        if key not in self:
            known = self.known()
            raise UnknownName(f"unknown {self.kind} {name!r}{did_you_mean(name, known)}; known: {', '.join(known)}")
        return dict.__getitem__(self, key)

    def __missing__(self, name: str) -> T:
        return self.lookup(name)

    def _holder(self, name: str) -> str | None:
        """The canonical name that ``name`` is taken by, if any."""
        if name in self.aliases:
            return self.aliases[name]
        return name if name in self else None
