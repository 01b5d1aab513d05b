"""Choosing w_risk on validation scenes: the criterion on rows, and the real sweep on two critical scenes."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from sim.engine.tuning import SELECTION_FILE, select_weight, tune_w_risk

KNOB = "knob.optimizer.w_risk"


def _rows(per_weight: dict[float, tuple[list[float], list[float]]]) -> pd.DataFrame:
    """NOAP (progress 10 m, hidden TTC 1 s) and Ours at each weight: (hidden TTC_min per scene, progress per scene)."""
    rows = []
    for weight, (ttcs, progress) in per_weight.items():
        for i, (ttc, prog) in enumerate(zip(ttcs, progress, strict=True)):
            common = dict(scenario_id=f"s{i}", seed=0, protocol="open_loop", status="ok", **{KNOB: weight},
                          critical_moments_at_fault=1.0, collision_at_fault=False)
            rows.append(common | dict(method="noap", hidden_ttc_min_s=1.0, progress_m=10.0))
            rows.append(common | dict(method="ours", hidden_ttc_min_s=ttc, progress_m=prog))
    return pd.DataFrame(rows)


def test_the_highest_capped_hidden_ttc_that_keeps_the_progress_floor_wins() -> None:
    rows = _rows({0.5: ([2.0, 2.0], [10.0, 10.0]),
                  2.0: ([3.0, np.inf], [9.5, 9.5]),  # inf counts as the 10 s cap: mean 6.5
                  5.0: ([50.0, 50.0], [8.0, 8.0])})  # capped 10 s, but 80 % of NOAP's progress: out
    selection = select_weight(rows, "ours")
    assert selection.chosen_w_risk == 2.0
    by_weight = {r.w_risk: r for r in selection.rows}
    assert by_weight[2.0].hidden_ttc_min_capped_s == pytest.approx(6.5)
    assert by_weight[5.0].hidden_ttc_min_capped_s == pytest.approx(10.0) and not by_weight[5.0].eligible
    assert selection.noap["progress_m"] == 10.0


def test_a_tie_goes_to_the_smaller_weight_and_no_eligible_weight_chooses_nothing() -> None:
    tie = select_weight(_rows({1.0: ([4.0], [10.0]), 0.25: ([4.0], [10.0])}), "ours")
    assert tie.chosen_w_risk == 0.25
    stuck = select_weight(_rows({1.0: ([4.0], [5.0])}), "ours")
    assert stuck.chosen_w_risk is None


def test_rows_without_noap_or_the_knob_are_refused() -> None:
    rows = _rows({1.0: ([4.0], [10.0])})
    with pytest.raises(ValueError, match="noap"):
        select_weight(rows[rows["method"] != "noap"], "ours")
    with pytest.raises(ValueError, match="w_risk sweep"):
        select_weight(rows.drop(columns=KNOB), "ours")


def _critical_scenes(tmp_path, n: int = 2):
    from sim.corpus import CorpusConfig, build_corpus

    config = CorpusConfig(family="critical", n=n, seed=4711, scenes_per_map=1, workers=0)
    return build_corpus(config, tmp_path / "val", progress=False, cache_dir=tmp_path / "cache").shards


def test_tune_w_risk_sweeps_real_planners_and_records_its_choice(tmp_path, monkeypatch) -> None:
    from sim import corpora

    monkeypatch.setattr(corpora, "BUILTIN_CORPUS_NAMES", ())  # the evaluation-scene refusal is tested below
    shards = _critical_scenes(tmp_path)
    selection = tune_w_risk([str(s) for s in shards], tmp_path / "sweep", grid=(0.5, 500.0), also=(),
                            workers=1, progress=False)
    record = json.loads((tmp_path / "sweep" / SELECTION_FILE).read_text())
    assert record["chosen_w_risk"] == selection.chosen_w_risk == 0.5  # 500 all but stops the ego
    heavy = next(r for r in record["sweep"] if r["w_risk"] == 500.0)
    assert heavy["progress_vs_noap"] < 0.9 and not heavy["eligible"]
    assert record["scenes"]["count"] == 2 and record["evaluation_scenes_in_validation"] == 0
    assert set(record["checkpoints"]) == {"learned-raw", "learned-augmented"}
    assert all(entry["data"] for entry in record["checkpoints"].values())
    again = tune_w_risk([str(s) for s in shards], tmp_path / "sweep", grid=(0.5, 500.0), also=(), workers=1,
                        progress=False)  # resumed: nothing reruns, the same choice
    assert again.rows == selection.rows


def test_validation_scenes_from_an_evaluation_corpus_are_refused(builtin_corpus, tmp_path, monkeypatch) -> None:
    from sim import corpora

    monkeypatch.setattr(corpora, "BUILTIN_CORPUS_NAMES", (corpora.LEGACY_CORPUS,))
    with pytest.raises(ValueError, match="in a built-in evaluation corpus"):
        tune_w_risk([str(builtin_corpus)], tmp_path / "sweep", grid=(0.5,), progress=False)
    assert not (tmp_path / "sweep").exists()


def test_the_default_w_risk_is_the_shipped_selection_for_the_shipped_checkpoints() -> None:
    """Retraining a risk net without choosing w_risk again fails here: the choice names the data it was made on."""
    import torch

    from risk.learned import CHECKPOINT_DIR
    from sim.planning.optimizer import OptimizerConfig

    record = json.loads((CHECKPOINT_DIR / "w_risk_selection.json").read_text())
    assert OptimizerConfig().w_risk == record["chosen_w_risk"]
    chosen = next(r for r in record["sweep"]
                  if r["method"] == record["method"] and r["w_risk"] == record["chosen_w_risk"])
    assert chosen["eligible"] and record["evaluation_scenes_in_validation"] == 0
    for name, entry in record["checkpoints"].items():
        shipped = torch.load(CHECKPOINT_DIR / f"{name}.pt", map_location="cpu", weights_only=False)
        assert shipped["data_hash"] == entry["data"], name


def _strings(value):
    if isinstance(value, dict):
        for key, item in value.items():
            yield key
            yield from _strings(item)
    elif isinstance(value, list):
        for item in value:
            yield from _strings(item)
    elif isinstance(value, str):
        yield value


def test_the_selection_record_holds_no_temporary_or_absolute_paths(tmp_path) -> None:
    """The shipped record named checkpoints in a temporary folder (/tmp/p1k/ckdir/...): the writer keeps paths
    inside the repository relative to it and any other by its name alone, and the shipped file does so too."""
    from risk.learned import CHECKPOINT_DIR
    from sim.engine.tuning import record_path

    assert record_path(CHECKPOINT_DIR / "learned-raw.pt") == "risk/checkpoints/learned-raw.pt"
    assert record_path(tmp_path / "ckdir" / "learned-raw.pt") == "learned-raw.pt"
    assert record_path(tmp_path / "sweep") == "sweep"
    record = json.loads((CHECKPOINT_DIR / "w_risk_selection.json").read_text())
    paths = [s for s in _strings(record) if s.startswith("/") or "tmp/" in s]
    assert not paths, paths
    assert record["chosen_w_risk"] == 2.0 and record["checkpoints"]["learned-raw"]["data"] == "4cf6c2fc9f39d1bf"
