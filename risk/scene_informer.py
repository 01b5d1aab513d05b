"""A small Scene-Informer-style occluded-agent predictor (Lange, Li and Kochenderfer, ICRA 2024).

Scene Informer encodes observed agents' histories and map polylines as vectors, queries the scene
with anchors in occluded regions that may meet the ego's path, and predicts per anchor an occupancy
probability and K likely future trajectories with their probabilities, trained with occupancy
cross-entropy plus a winner-take-all mixture loss. This is that shape at CPU size (the inputs and
labels are ``risk.occlusion_data``):

1. Encoders: agents: an MLP over each agent's flattened H-step history; polylines: a point-wise MLP,
   max-pooled over the points (PointNet / VectorNet style); anchors: an MLP over their features. Map
   points and anchors also get sin/cos features of their position (a Fourier encoding), so that
   neighbouring anchors 2.5 m apart are told apart.
2. Decoder: ``num_layers`` blocks of anchor -> scene cross-attention, anchor self-attention and a
   feed-forward layer (pre-norm residual).
3. Heads per anchor: occupancy logit (1), mode logits (S), trajectories (S, F, 2) in the anchor's lane
   frame [m].
4. Loss (Scene Informer sec. III-D): ``BCE(occupancy)`` over real anchors, plus over occupied anchors the
   winner-take-all regression (smooth L1 on the mode nearest the target by masked ADE) and the mode
   cross-entropy with the winner as its class: ``L = L_occ + w_reg L_reg + w_mode L_mode``.

torch is imported lazily (only here in ``risk``): importing this module does not import it.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from risk.occlusion_data import (
    AGENT_FEATURES,
    ANCHOR_FEATURES,
    POLYLINE_FEATURES,
    Dataset,
    OcclusionDatasetConfig,
    OcclusionFeatureConfig,
    SceneFeatures,
)
from scenarios.provenance import code_version, read_checkpoint, write_checkpoint

CHECKPOINT_DIR = Path(__file__).parent / "checkpoints"
CHECKPOINT_FORMAT = "riskmap.scene_informer/1"
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "scene_informer.pt"


@dataclass(frozen=True)
class ModelConfig:
    """The network (stored in the checkpoint; with ``features`` it rebuilds the model).

    Attributes:
        features: the input/label config the model was trained on.
        d_model: D, token width.
        num_heads: attention heads.
        num_layers: decoder blocks.
        num_modes: S, trajectories per anchor (WOMD / Scene Informer: 6).
        dropout: in attention and feed-forward layers.
        fourier_bands: sin/cos bands of anchor and map positions (down to a 100 m / 2^(bands-1) wavelength).
    """

    features: OcclusionFeatureConfig = field(default_factory=OcclusionFeatureConfig)
    d_model: int = 64
    num_heads: int = 4
    num_layers: int = 2
    num_modes: int = 6
    dropout: float = 0.0
    fourier_bands: int = 6

    def __post_init__(self) -> None:
        if self.d_model % self.num_heads:
            raise ValueError(f"ModelConfig: d_model {self.d_model} is not a multiple of num_heads {self.num_heads}")
        if self.num_modes < 1 or self.num_layers < 1:
            raise ValueError("ModelConfig: num_modes and num_layers must be >= 1")


@dataclass(frozen=True)
class PredictorTrainConfig:
    """Training (``riskmap train opbp``).

    Attributes:
        epochs, batch_size, lr, weight_decay: AdamW optimisation.
        w_reg, w_mode: loss weights of the regression and mode terms (the occupancy term has 1).
        seed: initialisation and batch order.
        history_dropout: probability of truncating a sample's history to a random length (the planner
            only knows what it has observed since the episode began).
        occupancy_pos_weight: weight of the occupied anchors in the occupancy cross-entropy. Scene Informer
            balances occupied and free occlusions by sampling them with a set probability; a weight does
            the same for every anchor of every sample (1: the unweighted loss of the first checkpoint).
    """

    epochs: int = 12
    batch_size: int = 16
    lr: float = 2e-3
    weight_decay: float = 1e-4
    w_reg: float = 1.0
    w_mode: float = 0.5
    seed: int = 0
    history_dropout: float = 0.5
    occupancy_pos_weight: float = 8.0


@functools.cache
def _model_class() -> type:
    """The torch module (defined on first use so that importing this module does not import torch)."""
    import torch
    from torch import nn

    def mlp(d_in: int, d: int) -> nn.Module:
        return nn.Sequential(nn.Linear(d_in, d), nn.ReLU(), nn.Linear(d, d))

    def fourier(xy, bands: int):  # type: ignore[no-untyped-def]
        """(..., 2) scaled positions -> (..., 4 bands): sin and cos at 2^k pi, k < bands (fine positions)."""
        freq = math.pi * 2.0 ** torch.arange(bands, dtype=xy.dtype, device=xy.device)  # (bands,)
        angle = (xy[..., None] * freq).flatten(-2)  # (..., 2 bands)
        return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)

    class Block(nn.Module):
        def __init__(self, d: int, heads: int, dropout: float) -> None:
            super().__init__()
            self.cross = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
            self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
            self.ff = nn.Sequential(nn.Linear(d, 2 * d), nn.ReLU(), nn.Dropout(dropout), nn.Linear(2 * d, d))
            self.n1, self.n2, self.n3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)

        def forward(self, q, scene, scene_pad, anchor_pad):  # type: ignore[no-untyped-def]
            h = self.n1(q)
            q = q + self.cross(h, scene, scene, key_padding_mask=scene_pad, need_weights=False)[0]  # (B, N, D)
            h = self.n2(q)
            q = q + self.self_attn(h, h, h, key_padding_mask=anchor_pad, need_weights=False)[0]  # (B, N, D)
            return q + self.ff(self.n3(q))

    class SceneInformer(nn.Module):
        def __init__(self, config: ModelConfig) -> None:
            super().__init__()
            f, d = config.features, config.d_model
            self.config = config
            self.agent_enc = mlp(f.history_steps * AGENT_FEATURES, d)
            self.point_enc = mlp(POLYLINE_FEATURES + 4 * config.fourier_bands, d)
            self.poly_out = mlp(d, d)
            self.anchor_enc = mlp(ANCHOR_FEATURES + 4 * config.fourier_bands, d)
            self.type_emb = nn.Parameter(torch.zeros(2, d))  # agent / polyline token type
            self.blocks = nn.ModuleList([Block(d, config.num_heads, config.dropout) for _ in range(config.num_layers)])
            self.norm = nn.LayerNorm(d)
            self.occ_head = nn.Linear(d, 1)
            self.mode_head = nn.Linear(d, config.num_modes)
            self.traj_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(),
                                           nn.Linear(d, config.num_modes * f.future_points * 2))

        def forward(self, agents, agent_mask, polylines, polyline_mask, anchors, anchor_mask):  # type: ignore[no-untyped-def]
            b, n = anchors.shape[:2]
            f = self.config.features
            # Step 1: encoders.
            a = self.agent_enc(agents.flatten(2)) + self.type_emb[0]  # (B, A, D)
            bands = self.config.fourier_bands
            p = self.point_enc(torch.cat([polylines, fourier(polylines[..., :2], bands)], dim=-1))  # (B, L, P, D)
            point_real = polylines.abs().sum(-1, keepdim=True) > 0  # (B, L, P, 1) padded points are zeros
            p = torch.where(point_real, p, torch.full_like(p, -1e4)).amax(dim=2)  # (B, L, D)
            p = self.poly_out(torch.where(polyline_mask[..., None], p, torch.zeros_like(p))) + self.type_emb[1]
            scene = torch.cat([a, p], dim=1)  # (B, A + L, D)
            scene_pad = ~torch.cat([agent_mask, polyline_mask], dim=1)  # (B, A + L) True = ignore
            q = self.anchor_enc(torch.cat([anchors, fourier(anchors[..., :2], bands)], dim=-1))  # (B, N, D)
            anchor_pad = ~anchor_mask
            anchor_pad = anchor_pad & anchor_mask.any(dim=1, keepdim=True)  # a sample without anchors: attend all
            # Step 2: decoder.
            for block in self.blocks:
                q = block(q, scene, scene_pad, anchor_pad)
            q = self.norm(q)
            # Step 3: heads.
            occ = self.occ_head(q).squeeze(-1)  # (B, N)
            modes = self.mode_head(q)  # (B, N, S)
            traj = self.traj_head(q).view(b, n, self.config.num_modes, f.future_points, 2) * 10.0  # (B, N, S, F, 2) [m]
            return occ, modes, traj

    return SceneInformer


def build_model(config: ModelConfig) -> Any:
    """A new (untrained) predictor."""
    return _model_class()(config)


def _tensors(arrays: dict[str, np.ndarray], index: np.ndarray | slice | None = None) -> dict[str, Any]:
    import torch

    index = slice(None) if index is None else index
    return {k: torch.as_tensor(np.ascontiguousarray(v[index])) for k, v in arrays.items()}


def loss_terms(outputs: tuple[Any, Any, Any], batch: dict[str, Any], pos_weight: float = 1.0) -> dict[str, Any]:
    """Step 4: the three loss terms (tensors) of a batch (``pos_weight``: the occupied anchors' weight)."""
    import torch
    import torch.nn.functional as F

    occ, modes, traj = outputs
    anchor_mask, occupied = batch["anchor_mask"], batch["occupied"]
    weight = torch.tensor(pos_weight, dtype=occ.dtype)
    occ_loss = F.binary_cross_entropy_with_logits(occ[anchor_mask], occupied[anchor_mask].float(),
                                                  pos_weight=weight) if anchor_mask.any() else occ.sum() * 0
    positive = occupied & anchor_mask  # (B, N)
    if not positive.any():
        zero = traj.sum() * 0
        return {"occupancy": occ_loss, "regression": zero, "mode": zero}
    pred = traj[positive]  # (Z, S, F, 2)
    target = batch["future_xy_m"][positive]  # (Z, F, 2)
    valid = batch["future_valid"][positive].float()  # (Z, F)
    err = torch.linalg.norm(pred - target[:, None], dim=-1)  # (Z, S, F)
    ade = (err * valid[:, None]).sum(-1) / valid.sum(-1, keepdim=True).clamp(min=1)  # (Z, S)
    winner = ade.argmin(dim=1)  # (Z,)
    best = pred[torch.arange(pred.shape[0]), winner]  # (Z, F, 2)
    reg = (F.smooth_l1_loss(best, target, reduction="none").sum(-1) * valid).sum() / valid.sum().clamp(min=1)
    mode = F.cross_entropy(modes[positive], winner)
    return {"occupancy": occ_loss, "regression": reg, "mode": mode}


def _truncate_history(agents: np.ndarray, rng: np.random.Generator, probability: float) -> np.ndarray:
    """(B, A, H, 7): each sample's history cut, with ``probability``, to its last 1..H steps."""
    out = agents.copy()
    h = agents.shape[2]
    for b in np.flatnonzero(rng.random(agents.shape[0]) < probability):
        keep = int(rng.integers(1, h + 1))
        out[b, :, : h - keep] = 0.0
    return out


@dataclass(frozen=True)
class Evaluation:
    """Held-out metrics (Scene Informer's: occupancy AUROC; minADE / minFDE over S modes of occupied anchors).

    Attributes:
        auroc: occupancy AUROC over real anchors.
        min_ade_m, min_fde_m: [m] over occupied anchors (FDE at the last valid future point).
        num_anchors, num_occupied: counts; ``num_samples``, ``num_scenes``.
        positive_rate: occupied share of anchors (the AUROC's base rate).
    """

    auroc: float
    min_ade_m: float
    min_fde_m: float
    num_anchors: int
    num_occupied: int
    num_samples: int
    num_scenes: int
    positive_rate: float


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve by the Mann-Whitney rank statistic (ties get mid-ranks); NaN if one class."""
    from scipy.stats import rankdata

    labels = np.asarray(labels, bool)
    pos, neg = int(labels.sum()), int((~labels).sum())
    if pos == 0 or neg == 0:
        return math.nan
    ranks = rankdata(scores)
    return float((ranks[labels].sum() - pos * (pos + 1) / 2) / (pos * neg))


def predict_arrays(model: Any, arrays: dict[str, np.ndarray], batch_size: int = 64) -> tuple[np.ndarray, ...]:
    """Occupancy probabilities (B, N), mode probabilities (B, N, S), trajectories (B, N, S, F, 2) [m]."""
    import torch

    model.eval()
    occ, modes, traj = [], [], []
    inputs = ("agents", "agent_mask", "polylines", "polyline_mask", "anchors", "anchor_mask")
    with torch.no_grad():
        for lo in range(0, arrays["agents"].shape[0], batch_size):
            batch = _tensors({k: arrays[k] for k in inputs}, slice(lo, lo + batch_size))
            o, m, t = model(*(batch[k] for k in inputs))
            occ.append(torch.sigmoid(o).numpy())
            modes.append(torch.softmax(m, dim=-1).numpy())
            traj.append(t.numpy())
    return np.concatenate(occ), np.concatenate(modes), np.concatenate(traj)


def evaluate(model: Any, dataset: Dataset) -> Evaluation:
    """Occupancy AUROC and minADE / minFDE of ``model`` on ``dataset`` (e.g. its held-out split)."""
    a = dataset.arrays
    occ, _, traj = predict_arrays(model, a)
    mask = a["anchor_mask"]
    positive = a["occupied"] & mask
    pred, target, valid = traj[positive], a["future_xy_m"][positive], a["future_valid"][positive]  # (Z, S, F, 2) ...
    err = np.linalg.norm(pred - target[:, None], axis=-1)  # (Z, S, F)
    counts = np.maximum(valid.sum(-1), 1)  # (Z,)
    ade = (err * valid[:, None]).sum(-1) / counts[:, None]  # (Z, S)
    last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)  # (Z,) last valid point
    fde = err[np.arange(err.shape[0]), :, last]  # (Z, S)
    z = int(positive.sum())
    return Evaluation(auroc=auroc(occ[mask], a["occupied"][mask]),
                      min_ade_m=float(ade.min(1).mean()) if z else math.nan,
                      min_fde_m=float(fde.min(1).mean()) if z else math.nan,
                      num_anchors=int(mask.sum()), num_occupied=z, num_samples=dataset.num_samples,
                      num_scenes=len(set(dataset.scene_ids.tolist())),
                      positive_rate=float(positive.sum() / max(mask.sum(), 1)))


def train_predictor(dataset: Dataset, model_config: ModelConfig | None = None,
                    train_config: PredictorTrainConfig | None = None, progress: bool = True,
                    log: Any = None) -> tuple[Any, dict[str, Any]]:
    """Train on ``dataset``'s "train" split, validating on its "val" split after every epoch.

    One torch thread (the machine is shared). Returns the model and a history dict (per-epoch losses
    and validation metrics).
    """
    import torch
    from tqdm import tqdm

    model_config = model_config or ModelConfig()
    train_config = train_config or PredictorTrainConfig()
    torch.set_num_threads(1)
    torch.manual_seed(train_config.seed)
    rng = np.random.default_rng(train_config.seed)
    model = build_model(model_config)
    optimizer = torch.optim.AdamW(model.parameters(), lr=train_config.lr, weight_decay=train_config.weight_decay)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=max(train_config.epochs, 1))
    train_set, val_set = dataset.subset("train"), dataset.subset("val")
    if train_set.num_samples == 0:
        raise ValueError("train: the dataset has no training sample")
    history: dict[str, list] = {"loss": [], "val_auroc": [], "val_min_ade_m": [], "val_min_fde_m": []}
    bar = tqdm(range(train_config.epochs), desc="train opbp", unit="epoch", disable=not progress, file=sys.stderr)
    inputs = ("agents", "agent_mask", "polylines", "polyline_mask", "anchors", "anchor_mask")
    for _ in bar:
        model.train()
        order = rng.permutation(train_set.num_samples)
        total, batches = 0.0, 0
        for lo in range(0, len(order), train_config.batch_size):
            index = np.sort(order[lo: lo + train_config.batch_size])
            arrays = {k: v[index] for k, v in train_set.arrays.items()}
            arrays["agents"] = _truncate_history(arrays["agents"], rng, train_config.history_dropout)
            batch = _tensors(arrays)
            terms = loss_terms(model(*(batch[k] for k in inputs)), batch, train_config.occupancy_pos_weight)
            loss = terms["occupancy"] + train_config.w_reg * terms["regression"] + train_config.w_mode * terms["mode"]
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            optimizer.step()
            total += float(loss.detach())
            batches += 1
        schedule.step()
        history["loss"].append(total / max(batches, 1))
        if val_set.num_samples:
            ev = evaluate(model, val_set)
            history["val_auroc"].append(ev.auroc)
            history["val_min_ade_m"].append(ev.min_ade_m)
            history["val_min_fde_m"].append(ev.min_fde_m)
            bar.set_postfix(loss=f"{history['loss'][-1]:.3f}", auroc=f"{ev.auroc:.3f}", minade=f"{ev.min_ade_m:.2f}")
        else:
            bar.set_postfix(loss=f"{history['loss'][-1]:.3f}")
        if log is not None:
            log(history)
    return model, history


# --------------------------------------------------------------------------------------------
# Checkpoints: the weights with the config and the training provenance
# --------------------------------------------------------------------------------------------


def _config_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """A (nested) frozen config from its ``asdict``; unknown keys raise ValueError."""
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown key(s) {unknown} in the checkpoint")
    values = {}
    for name, value in data.items():
        if name == "features":
            value = _config_from_dict(OcclusionFeatureConfig, value)
        elif isinstance(value, list):
            value = tuple(value)
        values[name] = value
    return cls(**values)


def save_checkpoint(path: str | Path, model: Any, provenance: dict[str, Any]) -> Path:
    """Write the weights, ``ModelConfig`` and ``provenance`` (data hash, seed, epochs, code version...)."""
    import torch

    state = {k: v.detach().to(torch.float32).clone() for k, v in model.state_dict().items()}
    return write_checkpoint(path, {"format": CHECKPOINT_FORMAT, "model_config": asdict(model.config),
                                   "provenance": json.loads(json.dumps(provenance, default=str)), "state_dict": state})


@dataclass(frozen=True)
class LoadedPredictor:
    """A predictor rebuilt from a checkpoint file alone.

    Attributes:
        model: the torch module, in eval mode.
        config: its ``ModelConfig`` (``config.features`` gives the inputs it expects).
        provenance: how it was trained.
        path: the file.
        sha256: of the file.
    """

    model: Any
    config: ModelConfig
    provenance: dict[str, Any]
    path: Path
    sha256: str


def load_checkpoint(path: str | Path | None = None) -> LoadedPredictor:
    """The predictor of ``path`` (default: the shipped ``risk/checkpoints/scene_informer.pt``)."""
    path = Path(path) if path else DEFAULT_CHECKPOINT
    if not path.is_file():
        raise ValueError(f"no Scene Informer checkpoint at {path}; train one with `riskmap train opbp`")
    data = read_checkpoint(path, CHECKPOINT_FORMAT, "Scene Informer")
    config = _config_from_dict(ModelConfig, data["model_config"])
    model = build_model(config)
    model.load_state_dict(data["state_dict"])
    model.eval()
    return LoadedPredictor(model, config, data["provenance"], path, hashlib.sha256(path.read_bytes()).hexdigest())


def predict_one(model: Any, features: SceneFeatures) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One pose: occupancy (N,), mode probabilities (N, S), trajectories (N, S, F, 2) [m] in the anchor frames."""
    arrays = {k: getattr(features, k)[None] for k in ("agents", "agent_mask", "polylines", "polyline_mask",
                                                      "anchors", "anchor_mask")}
    occ, modes, traj = predict_arrays(model, arrays, batch_size=1)
    return occ[0], modes[0], traj[0]


def train_and_save(scenes: list, out: str | Path, dataset_config: OcclusionDatasetConfig | None = None,
                   model_config: ModelConfig | None = None, train_config: PredictorTrainConfig | None = None,
                   cache_dir: str | Path | None = None, progress: bool = True,
                   corpus: str = "") -> tuple[Path, Evaluation, dict[str, Any]]:
    """Build the dataset of ``scenes``, train, evaluate on the held-out scenes, write the checkpoint."""
    dataset_config = dataset_config or OcclusionDatasetConfig()
    model_config = model_config or ModelConfig(features=dataset_config.features)
    if model_config.features != dataset_config.features:
        raise ValueError("train_and_save: the model's feature config differs from the dataset's")
    train_config = train_config or PredictorTrainConfig()
    from risk.occlusion_data import build_dataset

    start = time.perf_counter()
    dataset = build_dataset(scenes, dataset_config, cache_dir=cache_dir, progress=progress)
    model, history = train_predictor(dataset, model_config, train_config, progress=progress)
    evaluation = evaluate(model, dataset.subset("val")) if (dataset.split == "val").any() else None
    train_eval = evaluate(model, dataset.subset("train"))
    provenance = {
        "data_hash": dataset.content_hash, "corpus": corpus, "num_samples": dataset.num_samples,
        "train_scenes": sorted(set(dataset.scene_ids[dataset.split == "train"].tolist())),
        "val_scenes": sorted(set(dataset.scene_ids[dataset.split == "val"].tolist())),
        "seed": train_config.seed, "epochs": train_config.epochs, "train_config": asdict(train_config),
        "dataset_config": dataset_config.to_dict(), "code_version": code_version(),
        "torch_threads": 1, "wall_time_s": time.perf_counter() - start,
        "final_loss": history["loss"][-1],
        "val": asdict(evaluation) if evaluation else None, "train": asdict(train_eval),
    }
    from scenarios.provenance import RECORD_KEY, scenes_record

    by_split = {split: set(dataset.scene_ids[dataset.split == split].tolist()) for split in ("train", "val")}
    provenance[RECORD_KEY] = scenes_record([s for s in scenes if s.scenario_id in by_split["train"]],
                                           [s for s in scenes if s.scenario_id in by_split["val"]])
    path = save_checkpoint(out, model, provenance)
    return path, evaluation, provenance
