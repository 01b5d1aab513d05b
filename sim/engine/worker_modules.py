"""What an episode's worker imports before its first episode, so that no worker pays for it inside one.

The local pool's forkserver imports ``sim.engine.preload``, which calls ``load`` (``sim.engine.sweep.make_engine``'s
and ``riskmap run``'s preload: once, and every worker forks with it loaded); a Ray worker calls ``load`` in its
warm-up task (``sim.engine.sweep.warm_worker``). ``load`` imports ``MODULES`` (the runner, both protocols, the
network converter: 0.5-1 s on the project's machine), libsumo (0.4 s; ``sim.sumo`` imports it on first use,
after setting ``SUMO_HOME``) and the step's compiled kernels (``scenarios.geometry.compiled_kernels``: 0.7-1.4 s
from numba's cache; a process that runs episodes itself loads them at its first step), and ``FIRST_ROW_MODULES``:
what the first row imports where the runner's import does not, pandas and pyarrow's Parquet writer (each row and
its steps are encoded in the worker, ``results.store.encode_episode``) and scipy's KD-trees (track matching, the
path's nearest point), 0.4-0.6 s that each worker paid inside its first chunk (pyarrow's library load starts no
thread in the forkserver: ``sim.engine.one_thread``); ``TORCH_MODULES``
(``learned_modules``, where a method runs a learned model) are what
a learned model's first forward pass would import: torch, and the sympy that ``torch.nn.functional`` pulls in
through ``torch.fx`` (0.8 s). A module that is not installed is skipped: its episodes fail with the import error,
as they would without this. This module imports nothing heavy itself: the driver reads its lists.
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Iterable

MODULES = ("sim.engine.runner", "sim.engine.sweep", "sim.protocols.open_loop", "sim.protocols.closed_loop",
           "networks.convert")
FIRST_ROW_MODULES = ("pandas", "pyarrow.parquet", "pyarrow.pandas_compat", "pandas.io.parquet", "scipy.spatial")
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


def load(modules: Iterable[str] = ()) -> None:
    """Import ``MODULES``, ``FIRST_ROW_MODULES``, libsumo and ``modules`` (each one that is installed)."""
    for name in (*MODULES, *FIRST_ROW_MODULES, *modules):
        with contextlib.suppress(ImportError):
            importlib.import_module(name)
    with contextlib.suppress(ImportError):
        from sim.sumo import _libsumo

        _libsumo()
    from scenarios.geometry import compiled_kernels

    compiled_kernels()  # the step's numba kernels compiled or loaded from their cache once, before any fork

