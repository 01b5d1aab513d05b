"""Session-scoped converted networks, so netconvert runs once per test session."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def network_cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("network-cache")


@pytest.fixture(scope="session")
def womd_net(womd_scenario, network_cache_dir, tmp_path_factory):
    """The real record converted with the default options (cache: a session temp dir)."""
    from networks.convert import convert_scenario

    return convert_scenario(womd_scenario, tmp_path_factory.mktemp("womd-net"), cache_dir=network_cache_dir)


REAL_SHARDS = ("motion_data_one_scenario.tfrecord", "womd_two_more_scenarios.tfrecord")


@pytest.fixture(scope="session")
def real_shard_paths():
    """Every real WOMD shard in ../shared/womd; skips when a clone has no ../shared."""
    from tests.conftest import SHARED_DIR

    paths = [SHARED_DIR / "womd" / name for name in REAL_SHARDS]
    missing = [str(p) for p in paths if not p.is_file()]
    if missing:
        pytest.skip(f"real WOMD shards not found: {', '.join(missing)} (../shared is absent)")
    return paths


@pytest.fixture(scope="session")
def real_nets(real_shard_paths, network_cache_dir, tmp_path_factory):
    """scenario id -> (scenario, its network converted with the default options), for every real scene."""
    from networks.convert import convert_scenario
    from scenarios.womd import iter_scenarios

    root = tmp_path_factory.mktemp("real-nets")
    return {s.scenario_id: (s, convert_scenario(s, root / s.scenario_id, cache_dir=network_cache_dir))
            for s in iter_scenarios(real_shard_paths)}
