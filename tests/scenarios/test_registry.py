"""The one registry class behind generators, risk models, methods, protocols, metrics and executor backends."""

from __future__ import annotations

import pytest

from results.metrics import METRICS
from risk.models import RISK_MODELS
from scenarios.generators import GENERATORS
from scenarios.registry import Registry, UnknownName
from sim.engine.executor import BACKENDS
from sim.planning.methods import PLANNERS
from sim.protocols import PROTOCOLS


def test_every_registry_of_the_project_is_one_class() -> None:
    for registry in (GENERATORS, RISK_MODELS, PLANNERS, PROTOCOLS, METRICS, BACKENDS):
        assert isinstance(registry, Registry)
    assert {"open_loop", "closed_loop"} <= set(PROTOCOLS.known()) and {"open", "closed"} <= set(PROTOCOLS.known())
    assert PROTOCOLS["closed"] is PROTOCOLS["closed_loop"]  # an alias finds the entry
    assert "ray" in BACKENDS.known()  # named lazily: Ray is imported only when asked for


def test_a_name_is_taken_once_an_entry_may_come_twice_and_aliases_count() -> None:
    registry: Registry[object] = Registry("widget", casefold=True)
    first, second = object(), object()
    registry.add("Alpha", first, aliases=("a",))
    assert registry.add("alpha", first) is first  # a module imported twice: a no-op
    with pytest.raises(ValueError, match="widget 'alpha' is registered twice"):
        registry.add("ALPHA", second)
    with pytest.raises(ValueError, match="widget 'a' is registered twice"):
        registry.add("beta", second, aliases=("a",))
    assert registry.lookup("A") is first and registry["a"] is first
    registry.remove("alpha")
    assert registry.known() == []
    with pytest.raises(ValueError, match="non-empty string"):
        registry.add("", first)


def test_an_unknown_name_is_both_a_key_error_and_a_value_error_listing_the_known() -> None:
    registry: Registry[int] = Registry("widget")
    registry.add("one", 1)
    for error in (KeyError, ValueError):
        with pytest.raises(error, match=r"^unknown widget 'two'; known: one$"):
            registry.lookup("two")
    with pytest.raises(UnknownName):
        registry["two"]
    assert "two" not in registry


def test_modules_load_before_a_lookup_and_a_lazy_name_only_when_asked_for() -> None:
    registry: Registry[object] = Registry("thing", modules=("json",), lazy={"later": "tests.scenarios.tiny"})
    assert registry.known() == ["later"]
    with pytest.raises(UnknownName, match="unknown thing 'later'"):
        registry.lookup("later")  # the module was imported; it registers nothing here
