"""The protocols an episode can run under, by name (``open_loop``, ``closed_loop``), and their parts.

Both run the one episode loop of ``sim.protocols.episode`` in their own world: ``open_loop`` (the log
replay) and ``closed_loop`` (SUMO); ``hidden_agents`` is the one seeded choice of generated hidden agents
they share.

A protocol is a function ``(scenario, planner, seed, config) -> (EpisodeLog, EgoSetup, extra row columns)``
registered with ``@register_protocol``; the runner knows protocols only through this registry. Every protocol
observes through ``sim.planning.perception.perceive``, so methods see the same thing under each. To add one:
write its module, register its function, and add the module to ``BUILTIN_PROTOCOLS``.

A protocol also says what an episode seed drives under a run config (``seed_drives``): a run with
several seeds is refused for a protocol where the seed drives nothing, since its episodes would
repeat identical work. A protocol that ``writes_outputs`` receives a per-episode directory
(``out_dir``) for files a person can look at (SUMO output, replay configs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from scenarios.registry import Registry

BUILTIN_PROTOCOLS = ("sim.protocols.open_loop", "sim.protocols.closed_loop")

ProtocolFn = Callable[..., Any]  # (scenario, planner, seed, run_config) -> (EpisodeLog, EgoSetup, dict)


@dataclass(frozen=True)
class Protocol:
    """A registered protocol: its canonical name, its short aliases, its episode function."""

    name: str
    aliases: tuple[str, ...]
    run: ProtocolFn
    description: str
    seed_drives: Callable[[Any], tuple[str, ...]] | None = None
    writes_outputs: bool = False
    isolated: bool = False

    def seeded_by(self, config: Any) -> tuple[str, ...]:
        """What an episode seed drives under run config ``config`` (empty: nothing)."""
        return tuple(self.seed_drives(config)) if self.seed_drives is not None else ()


PROTOCOLS: Registry[Protocol] = Registry("protocol", modules=BUILTIN_PROTOCOLS)


def register_protocol(name: str, aliases: tuple[str, ...] = (), description: str = "",
                      seed_drives: Callable[[Any], tuple[str, ...]] | None = None,
                      writes_outputs: bool = False, isolated: bool = False) -> Callable[[ProtocolFn], ProtocolFn]:
    """Function decorator: run episodes of protocol ``name`` (also reachable by ``aliases``).

    ``seed_drives(run_config)`` names what the seed drives; ``writes_outputs`` passes ``out_dir``;
    ``isolated`` runs its episodes in a worker process even with one worker (native code that may
    crash the process, such as libsumo: a crash then costs one failed row).
    """

    def entry(key: str, fn: ProtocolFn) -> Protocol:
        return Protocol(key, tuple(aliases), fn, description or (fn.__doc__ or "").strip().split("\n")[0],
                        seed_drives, writes_outputs, isolated)

    return PROTOCOLS.decorator(name, entry, aliases)


def known_protocols() -> list[str]:
    """Every accepted name: canonical names and aliases."""
    return PROTOCOLS.known()


def get_protocol(name: str) -> Protocol:
    """The protocol called ``name`` (or one of its aliases); unknown names raise ValueError listing the known."""
    return PROTOCOLS.lookup(name)
