"""``riskmap falsify`` on a tiny budget: spec checks, samplers' ask/tell determinism, a search's table the same
whatever order its episodes finish in and after a kill and resume, on Ray too, and counterexamples that replay
bit for bit (open loop, NOAP, one left-turn scene, 4 simulations per search)."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from sim.engine.executor import InlineExecutor
from sim.engine.falsify import (
    SAMPLERS,
    BaseScene,
    falsify_from_dict,
    load_tables,
    run_falsify,
    write_report,
)

SCENE = BaseScene("critical_left_turn", 0, 0, 0)  # the first kept slot of the family (find_base_scenes)
TIMING = ("wall_time_s", "solve_time_median_ms", "step_median_ms", "traceback")  # machine time, not outcome


def _data(**changes):
    data = {"name": "tiny", "methods": ["noap"], "protocol": "open_loop", "sampler": "tpe", "budget": 4,
            "batch_size": 2, "seed": 0, "scenes": {"families": ["critical_left_turn"], "maps": 1},
            "space": {"interactor_delay_s": [-1.5, 3.5], "occluder_setback_m": [1.0, 8.0]}}
    data.update(changes)
    return data


def _spec(**changes):
    return falsify_from_dict(_data(**changes), scenes=(SCENE,))


# ------------------------------------------------------------------ spec checks (no simulation)


def test_spec_refuses_an_unknown_knob_by_name_with_a_hint():
    with pytest.raises(ValueError, match=r"'interactor_dely_s'.*did you mean 'interactor_delay_s'"):
        _spec(space={"interactor_dely_s": [0.0, 1.0]})


@pytest.mark.parametrize(("space", "message"), [
    ({"interactor_delay_s": [-9.0, 1.0]}, r"interactor_delay_s = -9.0 is outside \[-4, 4\] s"),
    ({"interactor_delay_s": ["early", 1.0]}, r"expected a number"),
    ({"interactor_delay_s": [1.0, 0.0]}, r"needs low < high"),
    ({"interactor_delay_s": [0.0]}, r"takes \[low, high\]"),
    ({"twin": ["critical", "twisted"]}, r"'twisted' is not one of"),
    ({"interactor_delay_s": 0.5}, r"expected a list"),
])
def test_spec_refuses_values_outside_a_knobs_domain_or_of_the_wrong_type(space, message):
    with pytest.raises(ValueError, match=message):
        _spec(space=space)


def test_spec_refuses_unknown_keys_samplers_and_spaces_a_sampler_cannot_search():
    with pytest.raises(ValueError, match=r"unknown key\(s\) \['budgett'\]"):
        _spec(budgett=3)
    with pytest.raises(ValueError, match=r"unknown sampler 'bayes'"):
        _spec(sampler="bayes")
    with pytest.raises(ValueError, match=r"CMA-ES needs a space of at least 2"):
        _spec(sampler="cmaes", space={"interactor_delay_s": [0.0, 1.0]})
    with pytest.raises(ValueError, match=r"applies to critical_left_turn only"):
        falsify_from_dict(_data(scenes={"families": ["critical_t_junction"]}, space={"occluder_length_m": [5, 9]}),
                          scenes=(BaseScene("critical_t_junction", 0, 1, 0),))
    with pytest.raises(ValueError, match=r"objective.cap_s"):
        _spec(objective={"threshold_s": 1.5, "cap_s": 1.0})
    with pytest.raises(ValueError, match=r"config.methods: set at the top"):
        _spec(config={"methods": ["ours"]})


def test_the_space_decodes_to_declared_knob_values_and_leaves_out_what_does_not_act():
    spec = _spec(space={"interactor_delay_s": [-1.0, 1.0], "twin": ["critical", "shifted"]})
    scene, values = spec.decode(np.array([0.25, 0.9]))
    assert scene == SCENE and values == {"interactor_delay_s": -0.5, "twin": "shifted"}
    from sim.engine.falsify import applied_knobs

    assert applied_knobs(scene.family, values) == {"twin": "shifted"}  # a twin sets its own arrival


def test_the_cli_refuses_an_unknown_knob_before_any_work(tmp_path, capsys):
    from sim.cli.main import main

    spec = tmp_path / "typo.toml"
    spec.write_text('methods = ["noap"]\n[space]\noccluder_setback = [1.0, 5.0]\n')
    assert main(["falsify", str(spec), "--out", str(tmp_path / "out")]) == 1
    assert "did you mean 'occluder_setback_m'" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_robustness_is_the_at_fault_margin_or_the_hidden_interactors():
    from sim.engine.falsify import Objective, robustness

    row = {"status": "ok", "collision_at_fault": 0.0, "ttc_min_at_fault_s": 0.9, "hidden_ttc_min_s": 2.5}
    assert robustness(row, Objective()) == (pytest.approx(0.9 - 1.5), "ttc")
    assert robustness({**row, "ttc_min_at_fault_s": math.inf}, Objective()) == (10.0 - 1.5, "")
    assert robustness({**row, "collision_at_fault": 1.0}, Objective()) == (-1.5, "collision")
    assert robustness(row, Objective(agents="hidden")) == (pytest.approx(1.0), "")
    assert robustness({**row, "hidden_ttc_min_s": math.nan}, Objective(agents="hidden")) == (8.5, "")
    assert math.isnan(robustness({"status": "failed"}, Objective())[0])
    with pytest.raises(ValueError, match=r"objective\.agents"):
        _spec(objective={"agents": "everyone"})


@pytest.mark.parametrize("name", sorted(SAMPLERS))
def test_every_sampler_asks_the_same_batches_for_the_same_seed_and_tells(name):
    spec = _spec(space={"interactor_delay_s": [-1.0, 1.0], "occluder_setback_m": [1.0, 8.0],
                        "twin": ["critical", "removed"]}, batch_size=4, budget=12)

    def run(seed):
        sampler = SAMPLERS[name](spec, seed)
        asked = []
        for _ in range(3):
            u = sampler.ask(4)
            assert u.shape == (4, 3) and np.all((u >= 0) & (u <= 1))
            sampler.tell(u, np.sum((u - 0.3) ** 2, axis=1) - 0.05)  # a toy robustness
            asked.append(u)
        return np.concatenate(asked)

    np.testing.assert_array_equal(run(0), run(0))
    assert not np.array_equal(run(0), run(1))


# ------------------------------------------------------------------ searches (real episodes, open loop)


class _Reversed(InlineExecutor):
    """Runs a batch's tasks last first: the completion order of a pool where the last task is the quickest."""

    def imap(self, fn, tasks):
        yield from reversed(list(super().imap(fn, list(tasks))))


