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
