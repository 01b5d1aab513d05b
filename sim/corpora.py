"""The built-in scene corpora, by name: ``critical`` (the occlusion-critical corpus, the default) and
``legacy`` (the earlier mixed corpus). Each is built on first use by ``sim.corpus`` and cached.
"""

from __future__ import annotations

from pathlib import Path

from results.store import config_hash
from scenarios.provenance import cache_path

DEFAULT_CORPUS = "critical"
"""The built-in corpus ``riskmap run`` uses by default (``--scenes builtin:critical``)."""
LEGACY_CORPUS = "legacy"
MIXED_CORPUS = "mixed"
MIXED_HAZARD_PREVALENCE = 0.17
"""[-] The mixed corpus's share of critical scenes: the one measured rate of how often an occluded approach
meets a hidden conflicting agent that this project has, 16.7 % (167 of the 1,000 scenes of the risk model's
view-uncertainty training pool, whose ego's view into its path is blocked, hold a logged occluded interaction).
It is synthetic traffic's rate and likely high: 0 of the 9 real WOMD scenes at hand pass the selection."""
BUILTIN_CORPUS_NAMES = (DEFAULT_CORPUS, LEGACY_CORPUS, MIXED_CORPUS)
"""Every built-in evaluation corpus: no shipped model may have trained on their scenes (``sim.engine.overlap``)."""
DEFAULT_CORPUS_SCENES = 100  # the paper's 100 evaluation scenes
BUILTIN_PREFIX = "builtin:"


def builtin_corpus_config(name: str = DEFAULT_CORPUS):  # -> sim.corpus.CorpusConfig
    """The config of a named built-in corpus.

    - ``critical`` (default): 100 occlusion-critical scenes, one per map, 25 of each of
      ``scenarios.critical_scenes.CRITICAL_FAMILIES`` (seed 0), each kept by ``scenarios.critical.select_scene``;
    - ``legacy``: the 40-scene corpus of SUMO-recorded traffic on the four map families (seed 0, 5 scenes
      per map, ego by ``scenarios.selection.choose_ego``) that every run used before issue 17;
    - ``mixed``: the critical corpus's 100 slots, each critical with probability ``MIXED_HAZARD_PREVALENCE``
      and otherwise one of its benign twins (interactor removed, or out of conflict): a corpus where caution
      costs progress.
    """
    from sim.corpus import CRITICAL, CorpusConfig

    if name == DEFAULT_CORPUS:
        return CorpusConfig(family=CRITICAL, n=DEFAULT_CORPUS_SCENES, seed=0, scenes_per_map=1)
    if name == LEGACY_CORPUS:
        return CorpusConfig(family="all", n=40, seed=0, scenes_per_map=5)
    if name == MIXED_CORPUS:
        return CorpusConfig(family=CRITICAL, n=DEFAULT_CORPUS_SCENES, seed=0, scenes_per_map=1,
                            hazard_prevalence=MIXED_HAZARD_PREVALENCE)
    raise ValueError(f"unknown built-in corpus {name!r}; known: {', '.join(BUILTIN_CORPUS_NAMES)}")


def resolve_scene_paths(paths: list[str], progress: bool = True) -> list[str]:
    """Scene paths with every ``builtin:NAME`` replaced by that built-in corpus's directory."""
    return [str(default_corpus(progress, name=p[len(BUILTIN_PREFIX):])) if p.startswith(BUILTIN_PREFIX) else p
            for p in paths]


def default_corpus(progress: bool = True, cache_dir: str | Path | None = None, name: str = DEFAULT_CORPUS) -> Path:
    """A built-in scene corpus by name (``builtin_corpus_config``), built on first use and cached.

    It lives under ``$RISKMAP_CACHE_DIR/corpus/<config hash>-<builder code hash>`` (default
    ``~/.cache/riskmap``): a corpus is reused only by the same config and the same scene-building code
    (``sim.corpus.builder_fingerprint``). One whose manifest is present is complete (the builder writes
    it last).
    """

    from sim.corpus import build_corpus, builder_fingerprint

    config = builtin_corpus_config(name)
    root = Path(cache_dir) if cache_dir else cache_path()
    out = root / "corpus" / f"{config_hash(config.to_dict())}-{builder_fingerprint()}"
    if not (out / "manifest.json").is_file():
        summary = build_corpus(config, out, progress=progress)
        if summary.num_scenes == 0:
            raise ValueError(f"the built-in corpus at {out} has no scene: {summary.rejection_counts}")
    return out
