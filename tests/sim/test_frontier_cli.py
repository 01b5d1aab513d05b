"""``riskmap frontier`` end to end on two real critical scenes: files, resume, and numbers equal to the rows'."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim.engine.frontier import frontier_from_dict, frontier_rows

pytestmark = [pytest.mark.sumo, pytest.mark.torch]
ROOT = Path(__file__).parents[2]


# the corpus is built by the frontier itself, once for both of its sweeps
SPEC = '''name = "tiny"
protocols = ["open_loop"]
seeds = [0]
[scenes.build]
family = "critical"
n = 2
seed = 13
scenes_per_map = 1
workers = 0
[frontier]
methods = ["ours"]
weights = [0.5, 8.0]
baselines = ["noap"]
fractions = [0.5]
'''


def test_frontier_runs_both_sweeps_and_its_numbers_are_the_rows(tmp_path):
    spec_path = tmp_path / "frontier.toml"
    spec_path.write_text(SPEC)
    out = tmp_path / "fr"
    command = [sys.executable, "-m", "sim.cli", "frontier", str(spec_path), "--out", str(out), "--quiet", "--json"]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    analysis = json.loads(done.stdout)
    for name in ("frontier.json", "frontier.txt", "frontier-all.png", "frontier.html"):
        assert (out / name).is_file(), name
    assert len(list((out / "risk" / "corpora").glob("*/manifest.json"))) == 1
    assert not (out / "baselines" / "corpora").exists()  # built once, for both sweeps
    rows = frontier_rows(frontier_from_dict(__import__("tomllib").loads(spec_path.read_text())), out)
    assert len(rows) == 2 * 2 + 2 and set(rows["status"]) == {"ok"}  # 2 scenes x (2 weights + noap)
    entry = analysis["protocols"]["open_loop"]["all"]
    noap = rows[rows["method"] == "noap"]
    assert entry["noap_progress_m"] == pytest.approx(noap["progress_m"].mean())
    for curve in entry["curves"]:
        mine = rows[(rows["method"] == curve["method"]) & (rows["weight"] == curve["weight"])]
        assert curve["progress_m"]["mean"] == pytest.approx(mine["progress_m"].mean())
        assert curve["stuck"]["mean"] == pytest.approx(mine["stuck"].mean())
    again = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert again.returncode == 0 and json.loads(again.stdout) == analysis  # resumed: nothing re-run, same numbers


def test_the_pool_rate_example_spec_is_the_open_loop_frontier_on_seed_4242s_mixed_corpus():
    from sim.engine.frontier import load_frontier_spec

    spec = load_frontier_spec(ROOT / "examples" / "pool_rate.toml")
    build = spec.risk.scenes.build
    assert (build.family, build.n, build.seed, build.hazard_prevalence) == ("critical", 40, 4242, 0.5)
    assert spec.risk.scenes.limit == 20
    assert spec.methods == ("ours", "o-risk") and spec.baseline_methods == ("noap",)
    assert tuple(spec.fractions) == (0.90, 0.95) and spec.risk.base.protocols == ("open_loop",)
