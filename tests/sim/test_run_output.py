"""What ``riskmap run`` and ``riskmap report`` print: the table and one line per warning; a rerun that had nothing
to do says so; the report shows its progress."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.cli.main import main
from tests.sim.sweep_helpers import hand_shard


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> tuple[Path, list[str]]:
    root = tmp_path_factory.mktemp("run_output")
    shard = hand_shard(root / "s.tfrecord", n=2)
    config = root / "c.toml"
    config.write_text("[open_loop]\nplan_steps = 15\n")
    argv = ["run", "--scenes", str(shard), "--method", "noap", "srq-p", "--config", str(config),
            "--out", str(root / "run"), "--workers", "1", "--quiet"]
    return root / "run", argv


def test_a_run_prints_the_table_and_one_line_for_its_rules_and_a_rerun_says_nothing_to_do(tiny_run, capsys):
    _, argv = tiny_run
    assert main(argv) == 0
    first = capsys.readouterr().out
    assert "nothing to do" not in first and "Progress [m]" in first
    assert "Cap rule" not in first and "--explain" in first  # the paragraphs are behind --explain
    assert max(len(line) for line in first.splitlines()) < 300
    assert main([*argv, "--explain"]) == 0
    again = capsys.readouterr().out
    assert "nothing to do: 4 episode(s) already done" in again
    assert "Cap rule" in again and "Fieller" in again


def test_the_report_shows_its_progress(tiny_run, capsys):
    run_dir, argv = tiny_run
    if not (run_dir / "episodes").is_dir():
        assert main(argv) == 0
    capsys.readouterr()
    assert main(["report", str(run_dir), "--no-animations"]) == 0
    captured = capsys.readouterr()
    assert "report" in captured.err and "100%" in captured.err  # a tqdm bar on stderr, finished
    assert captured.out.strip().endswith("report.html")
    assert main(["report", str(run_dir), "--no-animations", "--quiet"]) == 0
    assert "100%" not in capsys.readouterr().err