def _table(out):
    table = load_tables(out)
    return table.drop(columns=["wall_time_s"])


@pytest.fixture(scope="module")
def forward(tmp_path_factory):
    out = tmp_path_factory.mktemp("falsify") / "forward"
    run_falsify(_spec(), out, executor=InlineExecutor())
    return out


def test_a_search_is_the_same_whatever_order_episodes_finish_and_after_a_kill_and_resume(forward, tmp_path):
    out = tmp_path / "killed"
    first = run_falsify(_spec(), out, executor=_Reversed(), stop_after=3)  # killed after 3 of 4 simulations
    assert first[0].ran == 3 and len(list((out / "searches" / "noap-tpe-s0" / "sims").glob("*.json"))) == 3
    again = run_falsify(_spec(), out, executor=InlineExecutor())
    assert again[0].ran == 1 and again[0].resumed == 3  # nothing re-run, nothing duplicated
    resumed, reference = _table(out), _table(forward)
    assert len(resumed) == 4
    np.testing.assert_array_equal(resumed["robustness"], reference["robustness"])
    assert resumed.equals(reference)
    assert reference["failure"].any() and (reference["robustness"] < 0).eq(reference["failure"]).all()


def test_a_directory_of_another_spec_is_refused(forward):
    with pytest.raises(ValueError, match="another falsification spec"):
        run_falsify(_spec(space={"interactor_delay_s": [-1.0, 1.0]}), forward, executor=InlineExecutor())


