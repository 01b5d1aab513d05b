"""A risk dataset built on worker processes is the one built in this process, array for array."""

from __future__ import annotations

import numpy as np
import pytest

from risk.dataset import DatasetConfig, HiddenConfig, build_dataset
from sim.cli.learning import _map_tasks


@pytest.mark.sumo
@pytest.mark.parametrize("kind", ["raw", "augmented"])
def test_workers_build_the_same_dataset(builtin_corpus, kind) -> None:
    from scenarios.womd import iter_scenarios

    scenes = [s for _, s in zip(range(4), iter_scenarios(str(builtin_corpus)), strict=False)]
    config = DatasetConfig(kind=kind, hidden=HiddenConfig(generator="rule"), step_stride=10)
    here = build_dataset(scenes, config)
    there = build_dataset(scenes, config, map_tasks=_map_tasks(2, quiet=True))
    assert here.hash == there.hash and here.num_samples == there.num_samples > 0
    for name in ("labels", "label_mask", "fov", "anchors", "scene", "step"):
        np.testing.assert_array_equal(getattr(here, name), getattr(there, name), err_msg=name)
