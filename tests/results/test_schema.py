"""docs/results_schema.md against what the loaders return: every column documented, every documented column there."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import results

SCHEMA = Path(__file__).resolve().parents[2] / "docs" / "results_schema.md"


def _documented(section: str) -> dict[str, str]:
    """column -> where, from the table under heading ``section``."""
    text = SCHEMA.read_text().split(f"## {section}", 1)[1].split("\n## ", 1)[0]
    out = {}
    for line in text.splitlines():
        match = re.match(r"^\| (`[^|]+`) \| (\w+) \|", line)
        if match:
            for name in re.findall(r"`([^`]+)`", match.group(1)):
                out[name] = match.group(2)
    return out


@pytest.mark.sumo
def test_the_schema_page_lists_exactly_the_columns_of_an_open_and_a_closed_loop_sweep(builtin_corpus, tmp_path) -> None:
    from sim.engine import sweep

    first = next(iter(__import__("scenarios.womd", fromlist=["iter_scenarios"]).iter_scenarios(builtin_corpus)))
    spec = sweep.spec_from_dict({"methods": ["noap"], "protocols": ["open_loop", "closed_loop"],
                                 "scenes": {"paths": [str(builtin_corpus)], "scenario_ids": [first.scenario_id]},
                                 "config": {"open_loop": {"plan_steps": 10}, "closed_loop": {"max_steps": 10}},
                                 "grid": {"optimizer.w_risk": [0.5]}}, "schema test")
    result = sweep.run_sweep(spec, tmp_path / "sweep", workers=1, progress=False)
    assert result.done == 2 and result.failed == 0, result.failures
    episodes = results.load_sweep(tmp_path / "sweep")
    documented = _documented("Episode rows")
    columns = set(episodes.columns)
    undocumented = sorted(c for c in columns if c not in documented and not c.startswith("knob."))
    assert undocumented == [], f"columns missing from {SCHEMA.name}: {undocumented}"
    everywhere = {c for c, where in documented.items() if where in ("all", "sweep", "failed")} - {"knob.<key>"}
    assert sorted(everywhere - columns) == [], f"documented but not returned: {sorted(everywhere - columns)}"
    for protocol, short, other in (("open_loop", "open", "closed"), ("closed_loop", "closed", "open")):
        rows = episodes[episodes["protocol"] == protocol]
        own = {c for c, where in documented.items() if where == short}
        assert all(c in rows and rows[c].notna().all() for c in own), protocol
        foreign = {c for c, where in documented.items() if where == other}
        assert all(c not in rows or rows[c].isna().all() for c in foreign), f"a {other}-only column on {protocol}"
    assert "knob.optimizer.w_risk" in episodes
    steps = results.load_steps(tmp_path / "sweep" / "points" / episodes["point_id"].iloc[0])
    assert set(steps.columns) == set(_documented("Step rows"))
