"""The built-in corpus's Table I rows and step tables are the same as before the make-room refactor.

The golden files (``tests/sim/golden/``) were written from ``riskmap run --method noap srq-p`` (the
worst-case phantom method, now registered as ``wc-phantom``) on the
built-in corpus before the methods, protocols and executor were reorganised; a change that moves a
number here is a change of results and must say so (regenerate the files in the same commit, with the
reason in its message).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import results
from sim.runner import RunConfig, run

GOLDEN = Path(__file__).parent / "golden"
KEYS = ["scenario_id", "method", "seed"]

pytestmark = pytest.mark.sumo


@pytest.fixture(scope="module")
def golden_run(tmp_path_factory, builtin_corpus):
    out = tmp_path_factory.mktemp("golden") / "run"
    run([str(builtin_corpus)], out, RunConfig(methods=("noap", "wc-phantom")), progress=False, workers=2)
    return out


def _compare(actual: pd.DataFrame, expected: pd.DataFrame) -> None:
    assert len(actual) == len(expected)
    for column in expected.columns:
        a, e = actual[column].to_numpy(), expected[column].to_numpy()
        if np.issubdtype(e.dtype, np.number):
            np.testing.assert_allclose(a.astype(float), e.astype(float), rtol=1e-9, atol=1e-9, err_msg=column)
        else:
            assert (a.astype(str) == e.astype(str)).all(), column


def test_episode_rows_are_unchanged(golden_run) -> None:
    expected = pd.read_csv(GOLDEN / "builtin_open_loop_episodes.csv")
    actual = results.load(golden_run).sort_values(KEYS).reset_index(drop=True)
    assert (actual["status"] == "ok").all()
    _compare(actual[expected.columns], expected)


def test_step_tables_are_unchanged(golden_run) -> None:
    expected = pd.read_csv(GOLDEN / "builtin_open_loop_steps.csv.gz")
    actual = results.load_steps(golden_run).sort_values([*KEYS, "step"]).reset_index(drop=True)
    _compare(actual[expected.columns], expected)