def test_report_holds_the_failure_rate_with_its_exact_interval_and_a_boundary_plot(forward):
    analysis = write_report(forward)
    search = analysis["searches"][0]
    table = load_tables(forward)
    k, n = int(table["failure"].sum()), len(table)
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(method="exact")
    assert (search["failures"], search["simulations"]) == (k, n)
    np.testing.assert_allclose(search["failure_rate_ci"], [ci.low, ci.high])
    assert (forward / "boundary-noap.png").is_file() and "boundary-noap.png" in (forward / "falsify.html").read_text()
    assert json.loads((forward / "analysis.json").read_text())["searches"][0]["failures"] == k


def test_counterexamples_replay_bit_for_bit(forward, tmp_path):
    from sim.config import RunConfig
    from sim.engine import runner

    index = [json.loads(line) for line in (forward / "counterexamples" / "index.jsonl").read_text().splitlines()]
    assert index and {r["scenario_id"] for r in index} == set(load_tables(forward).query("failure")["scenario_id"])
    replay = runner.run([str(forward / "counterexamples")], tmp_path / "replay", RunConfig(methods=("noap",)),
                        progress=False).set_index("scenario_id")
    stored = {}
    for path in (forward / "searches" / "noap-tpe-s0" / "sims").glob("*.json"):
        record = json.loads(path.read_text())
        stored[record["episode"]["scenario_id"]] = record["episode"]
    for row in index:
        episode, again = stored[row["scenario_id"]], replay.loc[row["scenario_id"]]
        compared = [c for c, v in episode.items() if isinstance(v, float) and c not in TIMING and c in again]
        assert len(compared) > 20
        for column in compared:
            a, b = episode[column], float(again[column])
            assert a == b or (math.isnan(a) and math.isnan(b)), (row["scenario_id"], column, a, b)
        assert episode["scenario_hash"] == again["scenario_hash"]


@pytest.mark.ray
@pytest.mark.slow  # a fresh Ray's workers import the stack again: ~40 s alone, ~100 s beside a busy machine
def test_ray_gives_the_same_table_as_the_local_run(forward, tmp_path):
    out = tmp_path / "ray"
    run_falsify(_spec(), out, engine="ray", workers=2)
    assert _table(out).equals(_table(forward))


def test_command_line_overrides_name_searches_and_keep_the_specs_hash(tmp_path):
    import tomllib

    from sim.cli.falsify import spec_from_args
    from sim.cli.main import build_parser

    path = tmp_path / "spec.toml"
    path.write_text('methods = ["noap"]\nbudget = 4\nbatch_size = 2\n[scenes]\nfamilies = ["critical_left_turn"]\n'
                    '[space]\ninteractor_delay_s = [-1.5, 3.5]\noccluder_setback_m = [1.0, 8.0]\n')
    assert tomllib.loads(path.read_text())["budget"] == 4
    parse = build_parser().parse_args
    base = spec_from_args(parse(["falsify", str(path)]), scenes=(SCENE,))
    spec = spec_from_args(parse(["falsify", str(path), "--methods", "noap", "ours", "--budget", "9", "--samplers",
                                 "tpe", "--seeds", "3", "4"]), scenes=(SCENE,))
    assert (spec.methods, spec.budget, spec.compare_samplers, spec.compare_seeds) == (("noap", "ours"), 9,
                                                                                      ("random", "tpe"), (3, 4))
    assert spec.hash == base.hash  # one directory holds both runs' searches
    other = spec_from_args(parse(["falsify", str(path), "--protocol", "closed_loop"]), scenes=(SCENE,))
    assert other.protocol == "closed_loop" and other.hash != base.hash
    with pytest.raises(ValueError, match="unknown sampler"):
        spec_from_args(parse(["falsify", str(path), "--samplers", "bayes"]), scenes=(SCENE,))


