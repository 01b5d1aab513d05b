"""The protocols an episode can run under, by name (``open_loop`` today; ``closed_loop`` next).

A protocol is a function ``(scenario, planner, seed, config) -> (EpisodeLog, EgoSetup)`` registered
with ``@register_protocol``; the runner knows protocols only through this registry. Every protocol
observes through ``sim.perception.perceive``, so methods see the same thing under each. To add one:
write its module, register its function, and add the module to ``BUILTIN_PROTOCOLS``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

BUILTIN_PROTOCOLS = ("sim.open_loop",)

ProtocolFn = Callable[..., Any]  # (scenario, planner, seed, run_config) -> (EpisodeLog, EgoSetup)


@dataclass(frozen=True)
class Protocol:
    """A registered protocol: its canonical name, its short aliases, its episode function."""

    name: str
    aliases: tuple[str, ...]
    run: ProtocolFn
    description: str


PROTOCOLS: dict[str, Protocol] = {}


def register_protocol(name: str, aliases: tuple[str, ...] = (), description: str = "") -> Callable[[ProtocolFn],
                                                                                                   ProtocolFn]:
    """Function decorator: run episodes of protocol ``name`` (also reachable by ``aliases``)."""

    def decorator(fn: ProtocolFn) -> ProtocolFn:
        taken = {n for p in PROTOCOLS.values() for n in (p.name, *p.aliases)}
        clash = sorted(taken & {name, *aliases})
        if clash:
            raise ValueError(f"protocol name(s) {clash} registered twice")
        PROTOCOLS[name] = Protocol(name, tuple(aliases), fn, description or (fn.__doc__ or "").strip().split("\n")[0])
        return fn

    return decorator


def _load_builtins() -> None:
    for module in BUILTIN_PROTOCOLS:
        importlib.import_module(module)


def known_protocols() -> list[str]:
    """Every accepted name: canonical names and aliases."""
    _load_builtins()
    return sorted(n for p in PROTOCOLS.values() for n in (p.name, *p.aliases))


def get_protocol(name: str) -> Protocol:
    """The protocol called ``name`` (or one of its aliases); unknown names raise ValueError listing the known."""
    _load_builtins()
    for protocol in PROTOCOLS.values():
        if name == protocol.name or name in protocol.aliases:
            return protocol
    raise ValueError(f"unknown protocol {name!r}; known: {', '.join(known_protocols())}")
