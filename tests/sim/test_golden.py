"""The built-in corpus's Table I rows and step tables are the same as before the make-room refactor.

The golden files (``tests/sim/golden/``) were written from ``riskmap run --method noap srq-p`` (the
worst-case phantom method, now registered as ``wc-phantom``) on the
built-in corpus before the methods, protocols and executor were reorganised; a change that moves a
number here is a change of results and must say so (regenerate the files in the same commit, with the
reason in its message): ``python -m tests.sim.test_golden`` rewrites them.

Every column of the golden files is compared, and every column that differs is reported (with its
number of differing rows and the first of them), not only the first. Strings and integers compare
exactly; floats to ``RTOL``/``ATOL`` below, with infinities and NaNs in the same places. The
tolerance is well above the float noise between machines (1e-8 in ``rms_jerk_mps3``, a third difference
divided by dt^3) and far below anything a table prints (2-3 decimals).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import results
from sim.config import RunConfig
from sim.engine.runner import run

GOLDEN = Path(__file__).parent / "golden"
KEYS = ["scenario_id", "method", "seed"]
RTOL = 1e-6  # relative tolerance of float columns
ATOL = 1e-6  # absolute tolerance of float columns (in each column's own unit)

pytestmark = pytest.mark.sumo


EPISODES = GOLDEN / "builtin_open_loop_episodes.csv"
STEPS = GOLDEN / "builtin_open_loop_steps.csv.gz"
FLOAT_FORMAT = "%.12g"


def _run(corpus: Path, out: Path) -> Path:
    run([str(corpus)], out, RunConfig(methods=("noap", "wc-phantom")), progress=False, workers=2)
    return out


def _corpus() -> Path:
    import os

    from sim.corpora import default_corpus

    return default_corpus(progress=False, cache_dir=os.environ.get("RISKMAP_CACHE_DIR"))


@pytest.fixture(scope="module")
def golden_run(tmp_path_factory, builtin_corpus):
    return _run(builtin_corpus, tmp_path_factory.mktemp("golden") / "run")


def _episodes(run_dir: Path) -> pd.DataFrame:
    return results.load(run_dir).sort_values(KEYS).reset_index(drop=True)


def _steps(run_dir: Path) -> pd.DataFrame:
    return results.load_steps(run_dir).sort_values([*KEYS, "step"]).reset_index(drop=True)


def column_differences(actual: pd.DataFrame, expected: pd.DataFrame) -> list[str]:
    """One line per column of ``expected`` that ``actual`` lacks or differs in (empty when they agree)."""
    if len(actual) != len(expected):
        return [f"{len(actual)} rows, expected {len(expected)}"]
    problems = []
    for column in expected.columns:
        if column not in actual.columns:
            problems.append(f"{column}: missing")
            continue
        a, e = actual[column].to_numpy(), expected[column].to_numpy()
        if np.issubdtype(e.dtype, np.floating) or (np.issubdtype(e.dtype, np.number) and e.dtype != a.dtype):
            a, e = a.astype(float), e.astype(float)
            same_special = (np.isnan(a) & np.isnan(e)) | (np.isinf(a) & (a == e))
            finite = np.isfinite(a) & np.isfinite(e)
            close = np.zeros(len(e), bool)
            close[finite] = np.abs(a[finite] - e[finite]) <= ATOL + RTOL * np.abs(e[finite])
            bad = ~(same_special | close)
        else:
            bad = a.astype(str) != e.astype(str)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            got, want = (v.item() if isinstance(v, np.generic) else v for v in (a[i], e[i]))
            problems.append(f"{column}: {int(bad.sum())} of {len(e)} rows differ (first: row {i}, "
                            f"{got!r} vs expected {want!r})")
    return problems


def test_comparison_reports_every_differing_column() -> None:
    expected = pd.DataFrame({"name": ["a", "b"], "x": [1.0, np.inf], "n": [1, 2], "y": [0.5, np.nan]})
    actual = expected.assign(name=["a", "c"], x=[1.0 + 2e-6, np.inf], y=[0.5 + 1e-7, np.nan])
    assert column_differences(expected.copy(), expected) == []
    assert column_differences(actual, expected) == [
        "name: 1 of 2 rows differ (first: row 1, 'c' vs expected 'b')",
        "x: 1 of 2 rows differ (first: row 0, 1.000002 vs expected 1.0)"]
    assert column_differences(actual.drop(columns="n"), expected) == [
        "name: 1 of 2 rows differ (first: row 1, 'c' vs expected 'b')",
        "x: 1 of 2 rows differ (first: row 0, 1.000002 vs expected 1.0)", "n: missing"]


def test_episode_rows_are_unchanged(golden_run) -> None:
    expected = pd.read_csv(EPISODES)
    actual = _episodes(golden_run)
    assert (actual["status"] == "ok").all()
    problems = column_differences(actual, expected)
    assert not problems, "episode rows differ from the golden file:\n" + "\n".join(problems)


def test_step_tables_are_unchanged(golden_run) -> None:
    expected = pd.read_csv(STEPS)
    problems = column_differences(_steps(golden_run), expected)
    assert not problems, "step tables differ from the golden file:\n" + "\n".join(problems)


if __name__ == "__main__":  # python -m tests.sim.test_golden: rewrite the golden files from a fresh run
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        run_dir = _run(_corpus(), Path(tmp) / "run")
        columns = pd.read_csv(EPISODES, nrows=0).columns
        _episodes(run_dir)[columns].to_csv(EPISODES, index=False, float_format=FLOAT_FORMAT)
        step_columns = pd.read_csv(STEPS, nrows=0).columns
        _steps(run_dir)[step_columns].to_csv(STEPS, index=False, float_format=FLOAT_FORMAT)
    print(f"wrote {EPISODES} and {STEPS}")