def test_a_ce_search_records_its_proposal_density_and_reports_an_importance_weighted_volume(tmp_path):
    spec = _spec(sampler="ceis", budget=2)
    run_falsify(spec, tmp_path / "ce", executor=InlineExecutor())
    table = load_tables(tmp_path / "ce")
    sampler = SAMPLERS["ceis"](spec, 0)
    u = sampler.ask(2)
    np.testing.assert_array_equal(table["proposal_density"].to_numpy(), sampler.last_density)
    np.testing.assert_array_equal(table[["u.interactor_delay_s", "u.occluder_setback_m"]].to_numpy(), u)
    analysis = write_report(tmp_path / "ce")
    (entry,) = analysis["importance_volume"]
    w = 1 / table["proposal_density"].to_numpy()
    assert entry["volume"] == pytest.approx(np.sum(w * table["failure"]) / np.sum(w))
    assert "importance-weighted volume of noap from ceis" in (tmp_path / "ce" / "falsify.txt").read_text()


def test_methods_with_their_own_default_config_share_a_directory_and_a_set_config_does_not():
    base = _spec()
    assert _spec(methods=["opbp", "srq-p"]).hash == base.hash  # their configs, filled by default, change nothing
    assert _spec(methods=["opbp"], config={"method_configs": {"opbp": {"torch_threads": 2}}}).hash != base.hash


# ------------------------------------------------------------------ cma-me (pyribs quality diversity)


def test_cma_me_refuses_a_batch_size_its_emitters_cannot_split_by_name():
    for batch_size in (3, 2):
        with pytest.raises(ValueError, match=rf"sampler cma-me: batch_size {batch_size} does not split into 2"):
            _spec(sampler="cma-me", batch_size=batch_size)
    with pytest.raises(ValueError, match=r"sampler cma-me: batch_size 5"):  # a --compare sampler is checked too
        _spec(batch_size=5, compare={"samplers": ["cma-me"]})
    assert "cma-me" not in _spec().compare_samplers  # by default, the samplers that can search the spec
    assert "cma-me" in _spec(batch_size=4).compare_samplers
    # a new sampler names searches only: the spec of a directory holding the others' searches is the same
    assert _spec(batch_size=4, compare={"samplers": ["tpe", "cma-me"]}).hash == _spec(batch_size=4).hash


