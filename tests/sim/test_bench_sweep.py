"""``riskmap bench sweep``'s split of a sweep's time into start-up, steady state and tail (``phases``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.bench.bench_sweep import phases
from sim.engine.sweep import ChunkTiming, SweepResult


def test_phases_split_start_up_steady_rate_and_tail_per_worker() -> None:
    """Worker a: a 3 s first chunk of 4 episodes from 1 s, then 8 episodes in 4 s, to 8 s; worker b: a 2 s first
    chunk of 2 from 1 s, then 4 episodes in 4 s, to 7 s, and 1 s idle until a ends."""
    result = SweepResult(Path("."), [], "local", dispatch_s=0.5, dispatch_cpu_s=0.25, driver_cpu_s=0.5)
    result.chunk_log = [
        ChunkTiming("b", 2, 1.0, 3.0, 3.0, 1.0), ChunkTiming("a", 4, 1.0, 4.0, 4.0, 2.0),
        ChunkTiming("a", 4, 4.0, 6.0, 6.0, 1.0), ChunkTiming("b", 4, 3.0, 7.0, 7.0, 2.0),
        ChunkTiming("a", 4, 6.0, 8.0, 8.0, 1.0)]
    got = phases(result)
    assert got["plan_s"] == 0.5 and got["workers_seen"] == 2 and got["end_s"] == 8.0
    assert got["startup_s"] == pytest.approx(1.0)  # both began their first chunk at 1 s
    assert got["first_chunk_s"] == pytest.approx((3.0 + 2.0) / 2)
    assert got["steady_episodes_per_s"] == pytest.approx(8 / 4 + 4 / 4)  # a: 8 in 4 s after 4 s; b: 4 in 4 s after 3 s
    assert got["tail_idle_s"] == pytest.approx((0.0 + 1.0) / 2)
    assert got["first_chunk_cpu_s_per_episode"] == pytest.approx((2.0 / 4 + 1.0 / 2) / 2)
    assert got["steady_cpu_s_per_episode"] == pytest.approx((1.0 / 4 * 8 + 2.0 / 4 * 4) / 12, abs=1e-3)
    assert got["plan_cpu_s"] == 0.25 and "after_last_s" not in got
    # a 9.25 s run_sweep whose driver took 1 s of CPU: 0.75 s after the last chunk's end at 8.5 s, 0.25 s of it CPU
    assert phases(result, 9.25, 1.0) == got | {"after_last_s": 0.75, "after_last_cpu_s": 0.25}
