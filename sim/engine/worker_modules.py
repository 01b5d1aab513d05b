"""What a sweep's worker imports before its first episode, so that no worker pays for it inside one.

The local pool's forkserver imports this module (``sim.engine.sweep.make_engine``'s preload: once, and every worker
forks with it loaded); a Ray worker imports it in its warm-up task (``sim.engine.sweep.warm_worker``). Importing it
imports ``MODULES`` (the runner, both protocols, the network converter: 0.5-1 s on the project's machine) and libsumo
(0.4 s; ``sim.sumo`` imports it on first use, after setting ``SUMO_HOME``); ``TORCH_MODULES`` are what a learned
model's first forward pass would import (torch, and the sympy that ``torch.nn.functional`` pulls in through
``torch.fx``: 0.8 s), loaded by ``load`` where a sweep runs a learned model. A module that is not installed is
skipped: its episodes fail with the import error, as they would without this.
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Iterable

MODULES = ("sim.engine.runner", "sim.engine.sweep", "sim.protocols.open_loop", "sim.protocols.closed_loop",
           "networks.convert")
TORCH_MODULES = ("torch", "torch.fx.experimental.symbolic_shapes", "risk.learned")


def load(modules: Iterable[str] = ()) -> None:
    """Import ``MODULES``, libsumo and ``modules`` (each one that is installed)."""
    for name in (*MODULES, *modules):
        with contextlib.suppress(ImportError):
            importlib.import_module(name)
    with contextlib.suppress(ImportError):
        from sim.sumo import _libsumo

        _libsumo()


load()
