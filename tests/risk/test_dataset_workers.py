"""A risk dataset built on worker processes is the one built in this process, array for array."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from risk.dataset import LABEL_HIDDEN, DatasetConfig, build_dataset
from sim.cli.learning import _map_tasks


@pytest.mark.sumo
@pytest.mark.parametrize("kind", ["raw", "augmented"])
def test_workers_build_the_same_dataset(builtin_corpus, kind) -> None:
    from scenarios.womd import iter_scenarios

    scenes = [s for _, s in zip(range(4), iter_scenarios(str(builtin_corpus)), strict=False)]
    config = DatasetConfig(kind=kind, hidden=dataclasses.replace(LABEL_HIDDEN, generator="rule"), step_stride=10)
    here = build_dataset(scenes, config)
    there = build_dataset(scenes, config, map_tasks=_map_tasks(2, quiet=True))
    assert here.hash == there.hash and here.num_samples == there.num_samples > 0
    for name in ("labels", "label_mask", "fov", "anchors", "scene", "step"):
        np.testing.assert_array_equal(getattr(here, name), getattr(there, name), err_msg=name)


def test_the_labels_hidden_agents_keep_their_data_key_and_move_it_when_a_sampler_field_moves() -> None:
    """The labels' part of the data key holds the four fields it always held; a blind-zone sampler field enters
    only where it differs from ``LABEL_HIDDEN`` (the data built so far was sampled at those values)."""
    from risk.dataset import dataset_hash

    config = DatasetConfig(kind="augmented", hidden=dataclasses.replace(LABEL_HIDDEN, generator="rule"))
    described = config.describe()["hidden"]
    assert {"generator", "per_step", "checkpoint", "futures"} <= set(described)
    assert "sampler" not in described
    faster = dataclasses.replace(config, hidden=dataclasses.replace(config.hidden, speed_range_mps=(4.0, 14.0)))
    fewer = dataclasses.replace(config, hidden_per_sample=2)
    keys = {dataset_hash(["scene"], c) for c in (config, faster, fewer)}
    assert len(keys) == 3 and faster.describe()["hidden"]["sampler"] == {"speed_range_mps": (4.0, 14.0)}
    # min_segment_m is also a retired key of the rule and diffusion data: a new value still moves the key.
    longer = dataclasses.replace(config, hidden=dataclasses.replace(config.hidden, min_segment_m=7.0))
    assert dataset_hash(["scene"], longer) != dataset_hash(["scene"], config)
    with pytest.raises(ValueError, match="label generator"):
        DatasetConfig(kind="augmented", hidden=dataclasses.replace(LABEL_HIDDEN, generator="log"))
