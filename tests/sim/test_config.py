"""The TOML config loader: nested frozen dataclasses, unknown keys refused, values coerced or refused."""

from __future__ import annotations

import dataclasses

import pytest

from risk.field import RiskFieldConfig
from risk.labels import FutureConfig, LabelConfig
from sim.config import RunConfig, from_dict, load_config


@dataclasses.dataclass(frozen=True)
class Inner:
    gain: float = 1.0
    steps: int = 3

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"Inner.steps: expected >= 1, got {self.steps}")


@dataclasses.dataclass(frozen=True)
class Outer:
    name: str = "x"
    flag: bool = False
    sizes: tuple[float, ...] = (1.0,)
    inner: Inner = dataclasses.field(default_factory=Inner)


def test_nested_tables_build_nested_dataclasses() -> None:
    config = from_dict(Outer, {"name": "y", "flag": True, "sizes": [1, 2.5], "inner": {"gain": 2}}, "cfg")
    assert config == Outer(name="y", flag=True, sizes=(1.0, 2.5), inner=Inner(gain=2.0))
    # TOML integers become floats where a float is meant: 2 and 2.0 give one config.
    assert isinstance(config.inner.gain, float) and all(isinstance(v, float) for v in config.sizes)
    assert from_dict(Outer, {}, "cfg") == Outer()


def test_unknown_keys_are_refused_with_where_and_the_known_ones() -> None:
    with pytest.raises(ValueError, match=r"cfg\.inner: unknown key\(s\) \['gian'\] \(did you mean 'gain'\?\); "
                                         r"known: \['gain', 'steps'\]"):
        from_dict(Outer, {"inner": {"gian": 2.0}}, "cfg")
    with pytest.raises(ValueError, match=r"cfg: unknown key\(s\) \['extra'\]"):
        from_dict(Outer, {"extra": 1}, "cfg")


