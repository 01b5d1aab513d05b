"""The riskmap command line: inspect, render, bad input without tracebacks."""

from __future__ import annotations

import json
import struct
import subprocess
import sys

import pytest

from scenarios import womd
from sim.cli import main
from tests.scenarios.tiny import tiny_scenario


def test_help_lists_the_subcommands(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for command in ("inspect", "render", "scenes", "bench"):
        assert command in out


def test_inspect_json_prints_one_json_list_and_nothing_else(tmp_path, capsys) -> None:
    path = tmp_path / "two.tfrecord"
    womd.write_scenarios(path, [tiny_scenario("a"), tiny_scenario("b")])
    assert main(["inspect", str(path), "--json"]) == 0
    summaries = json.loads(capsys.readouterr().out)
    assert [s["scenario_id"] for s in summaries] == ["a", "b"]
    first = summaries[0]
    assert first["num_steps"] == 11 and first["num_tracks"] == 2 and first["sdc_index"] == 0
    assert first["tracks_by_type"] == {"vehicle": 1, "pedestrian": 1, "cyclist": 0, "other": 0, "unset": 0}
    assert first["map_features_by_type"] == {"lane": 3, "road_line": 1, "road_edge": 2, "stop_sign": 1,
                                             "crosswalk": 1, "speed_bump": 1, "driveway": 1, "occluder": 1}
    assert first["num_signal_lanes"] == 1 and first["has_intersection"] is False


@pytest.mark.shared
def test_inspect_real_record(womd_record_path, capsys) -> None:
    assert main(["inspect", str(womd_record_path), "--json"]) == 0
    (summary,) = json.loads(capsys.readouterr().out)
    assert summary["scenario_id"] == "637f20cafde22ff8"
    assert summary["tracks_by_type"]["vehicle"] == 70 and summary["has_intersection"] is True
    assert summary["num_signal_lanes"] == 12


def test_bad_input_is_one_line_without_traceback(tmp_path) -> None:
    path = tmp_path / "cut.tfrecord"
    womd.write_scenarios(path, [tiny_scenario("a"), tiny_scenario("b")])
    data = path.read_bytes()
    (length,) = struct.unpack_from("<Q", data, 0)
    path.write_bytes(data[: 16 + length + 50])
    result = subprocess.run([sys.executable, "-m", "sim.cli", "inspect", str(path)],
                            capture_output=True, text=True, check=False)
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    assert f"{path}: record 1: truncated" in result.stderr


def test_on_error_skip_reports_what_was_skipped(tmp_path, capsys) -> None:
    good = tmp_path / "good.tfrecord"
    womd.write_scenarios(good, [tiny_scenario("a")])
    (tmp_path / "empty.tfrecord").write_bytes(b"")
    code = main(["inspect", str(good), str(tmp_path / "empty.tfrecord"), "--json", "--on-error", "skip"])
    captured = capsys.readouterr()
    assert code == 0
    assert [s["scenario_id"] for s in json.loads(captured.out)] == ["a"]
    assert "skipped 1" in captured.err and "file is empty" in captured.err


def test_render_writes_a_png(tmp_path) -> None:
    path = tmp_path / "one.tfrecord"
    womd.write_scenarios(path, [tiny_scenario("a")])
    out = tmp_path / "fig.png"
    assert main(["render", str(path), "--scenario", "a", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["render", str(path), "--scenario", "zzz", "--out", str(out)]) == 1


@pytest.mark.sumo
@pytest.mark.shared
def test_convert_real_record_prints_the_fidelity_report(womd_record_path, tmp_path, capsys) -> None:
    out = tmp_path / "net"
    assert main(["convert", str(womd_record_path), "--out", str(out), "--json",
                 "--cache-dir", str(tmp_path / "cache")]) == 0
    reports = json.loads(capsys.readouterr().out)
    assert isinstance(reports, list) and len(reports) == 1  # a list even for one scene
    report = reports[0]
    assert report["accepted"] is True
    assert report["lane_shape_dev_mean_m"] <= 0.25 and report["lane_shape_dev_max_m"] <= 1.0
    assert report["links_preserved_frac"] >= 0.95
    for name in ("net.net.xml", "net.sumocfg", "lane_map.json", "report.json"):
        assert (out / report["scenario_id"] / name).is_file()
    assert (out / "summary.parquet").is_file()


@pytest.mark.sumo
def test_scenes_build_then_run_on_the_corpus(tmp_path, capsys) -> None:
    corpus = tmp_path / "corpus"
    assert main(["scenes", "build", "--family", "t_junction", "--n", "2", "--seed", "3", "--out", str(corpus),
                 "--workers", "0", "--scenes-per-map", "2", "--json", "--quiet",
                 "--cache-dir", str(tmp_path / "cache")]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["num_scenes"] == 2
    assert main(["run", "--method", "noap", "--scenes", str(corpus), "--out", str(tmp_path / "run"), "--quiet"]) == 0
    captured = capsys.readouterr()
    out = captured.out
    assert "noap" in out and "2 episode(s), 0 failed" in out and "3.59" in out  # the paper's row beside ours
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    overlap = manifest["model_overlap"]  # every shipped learned model, checked against the run's scenes
    assert "scenarios/checkpoints/diffusion_default.pt" in overlap and "risk/checkpoints/scene_informer.pt" in overlap
    for model, entry in overlap.items():  # a model of unknown scenes is named in a warning, never taken as clean
        assert entry["scenes_known"] or f"warning: {model}: its training scenes are unknown" in captured.err


@pytest.mark.sumo
def test_scenes_build_of_the_critical_family_checks_the_hazard_with_every_option_at_its_default(tmp_path, capsys):
    # no --workers, --pool or --hazard: each falls to CorpusConfig's default, and the critical family's NOAP check runs
    # (one scene cannot be sure to meet the 70 % hazard target: --accept-low-hazard keeps it either way)
    out = tmp_path / "crit"
    assert main(["scenes", "build", "--family", "critical", "--n", "1", "--seed", "5", "--scenes-per-map", "1",
                 "--out", str(out), "--quiet", "--cache-dir", str(tmp_path / "cache"), "--accept-low-hazard"]) == 0
    text = capsys.readouterr().out
    assert "1 scene(s) in 1 shard(s)" in text and "hazard (noap, open_loop):" in text
    assert (out / "hazard-noap" / "manifest.json").is_file()


def test_list_shows_the_registries(capsys) -> None:
    assert main(["list", "methods"]) == 0 and "noap" in capsys.readouterr().out
    assert main(["list", "metrics"]) == 0
    out = capsys.readouterr().out
    assert "ttc_min_s" in out and "risk_score" in out and "critical_moments" in out
    assert main(["list", "families"]) == 0 and "left_turn" in capsys.readouterr().out


def test_benchmarks_come_from_the_installed_package(capsys) -> None:
    from sim.cli.bench import bench_scripts

    scripts = bench_scripts()
    assert {"planner", "reader", "risk-field", "visibility", "corpus"} <= set(scripts)
    assert all(module.startswith("sim.bench.bench_") for module in scripts.values())  # no checkout paths
    assert main(["list", "benchmarks"]) == 0
    assert "planner" in capsys.readouterr().out
    assert main(["bench", "no-such-bench"]) != 0


def test_report_paired_cli_pairs_per_protocol_and_says_when_hidden_critical_is_empty(tmp_path, capsys):
    from results.store import MANIFEST_NAME
    from sim.cli import main
    from tests.results.test_paired import _two_protocols

    run = tmp_path / "run"
    (run / "episodes").mkdir(parents=True)
    (run / MANIFEST_NAME).write_text("{}")
    episodes = _two_protocols().assign(ttc_cap_s=10.0)
    episodes.to_parquet(run / "episodes" / "all.parquet", index=False)
    assert main(["report", "paired", str(run), "--pairs", "ours:noap"]) == 0
    out = capsys.readouterr().out
    assert "open " in out and "closed " in out and "Share of the noap -> full-obs gap" in out
    assert main(["report", "paired", str(run), "--pairs", "ours:noap", "--hidden-critical"]) == 0
    out = capsys.readouterr().out
    assert "open_loop: scenes where noap had a hidden agent within TTC 3 s: 1" in out
    assert "closed_loop: scenes where noap had a hidden agent within TTC 3 s: 0" in out
    empty = episodes.assign(hidden_ttc_min_s=float("inf"))
    empty.to_parquet(run / "episodes" / "all.parquet", index=False)
    assert main(["report", "paired", str(run), "--pairs", "ours:noap", "--hidden-critical"]) == 1
    err = capsys.readouterr().err
    assert "no scene" in err and "noap" in err and "nothing to pair" in err


def test_report_paired_joins_runs_of_one_config_and_refuses_a_shared_episode_that_differs(tmp_path, capsys):
    import json

    from results.store import MANIFEST_NAME
    from sim.cli import main
    from tests.results.test_paired import _two_protocols

    episodes = _two_protocols().assign(ttc_cap_s=10.0)
    runs = []
    for name, methods in (("a", ["noap", "ours"]), ("b", ["noap"])):
        run = tmp_path / name
        (run / "episodes").mkdir(parents=True)
        (run / MANIFEST_NAME).write_text(json.dumps({"config": {"methods": methods, "seeds": [0]}}))
        episodes[episodes["method"].isin(methods)].to_parquet(run / "episodes" / "all.parquet", index=False)
        runs.append(str(run))
    # NOAP in both runs, alike: counted once, the same table as one run's.
    assert main(["report", "paired", runs[0], "--pairs", "ours:noap"]) == 0
    one = capsys.readouterr().out
    assert main(["report", "paired", *runs, "--pairs", "ours:noap"]) == 0
    assert capsys.readouterr().out == one
    changed = episodes[episodes["method"] == "noap"].assign(ttc_min_s=lambda f: f["ttc_min_s"] + 1.0)
    changed.to_parquet(tmp_path / "b" / "episodes" / "all.parquet", index=False)
    assert main(["report", "paired", *runs, "--pairs", "ours:noap"]) == 2
    assert "differs between the runs" in capsys.readouterr().err
    (tmp_path / "b" / MANIFEST_NAME).write_text(json.dumps({"config": {"methods": ["noap"], "seeds": [1]}}))
    assert main(["report", "paired", *runs, "--pairs", "ours:noap"]) == 2
    assert "differ in more than their methods and protocols: seeds" in capsys.readouterr().err


@pytest.mark.sumo
def test_training_on_builtin_evaluation_scenes_is_refused(builtin_corpus, tmp_path, capsys, monkeypatch) -> None:
    from sim import corpora

    # the refusal checks every built-in corpus; here only the legacy one, so that the 100-scene critical
    # corpus is not built inside the default suite (tests/sim/test_provenance.py checks it, marked slow)
    monkeypatch.setattr(corpora, "BUILTIN_CORPUS_NAMES", (corpora.LEGACY_CORPUS,))
    for command in (["train", "generator", "--epochs", "1"], ["train", "opbp", "--epochs", "1"]):
        code = main([*command, "--scenes", str(builtin_corpus), "--out", str(tmp_path / "m.pt"), "--quiet"])
        assert code == 1, command
        assert "belong to a built-in evaluation corpus" in capsys.readouterr().err
    assert not (tmp_path / "m.pt").exists()


def test_every_report_subcommand_is_routed_as_itself_not_as_a_report_directory():
    from sim.cli import build_parser
    from sim.cli.sweep import report_subcommands, route_report_dir

    names = report_subcommands(build_parser())
    assert {"paired", "html", "frontier", "falsify"} <= set(names)
    for name in names:
        assert route_report_dir(["report", name, "runs/x"], names) == ["report", name, "runs/x"]
    assert route_report_dir(["report", "runs/x"], names) == ["report", "html", "runs/x"]
