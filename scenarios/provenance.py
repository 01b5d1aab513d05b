"""Which scenes a learned model has seen: content hashes of its training and validation scenes.

Every shipped learned model (the risk nets, the diffusion generator, the OPBP predictor) stores a
``scenes_record`` of the scenes it was trained and validated on, keyed by scene id, valued by the
scene's content hash (``scene_hash``, the same hash a run's manifest gives each evaluation scene).
``riskmap run`` compares a run's scene hashes with every shipped model's record
(``sim.provenance``): an evaluation scene a model has seen is counted in the manifest and named in a
warning. The hash is defined here, once: ``sim.runner.scenario_hash`` is this function, so a change
to the hash changes every record and every run the same way (records name their hash, ``SCENE_HASH_NAME``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from scenarios.model import Scenario

SCENE_HASH_NAME = "canonical-16"
"""The name of the scene hash below, stored with every record so a record of another hash is not compared."""
RECORD_KEY = "scene_hashes"
"""Where a checkpoint keeps its ``scenes_record`` (top level, or in its ``provenance``)."""


def scene_hash(scenario: Scenario) -> str:
    """The scene's identity (``scenarios.identity.scenario_hash``: a canonical encoding, float noise below
    WOMD's precision does not change it)."""
    from scenarios.identity import scenario_hash

    return scenario_hash(scenario)


def scenes_record(train: Iterable[Scenario], val: Iterable[Scenario] = ()) -> dict[str, Any]:
    """What a checkpoint stores about its data: ``{"hash": name, "train": {id: hash}, "val": {id: hash}}``."""
    return {"hash": SCENE_HASH_NAME, "train": {s.scenario_id: scene_hash(s) for s in train},
            "val": {s.scenario_id: scene_hash(s) for s in val}}


def seen_scene_hashes(record: Mapping[str, Any] | None) -> dict[str, str] | None:
    """hash -> scene id of every scene a ``scenes_record`` names (train and val); None if the record is
    missing or of another hash (the model's scenes are then unknown)."""
    if not record or record.get("hash") != SCENE_HASH_NAME:
        return None
    seen: dict[str, str] = {}
    for split in ("train", "val"):
        for scene_id, digest in dict(record.get(split) or {}).items():
            seen[str(digest)] = str(scene_id)
    return seen


def checkpoint_scenes_record(checkpoint: Mapping[str, Any]) -> dict[str, Any] | None:
    """The ``scenes_record`` of a loaded checkpoint dictionary: top-level ``scene_hashes`` (the risk nets'
    layout) or ``provenance["scene_hashes"]`` (the generator's and the OPBP predictor's); None if it has none."""
    record = checkpoint.get(RECORD_KEY)
    if record is None:
        record = dict(checkpoint.get("provenance") or {}).get(RECORD_KEY)
    return dict(record) if isinstance(record, Mapping) else None
