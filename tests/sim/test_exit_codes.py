"""riskmap run's exit status means something (0 done, 1 failures or skipped inputs, 2 usage), and what can be
checked before the first episode is checked then: checkpoints, their sensor, config, seeds, workers, output."""

from __future__ import annotations

import pytest

from scenarios.womd import write_scenarios
from sim.cli import EXIT_ERROR, EXIT_OK, EXIT_USAGE, main
from sim.config import RunConfig
from sim.engine.runner import PreflightError, preflight
from tests.sim.test_open_loop import _scene, _track


@pytest.fixture()
def shard(tmp_path):
    path = tmp_path / "scenes.tfrecord"
    write_scenarios(path, [_scene([_track(0.0, 0.0, 8.0, 0.0), _track(70.0, 0.0, 1.0, 0.0)], scenario_id="ok")])
    return path


@pytest.fixture()
def failing_shard(tmp_path):
    path = tmp_path / "failing.tfrecord"
    write_scenarios(path, [_scene([_track(0.0, 0.0, 8.0, 0.0)], scenario_id="moving"),
                           _scene([_track(0.0, 0.0, 0.0, 0.0)], scenario_id="parked")])  # no ego: a failed row
    return path


def _config(tmp_path, text: str):
    path = tmp_path / "run.toml"
    path.write_text("[open_loop]\nplan_steps = 5\n" + text)
    return str(path)


def _run(tmp_path, *args: str) -> int:
    return main(["run", "--quiet", "--workers", "1", "--out", str(tmp_path / "run"), *args])


def test_help_documents_the_exit_status(capsys) -> None:
    for argv in (["--help"], ["run", "--help"]):
        with pytest.raises(SystemExit):
            main(argv)
        out = capsys.readouterr().out
        assert "exit status:" in out and "some episodes failed or some inputs were skipped" in out
        assert "usage error" in out and "143" in out


def test_all_done_is_0(tmp_path, shard) -> None:
    assert _run(tmp_path, "--method", "noap", "--scenes", str(shard), "--config", _config(tmp_path, "")) == EXIT_OK


def test_failed_episodes_are_1_and_listed(tmp_path, failing_shard, capsys) -> None:
    code = _run(tmp_path, "--method", "noap", "--scenes", str(failing_shard), "--config", _config(tmp_path, ""))
    captured = capsys.readouterr()
    assert code == EXIT_ERROR
    assert "episode parked noap seed 0 failed" in captured.err and "1 failed" in captured.out


def test_skipped_inputs_are_1_and_listed(tmp_path, shard, capsys) -> None:
    empty = tmp_path / "empty.tfrecord"
    empty.write_bytes(b"")
    code = _run(tmp_path, "--method", "noap", "--scenes", str(shard), str(empty), "--config", _config(tmp_path, ""))
    captured = capsys.readouterr()
    assert code == EXIT_ERROR
    assert f"skipped {empty}" in captured.err and "1 input(s) skipped" in captured.out


