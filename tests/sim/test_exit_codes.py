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

    # torch not found by the import system, as where it is not installed (a None in sys.modules instead trips
    # scipy's array-API probes, which look torch up there)
    blocked = ("import importlib.abc, sys\n"
               "class NoTorch(importlib.abc.MetaPathFinder):\n"
               "    def find_spec(self, name, path=None, target=None):\n"
               "        if name == 'torch' or name.startswith('torch.'):\n"
               "            raise ModuleNotFoundError(f'No module named {name!r}', name=name)\n"
               "sys.meta_path.insert(0, NoTorch())\n"
               "from sim.cli import main; sys.exit(main(sys.argv[1:]))")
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


# --------------------------------------------------------------------------------------------
# one exit-code rule (issue 30 item 11): 2 for anything refused before an episode runs
# --------------------------------------------------------------------------------------------


def test_a_missing_scenes_file_is_a_usage_error(tmp_path, shard, capsys) -> None:
    missing = tmp_path / "nope.tfrecord"
    code = _run(tmp_path, "--method", "noap", "--scenes", str(shard), str(missing), "--config", _config(tmp_path, ""))
    assert code == EXIT_USAGE  # was 1, as a skipped input
    assert f"--scenes: {missing}: no such file or directory" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_start_step_past_the_scene_is_refused_naming_field_value_protocol_and_length(tmp_path, shard,
                                                                                       capsys) -> None:
    """``start_step = 95`` on 91-step scenes put a raw IndexError in every row; now refused before any episode."""
    code = _run(tmp_path, "--method", "noap", "--scenes", str(shard), "--config",
                _config(tmp_path, "start_step = 95\n"))
    err = capsys.readouterr().err
    assert code == EXIT_USAGE
    assert "[open_loop] start_step = 95" in err and "open_loop" in err and "'ok' has 91 steps" in err
    assert "at most 89" in err
    assert not (tmp_path / "run").exists()
    assert _run(tmp_path, "--method", "noap", "--scenes", str(shard), "--config",
                _config(tmp_path, "start_step = 89\n")) == EXIT_OK  # the last step that leaves one to plan


def _spec(tmp_path, shard, text: str = 'methods = ["noap"]\n', open_loop: str = ""):
    path = tmp_path / "spec.toml"
    path.write_text(f'name = "t"\n{text}[scenes]\npaths = ["{shard}"]\n[config.open_loop]\nplan_steps = 5\n{open_loop}')
    return str(path)


def test_a_missing_or_wrongly_typed_sweep_spec_is_a_usage_error(tmp_path, shard, capsys) -> None:
    sweep = ["sweep", "--quiet", "--no-report", "--out", str(tmp_path / "sweep")]
    assert main([*sweep[:1], str(tmp_path / "nope.toml"), *sweep[1:]]) == EXIT_USAGE  # was 1
    assert "cannot read sweep spec" in capsys.readouterr().err
    assert main([*sweep[:1], _spec(tmp_path, shard, 'methods = "noap"\n'), *sweep[1:]]) == EXIT_USAGE  # was 1
    assert "methods: expected a list, got str" in capsys.readouterr().err
    assert main([*sweep[:1], _spec(tmp_path, tmp_path / "nope.tfrecord"), *sweep[1:]]) == EXIT_USAGE
    assert "no such file or directory" in capsys.readouterr().err
    assert not (tmp_path / "sweep").exists()
    # a start_step past the scenes' end: refused before the first episode of the sweep too
    assert main([*sweep[:1], _spec(tmp_path, shard, open_loop="start_step = 95\n"), *sweep[1:]]) == EXIT_USAGE
    assert "[open_loop] start_step = 95" in capsys.readouterr().err


LOCK_HOLDER = """
import sys, time
from results.store import ResultStore, RunManifest
ResultStore(sys.argv[1]).open(RunManifest.create({}, {}, (0,)))
print("locked", flush=True)
time.sleep(60)
"""


def test_a_locked_out_is_a_usage_error(tmp_path, shard, capsys) -> None:
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "run"
    holder = subprocess.Popen([sys.executable, "-c", LOCK_HOLDER, str(out)], cwd=root, stdout=subprocess.PIPE,
                              text=True, env={"PYTHONPATH": str(root), "PATH": "/usr/bin:/bin"})
    try:
        assert holder.stdout.readline().strip() == "locked"
        code = _run(tmp_path, "--method", "noap", "--scenes", str(shard), "--config", _config(tmp_path, ""))
    finally:
        holder.kill()
        holder.wait()
    assert code == EXIT_USAGE  # was 1
    assert "is in use by riskmap run" in capsys.readouterr().err  # the lock rule names the holder


@pytest.mark.parametrize("argv, hint", [
    (["--method", "nopa"], "unknown method(s) ['nopa'] (did you mean 'noap'?)"),
    (["--method", "noap", "--protocol", "opne"], "unknown protocol 'opne' (did you mean 'open'?)"),
])
def test_typos_of_a_method_or_protocol_get_a_hint(tmp_path, shard, capsys, argv, hint) -> None:
    assert _run(tmp_path, "--scenes", str(shard), *argv) == EXIT_USAGE
    assert hint in capsys.readouterr().err


def test_a_typo_of_a_config_key_gets_a_hint(tmp_path, shard, capsys) -> None:
    config = tmp_path / "typo.toml"
    config.write_text("[optimizer]\nw_rsik = 1.0\n")
    assert _run(tmp_path, "--method", "noap", "--scenes", str(shard), "--config", str(config)) == EXIT_USAGE
    assert "unknown key(s) ['w_rsik'] (did you mean 'w_risk'?)" in capsys.readouterr().err
    assert main(["sweep", _spec(tmp_path, shard, 'methods = ["noap"]\n[grid]\n"optimizer.w_rsik" = [1.0]\n'),
                 "--dry-run"]) == EXIT_USAGE
    assert "(did you mean 'w_risk'?)" in capsys.readouterr().err