def test_cma_me_is_deterministic_for_a_seed_and_batch_size_and_saturates_at_failure():
    spec = _spec(sampler="cma-me", batch_size=4, budget=16,
                 space={"interactor_delay_s": [-1.0, 1.0], "occluder_setback_m": [1.0, 8.0],
                        "twin": ["critical", "shifted"]})

    def run(seed, batch_size=4):
        sampler = SAMPLERS["cma-me"](dataclasses.replace(spec, batch_size=batch_size), seed)
        asked = []
        for _ in range(16 // batch_size):
            u = sampler.ask(batch_size)
            sampler.tell(u, np.abs(u[:, 0] - 0.6) - 0.1)  # a toy robustness: fails in a band of the delay
            asked.append(u)
        return sampler, np.concatenate(asked)

    sampler, asked = run(0)
    np.testing.assert_array_equal(asked, run(0)[1])
    assert not np.array_equal(asked, run(1)[1]) and not np.array_equal(asked, run(0, batch_size=8)[1])
    assert np.all((asked >= 0) & (asked <= 1)) and len(np.unique(asked, axis=0)) == 16
    elites = sampler.archive.data()
    assert np.all(elites["objective"] <= 0) and np.any(elites["objective"] == 0)  # -max(robustness, 0)
    # where the twin is shifted, the delay does not act (the twin sets its own): one cell, not four
    measures = sampler.measures(np.array([[0.1, 0.5, 0.9], [0.8, 0.5, 0.9], [0.1, 0.5, 0.1]]))
    assert measures[0, 0] == measures[1, 0] == sampler.NOT_ACTING and measures[2, 0] == 0.1


def test_a_cma_me_search_killed_mid_batch_resumes_to_the_same_table(tmp_path):
    spec = _spec(sampler="cma-me", batch_size=4, budget=8)  # the uniform first batch, then one of the emitters'
    run_falsify(spec, tmp_path / "whole", executor=InlineExecutor())
    first = run_falsify(spec, tmp_path / "killed", executor=_Reversed(), stop_after=6)
    assert first[0].ran == 6
    again = run_falsify(spec, tmp_path / "killed", executor=InlineExecutor())
    assert (again[0].ran, again[0].resumed) == (2, 6)
    resumed, reference = _table(tmp_path / "killed"), _table(tmp_path / "whole")
    assert len(resumed) == 8 and resumed.equals(reference)


# ------------------------------------------------------------------ ceis-mix (a mixture over the choice cells)


def test_ceis_mix_learns_the_failing_cell_keeps_a_proper_density_and_weights_to_the_true_volume():
    spec = _spec(sampler="ceis-mix", batch_size=6, budget=120,
                 space={"interactor_delay_s": [-1.0, 1.0], "occluder_setback_m": [1.0, 8.0],
                        "twin": ["critical", "shifted", "removed"]})
    sampler = SAMPLERS["ceis-mix"](spec, 0)

    def robustness(u):  # a toy failure set: a band of the delay, under the critical twin only (volume 0.16 / 3)
        return np.abs(u[:, 0] - 0.6) - 0.08 + 0.5 * (np.floor(u[:, 2] * 3) > 0)

    asked, densities = [], []
    for _ in range(20):
        u = sampler.ask(6)
        densities.append(sampler.last_density)
        np.testing.assert_array_equal(sampler.last_density, sampler.density(u))
        sampler.tell(u, robustness(u))
        asked.append(u)
    u, q = np.concatenate(asked), np.concatenate(densities)
    pi = sampler.weight / sampler.weight.sum()
    assert pi[0] == 1.0  # every failure lies in the critical twin's cell: the categorical holds it alone
    assert abs(sampler.mean[0, 0] - 0.6) < 0.05  # that cell's Gaussian sits on the band
    uniform = np.random.default_rng(5).random((40000, 3))
    assert np.mean(sampler.density(uniform)) == pytest.approx(1.0, abs=0.03)  # q integrates to 1 over the cube
    later = np.arange(len(u)) >= 6  # after the uniform first batch the proposal aims at the failure set
    failed = robustness(u) < 0
    assert failed[later].mean() > 3 * (0.16 / 3)
    w = 1.0 / q
    assert np.sum(w * failed) / np.sum(w) == pytest.approx(0.16 / 3, abs=0.025)  # self-normalised IS estimate


def test_a_report_over_some_search_seeds_leaves_the_whole_report_alone(tmp_path):
    out = tmp_path / "two-seeds"
    run_falsify(_spec(budget=2, compare={"samplers": ["random"], "seeds": [0, 1]}), out, compare=True,
                executor=InlineExecutor())
    whole = write_report(out)
    assert sorted(s["search_seed"] for s in whole["searches"]) == [0, 1]
    fresh = write_report(out, seeds=(1,), report_dir=tmp_path / "seed-1")
    assert [s["search_seed"] for s in fresh["searches"]] == [1] and fresh["search_seeds"] == [1]
    assert "search seeds: 1 (a report over these alone)" in (tmp_path / "seed-1" / "falsify.txt").read_text()
    assert "search seeds:" not in (out / "falsify.txt").read_text()  # DIR's own report is untouched
    with pytest.raises(ValueError, match=r"no simulation has search seed 7"):
        write_report(out, seeds=(7,), report_dir=tmp_path / "none")
