"""A risk dataset's files: its description names the scenes ``scenario_ids``, and older files still load."""

from __future__ import annotations

import json

import numpy as np

from risk.dataset import DatasetConfig, RiskDataset


def _tiny_dataset() -> RiskDataset:
    b, n = 2, 3  # samples, anchors
    return RiskDataset(fov=np.zeros((b, 4), np.float32), polylines=np.zeros((b, 1, 2, 3), np.float32),
                       polyline_kind=np.zeros((b, 1), np.int64), polyline_mask=np.ones((b, 1), bool),
                       anchors=np.zeros((b, n, 2), np.float32), labels=np.zeros((b, n, 1), np.float32),
                       label_mask=np.ones((b, n, 1), bool), scene=np.array([0, 1], np.int64),
                       step=np.array([0, 2], np.int64), scene_ids=("left_turn-s0-00000-t1", "t_junction-s0-00001-t3"),
                       val_scenes=np.array([1], np.int64), config=DatasetConfig(), hash="0123456789abcdef")


def test_the_description_says_scenario_ids_and_a_file_saying_scene_ids_still_loads(tmp_path):
    dataset = _tiny_dataset()
    path = dataset.save(tmp_path)
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["scenario_ids"] == list(dataset.scene_ids) and "scene_ids" not in meta
    meta["scene_ids"] = meta.pop("scenario_ids")  # as written before the rename
    path.with_suffix(".json").write_text(json.dumps(meta))
    loaded = RiskDataset.load(path, DatasetConfig())
    assert loaded.scene_ids == dataset.scene_ids
    np.testing.assert_array_equal(loaded.val_scenes, dataset.val_scenes)
