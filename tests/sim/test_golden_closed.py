"""The closed loop's rows and step tables on a few built-in scenes are the same as when the golden files were
written (``tests/sim/golden/closed_loop_*``): SUMO traffic, the ego's route, insertions of generated hidden
agents (``rule``, two per episode), collisions and end reasons, for NOAP, the worst-case phantom method and
Ours (the learned risk map: its features, network and decoding, step by step).

The open-loop goldens (``test_golden.py``) cannot see a change of the closed loop's mechanics; these can. A
change that moves a number here is a change of results and must say so: ``python -m tests.sim.test_golden_closed``
rewrites the files (with the reason in the commit message). Floats compare to ``test_golden``'s tolerances.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from scenarios.womd import iter_scenarios, write_scenarios
from sim.config import RunConfig, run_hidden
from sim.engine.runner import run
from tests.sim.test_golden import FLOAT_FORMAT, GOLDEN, _episodes, _steps, column_differences

EPISODES = GOLDEN / "closed_loop_episodes.csv"
STEPS = GOLDEN / "closed_loop_steps.csv.gz"
NUM_SCENES = 6
CONFIG = RunConfig(protocols=("closed_loop",), methods=("noap", "wc-phantom", "ours"),
                   hidden=run_hidden(generator="rule", num_agents=2))
TIMING = ("wall_time_s", "solve_time", "step_median_ms", "code_version", "traceback", "created")

pytestmark = pytest.mark.sumo


def _run(corpus: Path, out: Path) -> Path:
    shard = out.parent / "scenes.tfrecord"
    write_scenarios(shard, [s for _, s in zip(range(NUM_SCENES), iter_scenarios(str(corpus)), strict=False)])
    run([str(shard)], out, CONFIG, progress=False, workers=2)
    return out


@pytest.fixture(scope="module")
def golden_run(tmp_path_factory, builtin_corpus):
    return _run(builtin_corpus, tmp_path_factory.mktemp("golden-closed") / "run")


def test_closed_loop_episode_rows_are_unchanged(golden_run) -> None:
    actual = _episodes(golden_run)
    assert (actual["status"] == "ok").all() and len(actual) == 3 * NUM_SCENES
    assert actual["hidden_agents_inserted"].sum() > 0  # the insertion path is exercised
    assert (actual["hidden_agents_placed"] == actual["hidden_agents_requested"]).all()  # every one asked for
    problems = column_differences(actual, pd.read_csv(EPISODES))
    assert not problems, "closed-loop episode rows differ from the golden file:\n" + "\n".join(problems)


def test_closed_loop_step_tables_are_unchanged(golden_run) -> None:
    problems = column_differences(_steps(golden_run), pd.read_csv(STEPS))
    assert not problems, "closed-loop step tables differ from the golden file:\n" + "\n".join(problems)


if __name__ == "__main__":  # python -m tests.sim.test_golden_closed: rewrite the golden files from a fresh run
    import os
    import tempfile

    from sim.corpora import default_corpus

    with tempfile.TemporaryDirectory() as tmp:
        corpus = default_corpus(progress=False, cache_dir=os.environ.get("RISKMAP_CACHE_DIR"), name="legacy")
        run_dir = _run(corpus, Path(tmp) / "run")
        for table, path in ((_episodes(run_dir), EPISODES), (_steps(run_dir), STEPS)):
            table[[c for c in table.columns if not any(word in c for word in TIMING)]].to_csv(
                path, index=False, float_format=FLOAT_FORMAT)
    print(f"wrote {EPISODES} and {STEPS}")