@pytest.mark.parametrize("argv", [["--seeds", "-1"], ["--workers", "0"], ["--workers", "-1"], ["--seeds", "x"]])
def test_bad_seeds_and_workers_are_usage_errors(tmp_path, shard, argv, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        _run(tmp_path, "--method", "noap", "--scenes", str(shard), *argv)
    assert exit_info.value.code == EXIT_USAGE
    assert not (tmp_path / "run").exists()


def test_negative_seeds_are_refused_by_the_config_itself() -> None:
    with pytest.raises(ValueError, match="seeds must be >= 0"):
        RunConfig(seeds=(0, -1))
    with pytest.raises(PreflightError, match="workers"):
        preflight(RunConfig(), "unused", workers=0)


@pytest.mark.torch
@pytest.mark.parametrize("content", [b"", b"not a torch file", None])
def test_a_missing_or_corrupt_opbp_checkpoint_is_refused_before_the_first_episode(tmp_path, shard, capsys,
                                                                                  content) -> None:
    checkpoint = tmp_path / "informer.pt"
    if content is not None:
        checkpoint.write_bytes(content)
    config = _config(tmp_path, f'[method_configs.opbp]\ncheckpoint = "{checkpoint}"\n')
    code = _run(tmp_path, "--method", "opbp", "--scenes", str(shard), "--config", config)
    err = capsys.readouterr().err
    assert code == EXIT_USAGE
    assert str(checkpoint) in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()  # nothing ran, nothing written


@pytest.mark.torch
def test_a_corrupt_risk_checkpoint_names_its_file(tmp_path, shard, capsys, monkeypatch) -> None:
    checkpoints = tmp_path / "checkpoints"
    checkpoints.mkdir()
    (checkpoints / "learned-raw.pt").write_bytes(b"PK\x03\x04 cut short")
    monkeypatch.setenv("RISKMAP_RISK_CHECKPOINT_DIR", str(checkpoints))
    code = _run(tmp_path, "--method", "o-risk", "--scenes", str(shard), "--config", _config(tmp_path, ""))
    err = capsys.readouterr().err
    assert code == EXIT_USAGE
    assert str(checkpoints / "learned-raw.pt") in err and len(err.strip().splitlines()) == 1


@pytest.mark.torch
def test_a_sensor_the_checkpoint_was_not_trained_for_is_refused_before_the_first_episode(tmp_path, shard,
                                                                                         capsys) -> None:
    config = _config(tmp_path, "[fov]\nnum_rays = 90\n")
    code = _run(tmp_path, "--method", "o-risk", "--scenes", str(shard), "--config", config)
    err = capsys.readouterr().err
    assert code == EXIT_USAGE and "FovConfig.num_rays" in err
    assert not (tmp_path / "run").exists()


def test_an_unwritable_output_is_refused_before_the_first_episode(tmp_path, shard, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    code = main(["run", "--quiet", "--method", "noap", "--scenes", str(shard), "--out", str(blocker / "run")])
    assert code == EXIT_USAGE and f"output {blocker / 'run'}" in capsys.readouterr().err


def test_a_bad_config_and_an_unknown_method_are_usage_errors(tmp_path, shard, capsys) -> None:
    assert _run(tmp_path, "--method", "nope", "--scenes", str(shard)) == EXIT_USAGE
    assert "unknown method" in capsys.readouterr().err
    assert _run(tmp_path, "--scenes", str(shard), "--config", _config(tmp_path, "bogus = 1\n")) == EXIT_USAGE
    assert "bogus" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_method_whose_extra_is_not_installed_is_a_usage_error_naming_it(tmp_path, shard) -> None:
    """An install without torch (no ``ml`` extra) runs noap, and refuses ``ours`` before anything runs, naming the
    package and the extra: one line, no traceback (it used to be a ModuleNotFoundError traceback)."""
    import subprocess
    import sys
    from pathlib import Path

    blocked = ("import sys; sys.modules['torch'] = None; from sim.cli import main; "
               "sys.exit(main(sys.argv[1:]))")
    argv = [sys.executable, "-c", blocked, "run", "--quiet", "--workers", "1", "--scenes", str(shard),
            "--protocol", "open"]
    root = Path(__file__).resolve().parents[2]
    refused = subprocess.run([*argv, "--method", "ours", "--out", str(tmp_path / "ours")], cwd=root,
                             capture_output=True, text=True, timeout=300)
    assert refused.returncode == EXIT_USAGE, refused.stderr
    assert "method ours: needs torch" in refused.stderr and '".[ml]"' in refused.stderr
    assert "Traceback" not in refused.stderr and not (tmp_path / "ours").exists()
    ran = subprocess.run([*argv, "--method", "noap", "--out", str(tmp_path / "noap")], cwd=root,
                         capture_output=True, text=True, timeout=300)
    assert ran.returncode == EXIT_OK, ran.stderr


def test_only_a_missing_extra_becomes_the_one_line_and_our_own_import_errors_stay_errors() -> None:
    from sim.engine.runner import missing_extra

    assert '".[ml]"' in missing_extra(ModuleNotFoundError("No module named 'torch'", name="torch"))
    assert '".[sim]"' in missing_extra(ImportError("libsumo", name="libsumo.libsumo"))
    assert missing_extra(ImportError("cannot import name 'x' from 'risk.learned'", name="risk.learned")) is None


@pytest.mark.torch
def test_a_corrupt_hidden_agent_checkpoint_is_refused_before_the_first_episode(tmp_path, shard, capsys) -> None:
    checkpoint = tmp_path / "generator.pt"
    checkpoint.write_bytes(b"not a torch file")
    config = _config(tmp_path, f'[hidden]\ngenerator = "diffusion"\ncheckpoint = "{checkpoint}"\n')
    code = _run(tmp_path, "--method", "noap", "--scenes", str(shard), "--config", config)
    err = capsys.readouterr().err
    assert code == EXIT_USAGE and not (tmp_path / "run").exists()
    assert "hidden agents (diffusion): cannot load" in err and str(checkpoint) in err and "Traceback" not in err