@pytest.mark.parametrize("data, message", [
    ({"flag": 1}, r"cfg\.flag: expected bool, got int 1"),
    ({"name": 3}, r"cfg\.name: expected str, got int 3"),
    ({"inner": {"steps": True}}, r"cfg\.inner\.steps: expected int, got bool True"),
    ({"inner": {"steps": 2.0}}, r"cfg\.inner\.steps: expected int, got float 2\.0"),
    ({"inner": {"gain": "fast"}}, r"cfg\.inner\.gain: expected a number, got str 'fast'"),
    ({"inner": {"gain": True}}, r"cfg\.inner\.gain: expected a number, got bool True"),
    ({"sizes": 1.0}, r"cfg\.sizes: expected a list, got float 1\.0"),
    ({"sizes": [1.0, "a"]}, r"cfg\.sizes\[1\]: expected a number"),
    ({"inner": 3}, r"cfg\.inner: expected a table, got int"),
    ({"inner": {"steps": 0}}, r"cfg\.inner: Inner\.steps: expected >= 1, got 0"),
])
def test_wrong_values_are_refused_naming_the_key(data: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        from_dict(Outer, data, "cfg")


def test_a_run_config_file_round_trips_into_the_real_dataclasses(tmp_path) -> None:
    path = tmp_path / "run.toml"
    path.write_text(
        'methods = ["NOAP", "wc-phantom"]\n'
        "seeds = [0, 1]\n"
        "ttc_cap_s = 50\n"
        "[hidden]\n"
        'generator = "rule"\n'
        "[open_loop]\n"
        "plan_steps = 40\n"
        "[open_loop.risk]\n"
        "grid_margin_m = 15\n"
        'static_modes = ["log"]\n'
        "[open_loop.risk.field]\n"
        "decay_per_m = 0.5\n"
        "time_sigma_s = 0.25\n"
        "[open_loop.risk.futures]\n"
        'modes = ["log", "constant_velocity"]\n'
        "mode_weights = [2, 1]\n")
    config = load_config(RunConfig, path)
    assert config.methods == ("noap", "wc-phantom") and config.seeds == (0, 1) and config.ttc_cap_s == 50.0
    assert config.open_loop.plan_steps == 40
    risk = config.open_loop.risk
    assert isinstance(risk, LabelConfig) and risk.grid_margin_m == 15.0
    assert risk.field == RiskFieldConfig(decay_per_m=0.5, time_sigma_s=0.25)
    assert risk.futures == FutureConfig(modes=("log", "constant_velocity"), mode_weights=(2.0, 1.0))
    # The same values written as floats give the same config hash.
    floats = path.read_text().replace("ttc_cap_s = 50", "ttc_cap_s = 50.0").replace("[2, 1]", "[2.0, 1.0]")
    other = tmp_path / "floats.toml"
    other.write_text(floats)
    assert load_config(RunConfig, other).hash == config.hash


def test_load_config_reports_unreadable_files_and_refused_values(tmp_path) -> None:
    with pytest.raises(ValueError, match="cannot read config"):
        load_config(RunConfig, tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("methods = [\n")
    with pytest.raises(ValueError, match=r"broken\.toml: cannot read config"):
        load_config(RunConfig, broken)
    typo = tmp_path / "typo.toml"
    typo.write_text("[open_loop.risk.field]\nlamda = 1.0\n")
    with pytest.raises(ValueError, match=r"typo\.toml\.open_loop\.risk\.field: unknown key\(s\) \['lamda'\]"):
        load_config(RunConfig, typo)
    refused = tmp_path / "refused.toml"
    refused.write_text('methods = ["nope"]\n')
    with pytest.raises(ValueError, match=r"refused\.toml: RunConfig\.methods: unknown method\(s\) \['nope'\]"):
        load_config(RunConfig, refused)


def test_a_hidden_table_changes_only_what_it_names_of_the_run_defaults() -> None:
    """``[hidden]`` is the one hidden-agent config (``scenarios.hidden.HiddenAgentConfig``) from the run's defaults:
    naming a generator keeps one agent, one future and the episode's window, not the class's 12 agents over 8 s."""
    from scenarios.hidden import HiddenAgentConfig
    from sim.config import RUN_HIDDEN, run_hidden

    config = from_dict(RunConfig, {"hidden": {"generator": "rule", "horizon_s": 6}}, "cfg")
    assert config.hidden == run_hidden(generator="rule", horizon_s=6.0) and isinstance(config.hidden.horizon_s, float)
    assert (config.hidden.num_agents, config.hidden.futures) == (RUN_HIDDEN.num_agents, RUN_HIDDEN.futures) == (1, 1)
    assert RUN_HIDDEN.horizon_s is None and HiddenAgentConfig().num_agents == 12
    with pytest.raises(ValueError, match="unknown generator 'occluded_lane'"):
        from_dict(RunConfig, {"hidden": {"generator": "occluded_lane"}}, "cfg")  # a labels-only generator


def test_hidden_fields_at_the_run_defaults_leave_the_hash_where_it_was() -> None:
    """The three fields a run always hashed are hashed; any other enters the hash only when it differs from
    ``RUN_HIDDEN`` (so earlier configs keep their hashes) and then moves it."""
    from sim.config import run_hidden

    rule = RunConfig(hidden=run_hidden(generator="rule"))
    assert set(rule.to_dict()["hidden"]) == {"generator", "num_agents", "speed_range_mps"}
    assert rule.hash == RunConfig(hidden=run_hidden(generator="rule", futures=1, checkpoint="")).hash
    moved = {RunConfig(hidden=run_hidden(generator="rule", **change)).hash
             for change in ({"futures": 2}, {"horizon_s": 6.0}, {"length_m": 5.0}, {"num_agents": 2})}
    assert len(moved) == 4 and rule.hash not in moved


def test_a_nested_table_starts_from_its_fields_default_not_the_classs() -> None:
    """``LabelConfig.field`` defaults to a field with ``time_sigma_s = 0.5`` where ``RiskFieldConfig`` has 0:
    a table that sets another key keeps the 0.5 (it used to fall to 0, silently)."""
    config = from_dict(RunConfig, {"open_loop": {"risk": {"field": {"alpha": 2.0}}}}, "cfg")
    assert config.open_loop.risk.field == dataclasses.replace(LabelConfig().field, alpha=2.0)
    assert config.open_loop.risk.field.time_sigma_s == LabelConfig().field.time_sigma_s == 0.5


def test_a_checkpoint_is_refused_for_a_generator_without_one(tmp_path) -> None:
    from sim.config import run_hidden

    with pytest.raises(ValueError, match="only the diffusion generator has a checkpoint"):
        RunConfig(hidden=run_hidden(generator="rule", checkpoint=str(tmp_path / "x.pt")))
    with pytest.raises(ValueError, match="no such file"):
        RunConfig(hidden=run_hidden(generator="diffusion", checkpoint=str(tmp_path / "x.pt")))


# --------------------------------------------------------------------------------------------
# every number has a stated range (issue 30 item 8)
# --------------------------------------------------------------------------------------------


def _config_classes() -> list[type]:
    """RunConfig and every config dataclass it nests, method configs included."""
    import typing

    from sim.planning.methods import PLANNERS

    seen: list[type] = []

    def walk(cls: type) -> None:
        if cls in seen:
            return
        seen.append(cls)
        hints = typing.get_type_hints(cls)
        for spec in dataclasses.fields(cls):
            if dataclasses.is_dataclass(hints[spec.name]):
                walk(hints[spec.name])

    walk(RunConfig)
    for planner in PLANNERS.values():
        if planner.config_class is not None:
            walk(planner.config_class)
    return seen


def _is_number_hint(hint) -> bool:
    import types
    import typing

    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_is_number_hint(m) for m in typing.get_args(hint) if m is not type(None))
    if origin is tuple:
        return _is_number_hint(typing.get_args(hint)[0])
    return hint in (int, float)


def test_every_numeric_field_of_the_run_config_has_a_stated_range() -> None:
    import typing

    from scenarios.bounds import field_bound

    classes = _config_classes()
    assert len(classes) >= 12  # RunConfig, fov, open loop, selection, labels, field, futures, optimizer, ...
    unbounded = []
    for cls in classes:
        hints = typing.get_type_hints(cls)
        for spec in dataclasses.fields(cls):
            if _is_number_hint(hints[spec.name]) and field_bound(spec) is None:
                unbounded.append(f"{cls.__name__}.{spec.name}")
            bound = field_bound(spec)
            if bound is not None:
                assert bound.why and bound.low < bound.high, f"{cls.__name__}.{spec.name}"
    assert not unbounded, unbounded
    for cls in classes:  # every default lies in its range
        cls()


@pytest.mark.parametrize("toml, message", [
    ("[optimizer]\nhorizon_steps = 100000000\n",
     r"\.optimizer: OptimizerConfig\.horizon_steps = 100000000 is outside its range \[1, 400\] \(.*2\.2 GB"),
    ("[fov]\nnum_rays = 1000000000\n", r"\.fov: FovConfig\.num_rays = 1000000000 is outside its range \[1, 7200\]"),
    ("[closed_loop]\nmax_steps = 100000000\n", r"ClosedLoopConfig\.max_steps = 100000000 is outside its range"),
    ("[hidden]\nnum_agents = 100000\n", r"HiddenAgentConfig\.num_agents = 100000 is outside its range \[0, 100\]"),
    ("[open_loop]\nplan_steps = 100000000\n", r"OpenLoopConfig\.plan_steps = 100000000 is outside its range"),
    ("[open_loop.risk]\nresolution_m = 0.001\n",
     r"LabelConfig\.resolution_m = 0\.001 is outside its range \[0\.05, 10\]"),
    ("[optimizer]\nw_risk = -1\n", r"OptimizerConfig\.w_risk = -1\.0 is outside its range \[0, 1e\+06\]"),
    ("seeds = [0, 10000000000]\n", r"RunConfig\.seeds\[1\] = 10000000000 is outside its range"),
    ("[closed_loop.demand]\nflow_vph_per_lane = [500, 100000]\n", r"DemandConfig\.flow_vph_per_lane\[1\] = 100000\.0"),
])
def test_a_number_outside_its_range_is_refused_naming_key_value_and_range(tmp_path, toml: str, message: str) -> None:
    """``horizon_steps = 100000000`` was accepted and the process OOM-killed (17.4 GB): refused at load now."""
    path = tmp_path / "run.toml"
    path.write_text(toml)
    with pytest.raises(ValueError, match=message):
        load_config(RunConfig, path)


def test_a_number_out_of_range_is_a_usage_error_before_anything_runs(tmp_path, capsys) -> None:
    from sim.cli import EXIT_USAGE, main

    path = tmp_path / "run.toml"
    path.write_text("[optimizer]\nhorizon_steps = 100000000\n")
    assert main(["run", "--quiet", "--config", str(path), "--out", str(tmp_path / "run")]) == EXIT_USAGE
    assert "horizon_steps = 100000000 is outside its range [1, 400]" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_config_show_states_each_range(capsys) -> None:
    from sim.cli import main

    assert main(["config", "show", "--defaults"]) == 0
    out = capsys.readouterr().out
    assert "horizon_steps = 40" in out and "#   range [1, 400]: " in out
    assert "#   range (0, 500]: " in out  # fov.range_m


def test_an_explicit_default_gives_the_hash_of_the_implicit_one(tmp_path) -> None:
    """``[optimizer] w_risk = 2`` (the default) with ``--method noap`` hashed apart from a plain ``--method noap``:
    the hash took the configs of methods that do not run (the CLI's five-method default kept them). It now
    depends on the effective values only; the defaults' hashes stay where they were."""
    from sim.planning.methods import PAPER_METHODS, TABLE_METHODS
    from sim.planning.optimizer import OptimizerConfig

    path = tmp_path / "run.toml"
    path.write_text("[optimizer]\nw_risk = 2\n")
    plain = dataclasses.replace(RunConfig(methods=TABLE_METHODS), methods=("noap",))  # riskmap run --method noap
    explicit = dataclasses.replace(load_config(RunConfig, path), methods=("noap",))  # ... --config run.toml
    assert plain.hash == explicit.hash == RunConfig().hash
    assert RunConfig(optimizer=OptimizerConfig(w_risk=2)).hash == RunConfig().hash  # an int where a float is meant
    assert RunConfig(methods=("noap", "srq-p")).hash == RunConfig(
        methods=("noap", "srq-p"), method_configs={"opbp": {}, "srq-p": {}}).hash
    # a method that runs keeps its parameters in the hash
    moved = RunConfig(methods=("noap", "srq-p"), method_configs={"srq-p": {"horizon_s": 3.0}})
    assert moved.hash != RunConfig(methods=("noap", "srq-p")).hash
    # the default configs' hashes did not move
    assert RunConfig().hash == "d2711a58356ac0b1"
    assert RunConfig(methods=PAPER_METHODS).hash == "78636d7ac183407e"
    assert RunConfig(methods=TABLE_METHODS).hash == "793a448ca42f4fc1"
