"""Privileged oracle risk models: the learned models' own training labels, as a perfect predictor would give them.

A diagnostic, not a method of the paper. ``oracle-raw`` / ``oracle-augmented`` sample the ground-truth
field that the ``raw`` / ``augmented`` datasets label their anchors from (``risk.dataset.scene_label_field``,
which ``scene_samples`` calls too: each step's own field, from the logged view at that step) at the
learned model's anchors (and predicted steps, for the time-indexed field), and hand those (F, N)
values to the learned model's own decoding (``risk.learned.anchors_to_path_risk``).
So an oracle method differs from O-Risk / Ours only in the predictor's error: where the oracle does
not beat NOAP either, the shortfall lies in the labels, the optimizer's use of them or the scenes,
not in the network.

Oracles see what no planner may see (future tracks, hidden agents). They set ``privileged`` and must
be bound to each episode's scene (``bind_episode``) by the protocol; only the open loop does that, on
the logged scene whose labels they are. Under any other protocol ``predict`` raises.
"""

from __future__ import annotations

import numpy as np

from risk.features import FeatureConfig, anchor_features
from risk.learned import LearnedConfig, anchors_to_path_risk
from risk.models import PathRisk, RiskModel, RiskQuery, register_risk_model
from scenarios.model import Scenario
from scenarios.visibility import FovConfig


class OracleRiskModel(RiskModel):
    """The label field of a data kind, sampled at the anchors (subclasses name the kind)."""

    privileged = True
    data_kind: str = ""

    def __init__(self, features: FeatureConfig | None = None, config: LearnedConfig | None = None) -> None:
        self.features = features or FeatureConfig()
        self.config = config or LearnedConfig()
        self._truth = None
        self._t0_s = 0.0
        self._scenario_id = ""

    def reset(self) -> None:
        self._truth = None

    def bind_episode(self, scenario: Scenario, ego_index: int, seed: int, fov: FovConfig | None = None) -> None:
        """Bind the scene: each step's label field is then built as that step's training sample's is
        (``risk.dataset.scene_label_field``, the augmented data's hidden agents from the logged view at
        that step, seeded by ``seed`` and the step), once per step."""
        from risk.dataset import DatasetConfig

        self._config = DatasetConfig(kind=self.data_kind, features=self.features, fov=fov or FovConfig())
        self._scenario, self._ego_index, self._seed = scenario, ego_index, seed
        self._fields: dict[int, object] = {}
        self._truth = True
        self._t0_s = float(scenario.timestamps_s[0])
        self._scenario_id = scenario.scenario_id

    def anchor_risk(self, query: RiskQuery) -> tuple[np.ndarray, np.ndarray]:
        """(F, N) label risk at the anchors (of the step's own label field), and the anchors' arc lengths (N,)."""
        from risk.dataset import anchor_labels, label_window, scene_label_field

        if self._truth is None or query.scenario_id != self._scenario_id:
            raise ValueError(f"risk model {self.name}: privileged oracle not bound to scenario "
                             f"{query.scenario_id!r} (only the open loop binds oracles to their logged scene)")
        _, anchor_xy, anchor_s = anchor_features(query.path_xy_m, query.path_s_m, query.s_now_m, query.speed_mps,
                                                 query.ego_xy_m, query.ego_yaw_rad, self.features)
        scenario = self._scenario
        step = int(np.clip(round((query.t_s - self._t0_s) / scenario.dt_s), 0, scenario.num_steps - 2))
        if step not in self._fields:
            self._fields[step] = scene_label_field(scenario, self._ego_index, self._config,
                                                   np.random.default_rng([self._seed, step]), step)
        window = label_window(scenario, step, self._config)
        labels, _ = anchor_labels(self._fields[step], anchor_xy, self.features, window.stop - window.start)
        return labels.T.astype(np.float64), anchor_s  # (F, N), (N,)

    def predict(self, query: RiskQuery) -> PathRisk:
        risk_fn, anchor_s = self.anchor_risk(query)
        return anchors_to_path_risk(risk_fn, anchor_s, self.features.future_t_s, query.s_now_m,
                                    np.asarray(query.horizon_t_s, np.float64), self.config)


@register_risk_model("oracle-raw")
class OracleRawRisk(OracleRiskModel):
    """O-Risk's training labels (logged futures only), perfectly predicted."""

    data_kind = "raw"


@register_risk_model("oracle-augmented")
class OracleAugmentedRisk(OracleRiskModel):
    """Ours' training labels (several futures plus generated hidden agents), perfectly predicted."""

    data_kind = "augmented"
