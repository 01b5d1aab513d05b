"""The main job shows an effect (issue 30 item 1): on its own scenes, its arrival-offset knob moves NOAP's
at-fault critical moments by more than their CI, and a sweep on few scenes says so."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import stats

import results
from sim.engine.sweep import MIN_SCENES_FOR_CI, format_summary, load_spec, run_sweep

pytestmark = pytest.mark.sumo
DELAY = "knob.corpus.knobs.interactor_delay_s"


def _ci(values: np.ndarray) -> tuple[float, float]:
    ci = stats.bootstrap((values,), np.mean, n_resamples=2000, method="percentile",
                         random_state=np.random.default_rng(0)).confidence_interval
    return float(ci.low), float(ci.high)


def test_the_main_job_s_arrival_offset_moves_noap_beyond_its_ci(tmp_path):
    spec = load_spec(None)
    assert {"noap", "full-obs", "ours", "o-risk", "srq-p", "opbp"} <= set(spec.base.methods)
    assert spec.scenes.build is not None and spec.scenes.build.n >= 12  # builds only the scenes it uses
    assert [k.key for k in spec.knobs] == ["corpus.knobs.interactor_delay_s"]
    # the same scenes and knob, NOAP in the open loop only: 24 episodes
    delay = next(k for k in spec.knobs if k.key == "corpus.knobs.interactor_delay_s")
    small = dataclasses.replace(spec, base=dataclasses.replace(spec.base, methods=("noap",), protocols=("open_loop",)),
                                knobs=(delay,))
    result = run_sweep(small, tmp_path / "sweep", workers=2, progress=False)
    assert result.failed == 0
    rows = results.load_sweep(tmp_path / "sweep")
    means = {}
    for value, group in rows.groupby(DELAY):
        values = group.sort_values("scenario_id")["critical_moments_at_fault"].to_numpy(float)
        means[value] = (values.mean(), *_ci(values))
    (m0, lo0, _), (m1, _, hi1) = means[min(means)], means[max(means)]
    assert m0 > m1 and lo0 > hi1, means  # the CIs do not even overlap


def test_a_sweep_on_fewer_than_ten_scenes_warns_in_its_summary(tmp_path):
    from sim.engine.sweep import SweepResult

    result = SweepResult(tmp_path, [], "local", scenes={"p-a": 4, "p-b": 12})
    text = format_summary(result)
    assert f"fewer than {MIN_SCENES_FOR_CI} scenes (p-a: 4)" in text and "p-b" not in text.split("warning")[1]
