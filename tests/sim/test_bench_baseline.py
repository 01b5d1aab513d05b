"""``riskmap bench NAME --baseline REF``: the same bench on another commit's code, interleaved, as ratios."""

from __future__ import annotations

import pytest

from sim.bench import baseline


def test_split_baseline_args_takes_out_only_its_own_options() -> None:
    rest, ref, rounds = baseline.split_baseline_args(["--steps", "5", "--baseline", "abc", "--baseline-rounds=4"])
    assert (rest, ref, rounds) == (["--steps", "5"], "abc", 4)
    assert baseline.split_baseline_args(["--json"]) == (["--json"], None, baseline.DEFAULT_ROUNDS)
    with pytest.raises(ValueError, match="--baseline"):
        baseline.split_baseline_args(["--baseline"])
    with pytest.raises(ValueError, match=">= 1"):
        baseline.split_baseline_args(["--baseline-rounds", "0"])


def test_summary_reports_a_field_the_baseline_lacks_as_absent_not_zero() -> None:
    current = [{"step_ms": 1.0, "split": {"sumo_ms": 0.4}, "scene": "t14"},
               {"step_ms": 3.0, "split": {"sumo_ms": 0.6}, "scene": "t14"}]
    current = [baseline.flatten(run) for run in current]
    old = [{"step_ms": 4.0, "scene": "t14"}, {"step_ms": 4.0, "scene": "t14"}]
    summary = baseline.summarise(current, old)
    assert summary["current"] == {"step_ms": 2.0, "split.sumo_ms": 0.5}
    assert summary["baseline"] == {"step_ms": 4.0}
    assert summary["ratio"] == {"step_ms": 0.5}
    assert summary["absent_in_baseline"] == ["split.sumo_ms"]
    assert summary["other"] == {"scene": "t14"}


def test_compare_runs_a_real_bench_on_both_trees(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("RISKMAP_CACHE_DIR", str(tmp_path))
    try:
        report = baseline.compare("planner", ["--steps", "5", "--rounds", "1", "--horizons", "40"], "HEAD", rounds=1)
    finally:  # unregister the worktree, which lives in this repository's .git
        for tree in (tmp_path / "baselines").glob("[0-9a-f]*"):
            baseline._git("worktree", "remove", "--force", str(tree))
    assert report["baseline_commit"] == baseline._git("rev-parse", "HEAD")
    assert report["current"]["solves"] == report["baseline"]["solves"] == 5
    assert report["ratio"]["horizon_steps"] == 1.0
    assert report["ratio"]["median_us"] > 0
