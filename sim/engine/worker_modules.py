"""What an episode's worker imports before its first episode, so that no worker pays for it inside one.

The local pool's forkserver imports ``sim.engine.preload``, which calls ``load`` (``sim.engine.sweep.make_engine``'s
and ``riskmap run``'s preload: once, and every worker forks with it loaded); a Ray worker calls ``load`` in its
warm-up task (``sim.engine.sweep.warm_worker``). ``load`` imports ``MODULES`` (the runner, both protocols, the
network converter: 0.5-1 s on the project's machine), libsumo (0.4 s; ``sim.sumo`` imports it on first use,
after setting ``SUMO_HOME``) and the step's compiled kernels (``scenarios.geometry.compiled_kernels``: 0.7-1.4 s
from numba's cache; a process that runs episodes itself loads them at its first step); ``TORCH_MODULES``
(``learned_modules``, where a method runs a learned model) are what
a learned model's first forward pass would import: torch, and the sympy that ``torch.nn.functional`` pulls in
through ``torch.fx`` (0.8 s). A module that is not installed is skipped: its episodes fail with the import error,
as they would without this. This module imports nothing heavy itself: the driver reads its lists.

``load(after_fork=True)``, each worker's warm-up (``warm_worker``, while the driver plans), adds
``AFTER_FORK_MODULES``: what the first row imports, pandas and pyarrow's Parquet writer (each row and its steps are
encoded in the worker, ``results.store.encode_episode``), 0.4-0.6 s that a worker paid inside its first chunk. They
stay out of the forkserver: pandas imports pyarrow, whose library starts jemalloc's background thread when loaded,
and the forkserver, which forks every worker, stays one thread.
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Iterable

MODULES = ("sim.engine.runner", "sim.engine.sweep", "sim.protocols.open_loop", "sim.protocols.closed_loop",
           "networks.convert", "scipy.spatial")  # scipy.spatial: the track matching's and the path's KD-trees
AFTER_FORK_MODULES = ("pandas", "pyarrow.parquet", "pyarrow.pandas_compat", "pandas.io.parquet")
TORCH_MODULES = ("torch", "torch.fx.experimental.symbolic_shapes", "risk.learned")


def learned_modules(methods: Iterable[str]) -> tuple[str, ...]:
    """``TORCH_MODULES`` when a method of ``methods`` has a learned risk model and torch is installed, else ()."""
    import importlib.util

    from risk.models import RISK_MODELS
    from sim.planning.methods import PLANNERS

    learned = False
    for method in methods:
        with contextlib.suppress(KeyError):
            model = RISK_MODELS.lookup(PLANNERS.lookup(method).risk_model_name)
            learned = learned or getattr(model, "checkpoint_name", "") != ""
    return TORCH_MODULES if learned and importlib.util.find_spec("torch") is not None else ()


def load(modules: Iterable[str] = (), after_fork: bool = False) -> None:
    """Import ``MODULES``, libsumo and ``modules`` (each one that is installed), and ``AFTER_FORK_MODULES`` with
    ``after_fork`` (in a worker, never in the forkserver)."""
    for name in (*MODULES, *modules, *(AFTER_FORK_MODULES if after_fork else ())):
        with contextlib.suppress(ImportError):
            importlib.import_module(name)
    with contextlib.suppress(ImportError):
        from sim.sumo import _libsumo

        _libsumo()
    from scenarios.geometry import compiled_kernels

    compiled_kernels()  # the step's numba kernels compiled or loaded from their cache once, before any fork

