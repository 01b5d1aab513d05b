"""The pool-rate table (issue 28 item 4) from the outputs of ``examples/pool_rate.sh OUT``.

    python examples/pool_rate_table.py OUT [TAG ...] [--json]

Per tag (pool rate): the pool's share of scenes with a logged occluded interaction, both nets' validation MSE
(against the zero predictor's), the w_risk chosen per method on validation by the recorded criterion
(``sim.engine.tuning.CRITERION``), Ours - O-Risk at-fault critical moments at 0.90 and 0.95 of NOAP's progress
on all scenes (from ``frontier.json``: CI at the frontier's Bonferroni level, Holm p over its 15 comparisons),
and Ours - O-Risk at the two chosen weights (paired over scenes, 95 % bootstrap CI, sign-flip p, Holm over
the tags).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from results.frontier import _ci_mean, _paired_p, holm, scene_table
from results.store import load_sweep
from sim.engine.frontier import frontier_rows, load_frontier_spec
from sim.engine.tuning import select_weight

METRIC = "critical_moments_at_fault"
SPEC = Path(__file__).with_name("pool_rate.toml")


def pool_share(pool: Path) -> tuple[int, int]:
    rows = [json.loads(line) for line in (pool / "index.jsonl").read_text().splitlines()]
    ok = [r for r in rows if r["status"] == "ok"]
    return sum(r["num_interactions"] > 0 for r in ok), len(ok)


def row(out: Path, tag: str, frontier_dir: Path, tune_dir: Path, models: Path) -> dict:
    with_interaction, scenes = pool_share(out / f"pool_{tag}")
    entry: dict = {"tag": tag, "with_interaction": with_interaction, "scenes": scenes}
    for kind, name in (("raw", "o-risk"), ("augmented", "ours")):
        summary = json.loads((models / kind / "summary.json").read_text())
        entry[f"{name}_val_mse"] = summary["val_mse"]
        entry[f"{name}_val_mse_zero"] = summary["val_mse_zero_predictor"]
    chosen: dict = {"ours": None, "o-risk": None}  # no tuning yet: nothing chosen
    if (tune_dir / "selection.json").is_file():
        rows = load_sweep(tune_dir)
        chosen = {m: select_weight(rows, m, methods=("ours", "o-risk")).chosen_w_risk for m in chosen}
    entry["chosen"] = chosen
    analysis = json.loads((frontier_dir / "frontier.json").read_text())
    for c in analysis["comparisons"]:
        if c["subset"] == "all" and c["metric"] == METRIC and c["a"] == "ours" and c["b"] == "o-risk":
            entry[f"matched_{c['fraction']:.2f}"] = ({k: c[k] for k in ("mean_diff", "ci_low", "ci_high", "ci_level",
                                                                       "p", "p_holm")} if c["matched"]
                                                     else {"reason": c["reason"]})
    if None not in chosen.values():
        table = scene_table(frontier_rows(load_frontier_spec(SPEC), frontier_dir), (METRIC,))
        per = {m: table[(table["method"] == m) & (table["weight"] == chosen[m])].set_index("scenario_id")[METRIC]
               for m in ("ours", "o-risk")}
        common = per["ours"].index.intersection(per["o-risk"].index)
        diff = (per["ours"].loc[common] - per["o-risk"].loc[common]).to_numpy(np.float64)
        low, high = _ci_mean(diff)
        entry["at_chosen"] = {"mean_diff": float(diff.mean()), "ci_low": low, "ci_high": high, "scenes": len(common),
                              "p": _paired_p(diff)}
    return entry


def _cell(c: dict | None) -> str:
    if not c:
        return "-"
    if "reason" in c:
        return c["reason"]
    p = f", Holm p {c['p_holm']:.3f}" if "p_holm" in c else ""
    return f"{c['mean_diff']:+.2f} [{c['ci_low']:+.2f}, {c['ci_high']:+.2f}]{p}"


def main(argv: list[str]) -> int:
    as_json = "--json" in argv
    args = [a for a in argv if a != "--json"]
    out, tags = Path(args[0]), args[1:] or ["0", "0.05", "nat"]
    entries = [row(out, t, out / f"frontier_{t}", out / f"tune_{t}", out / "models" / t) for t in tags
               if (out / f"frontier_{t}" / "frontier.json").is_file()]
    tested = [e for e in entries if "at_chosen" in e]
    for e, p in zip(tested, holm([e["at_chosen"]["p"] for e in tested]), strict=True):
        e["at_chosen"]["p_holm"] = p
    if as_json:
        print(json.dumps(entries, indent=1))
        return 0
    print("| pool | with a logged occluded interaction | val MSE O-Risk / Ours (zero predictor) | chosen w O-Risk / "
          "Ours | Ours - O-Risk at 0.90 x NOAP | at 0.95 x NOAP | at the chosen weights |")
    print("|---|---|---|---|---|---|---|")
    for e in entries:
        print(f"| {e['tag']} | {e['with_interaction']} of {e['scenes']} | {e['o-risk_val_mse']:.4f} "
              f"({e['o-risk_val_mse_zero']:.4f}) / {e['ours_val_mse']:.4f} ({e['ours_val_mse_zero']:.4f}) | "
              f"{e['chosen']['o-risk']} / {e['chosen']['ours']} | {_cell(e.get('matched_0.90'))} | "
              f"{_cell(e.get('matched_0.95'))} | {_cell(e.get('at_chosen'))} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
