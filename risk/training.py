"""Training the risk predictor on CPU, and its checkpoints (config + provenance, rebuildable from the file).

Paper, Implementation Details: "The network is trained with a learning rate of 1e-5 and a batch size
of 4, with the model checkpoint selected at epoch 100", on 1,000 training and 100 validation scenes
(preset ``paper``). The ``default`` preset trains the small default model in minutes on the built-in
corpus: Adam at 1e-3, batch 32, early stopping on the validation MSE.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from risk.dataset import DATA_KINDS, RiskDataset
from risk.features import FeatureConfig
from risk.predictor import PREDICTOR_PRESETS, PredictorConfig, RiskPredictor, masked_mse
from scenarios.provenance import code_version, read_checkpoint, write_checkpoint
from scenarios.render import save_figure

CHECKPOINT_FORMAT = 1


@dataclass(frozen=True)
class RiskTrainConfig:
    """How the predictor is trained.

    Attributes:
        lr: Adam learning rate.
        batch_size: samples per step.
        epochs: at most this many passes over the training samples.
        patience: stop after this many epochs without a better validation MSE (0: never stop early).
        weight_decay: Adam(W) weight decay.
        max_train_scenes, max_val_scenes: the first this many scenes of each split are used (0: all).
        seed: initial weights and batch order.
        model: the network's sizes.
    """

    lr: float = 1e-3
    batch_size: int = 32
    epochs: int = 40
    patience: int = 6
    weight_decay: float = 0.0
    max_train_scenes: int = 0
    max_val_scenes: int = 0
    seed: int = 0
    model: PredictorConfig = field(default_factory=PredictorConfig)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"RiskTrainConfig.lr: expected > 0, got {self.lr}")
        for name in ("batch_size", "epochs"):
            if getattr(self, name) < 1:
                raise ValueError(f"RiskTrainConfig.{name}: expected >= 1, got {getattr(self, name)}")
        for name in ("patience", "max_train_scenes", "max_val_scenes"):
            if getattr(self, name) < 0:
                raise ValueError(f"RiskTrainConfig.{name}: expected >= 0, got {getattr(self, name)}")


TRAIN_PRESETS = {
    "default": RiskTrainConfig(),
    "paper": RiskTrainConfig(lr=1e-5, batch_size=4, epochs=100, patience=0, max_train_scenes=1000,
                             max_val_scenes=100, model=PREDICTOR_PRESETS["paper"]),
}


def train_preset(name: str) -> RiskTrainConfig:
    if name not in TRAIN_PRESETS:
        raise ValueError(f"unknown training preset {name!r}; known: {', '.join(TRAIN_PRESETS)}")
    return TRAIN_PRESETS[name]


# --------------------------------------------------------------------------------------------
# Tensors
# --------------------------------------------------------------------------------------------


INPUTS = ("fov", "polylines", "polyline_kind", "polyline_mask", "anchors")


def dataset_tensors(dataset: RiskDataset, indices: np.ndarray) -> dict[str, torch.Tensor]:
    """The samples ``indices`` as tensors (inputs, ``labels``, ``label_mask``)."""
    return {name: torch.from_numpy(np.ascontiguousarray(getattr(dataset, name)[indices]))
            for name in (*INPUTS, "labels", "label_mask")}


def _limit_scenes(dataset: RiskDataset, indices: np.ndarray, max_scenes: int) -> np.ndarray:
    if max_scenes <= 0:
        return indices
    scenes = np.unique(dataset.scene[indices])[:max_scenes]
    return indices[np.isin(dataset.scene[indices], scenes)]


@torch.inference_mode()
def evaluate_mse(model: RiskPredictor, tensors: dict[str, torch.Tensor], batch_size: int = 256) -> float:
    """The masked MSE of ``model`` over all samples of ``tensors`` (pooled over labelled entries)."""
    model.eval()
    total, count = 0.0, 0.0
    n = tensors["fov"].shape[0]
    for start in range(0, n, batch_size):
        batch = {k: v[start:start + batch_size] for k, v in tensors.items()}
        prediction = model(*(batch[k] for k in INPUTS))
        weight = batch["label_mask"].float()
        total += float(((prediction - batch["labels"]) ** 2 * weight).sum())
        count += float(weight.sum())
    return total / max(count, 1.0)


def zero_predictor_mse(tensors: dict[str, torch.Tensor]) -> float:
    """The masked MSE of predicting zero risk everywhere: the floor a net must beat to have learned anything."""
    return float((tensors["labels"] ** 2 * tensors["label_mask"]).sum() / tensors["label_mask"].sum())


@torch.inference_mode()
def predict_dataset(model: RiskPredictor, dataset: RiskDataset, indices: np.ndarray,
                    batch_size: int = 256, clear_rays: bool = False) -> np.ndarray:
    """(B', N, F) float32 predictions of ``model`` for the samples ``indices`` of ``dataset``.

    ``clear_rays``: every ray clear to the sensor's range (scaled distance 1), the all-rays-clear
    ablation of ``risk.calibration.rays_clear_ablation``.
    """
    model.eval()
    out = []
    for start in range(0, indices.size, batch_size):
        batch = dataset_tensors(dataset, indices[start:start + batch_size])
        if clear_rays:
            batch["fov"] = torch.ones_like(batch["fov"])
        out.append(model(*(batch[k] for k in INPUTS)).numpy())
    if not out:
        return np.zeros((0, dataset.config.features.num_anchors, dataset.config.features.num_future), np.float32)
    return np.concatenate(out)


@dataclass
class TrainResult:
    """A trained model, its best validation MSE and the loss history per epoch."""

    model: RiskPredictor
    val_mse: float
    best_epoch: int
    train_mse: list[float]
    val_history: list[float]
    seconds: float
    num_train_samples: int
    num_val_samples: int
    meta: dict[str, Any] = field(default_factory=dict)


def train_risk_model(dataset: RiskDataset, config: RiskTrainConfig | None = None,
                     progress: bool = False) -> TrainResult:
    """Train on the dataset's training scenes, early-stopping on its validation scenes (one CPU thread).

    The weights of the epoch with the lowest validation MSE are kept (the last epoch where there is no
    validation split).
    """
    config = config or RiskTrainConfig()
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    train_idx, val_idx = dataset.split_indices()
    train_idx = _limit_scenes(dataset, train_idx, config.max_train_scenes)
    val_idx = _limit_scenes(dataset, val_idx, config.max_val_scenes)
    if train_idx.size == 0:
        raise ValueError(f"dataset {dataset.hash}: no training sample")
    model = RiskPredictor(config.model, dataset.config.features)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    train_t = dataset_tensors(dataset, train_idx)
    val_t = dataset_tensors(dataset, val_idx) if val_idx.size else None
    best_state, best_val, best_epoch = None, math.inf, -1
    train_hist: list[float] = []
    val_hist: list[float] = []
    stale = 0
    start = time.perf_counter()
    epochs = range(config.epochs)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(epochs, desc=f"train risk ({dataset.config.kind})", unit="epoch")
        epochs = bar
    n = train_idx.size
    for epoch in epochs:
        model.train()
        order = torch.randperm(n, generator=generator)
        total, count = 0.0, 0.0
        for first in range(0, n, config.batch_size):
            pick = order[first:first + config.batch_size]
            batch = {k: v[pick] for k, v in train_t.items()}
            prediction = model(*(batch[k] for k in INPUTS))
            loss = masked_mse(prediction, batch["labels"], batch["label_mask"])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            weight = float(batch["label_mask"].sum())
            total += float(loss.detach()) * weight
            count += weight
        train_hist.append(total / max(count, 1.0))
        val = evaluate_mse(model, val_t) if val_t is not None else train_hist[-1]
        val_hist.append(val)
        if val < best_val - 1e-9:
            best_val, best_epoch, stale = val, epoch, 0
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            stale += 1
        if bar is not None:
            bar.set_postfix(train=f"{train_hist[-1]:.5f}", val=f"{val:.5f}", best=f"{best_val:.5f}")
        if config.patience and stale >= config.patience:
            break
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return TrainResult(model=model, val_mse=best_val, best_epoch=best_epoch, train_mse=train_hist,
                       val_history=val_hist, seconds=time.perf_counter() - start,
                       num_train_samples=int(train_idx.size), num_val_samples=int(val_idx.size))


# --------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------


def save_checkpoint(path: str | os.PathLike[str], result: TrainResult, dataset: RiskDataset,
                    config: RiskTrainConfig, preset: str = "", weights_dtype: str = "float32",
                    scene_hashes: dict[str, Any] | None = None, recipe: dict[str, Any] | None = None) -> Path:
    """The model with everything needed to rebuild and audit it (written atomically).

    ``scene_hashes`` is the ``scenarios.provenance.scenes_record`` of the dataset's scenes (train and
    validation), kept at the top level so ``riskmap run`` can count the evaluation scenes it has seen.

    ``weights_dtype`` "float16" halves the file (loading casts back to float32); ``val_mse`` is then
    that of the stored weights (``val_mse_float32`` the trained one's). ``recipe``: how the
    training scenes and data were made (commands, pool), stored as is.
    """
    payload = {
        "format": CHECKPOINT_FORMAT,
        "model_config": result.model.config.to_dict(),
        "feature_config": result.model.features.to_dict(),
        "data_kind": dataset.config.kind,
        "data_hash": dataset.hash,
        "dataset_config": dataset.config.describe(),
        "num_scenes": len(dataset.scene_ids),
        "num_train_samples": result.num_train_samples,
        "num_val_samples": result.num_val_samples,
        "train_config": {**dataclasses.asdict(config), "model": config.model.to_dict()},
        "preset": preset,
        "seed": config.seed,
        "epochs_run": len(result.train_mse),
        "best_epoch": result.best_epoch,
        "val_mse": result.val_mse,
        "train_history": result.train_mse,
        "val_history": result.val_history,
        "train_seconds": result.seconds,
        "code_version": code_version(),
        "torch_version": str(torch.__version__),
        "weights_dtype": weights_dtype,
        "recipe": dict(recipe or {}),
        "state_dict": result.model.state_dict(),
    }
    if scene_hashes is not None:
        from scenarios.provenance import RECORD_KEY

        payload[RECORD_KEY] = scene_hashes
    if weights_dtype == "float16":
        payload["state_dict"] = {k: v.half() if v.is_floating_point() else v for k, v in payload["state_dict"].items()}
        stored = RiskPredictor(result.model.config, result.model.features)
        stored.load_state_dict(payload["state_dict"])  # cast back, as load_checkpoint does
        _, val_idx = dataset.split_indices()
        val_idx = _limit_scenes(dataset, val_idx, config.max_val_scenes)
        if val_idx.size:
            payload["val_mse_float32"] = result.val_mse
            payload["val_mse"] = evaluate_mse(stored, dataset_tensors(dataset, val_idx))
    elif weights_dtype != "float32":
        raise ValueError(f"weights_dtype: expected float32 or float16, got {weights_dtype!r}")
    return write_checkpoint(path, payload)


def load_checkpoint(path: str | os.PathLike[str], expect_kind: str | None = None,
                    features: FeatureConfig | None = None) -> tuple[RiskPredictor, dict[str, Any]]:
    """The model of a checkpoint and its metadata; refuses one trained for another data kind or features.

    Raises:
        ValueError: unreadable format, ``data_kind`` other than ``expect_kind``, or a feature config
            other than ``features`` (naming the fields that differ).
    """
    from torch.torch_version import TorchVersion

    # checkpoints of the first format stored a TorchVersion
    payload = read_checkpoint(path, CHECKPOINT_FORMAT, "risk-predictor", safe_globals=[TorchVersion])
    kind = payload["data_kind"]
    if kind not in DATA_KINDS or (expect_kind is not None and kind != expect_kind):
        raise ValueError(f"checkpoint {path}: trained on {kind!r} data, expected {expect_kind!r}")
    trained = FeatureConfig.from_dict(payload["feature_config"])
    if features is not None and trained != features:
        differ = [k for k in trained.to_dict() if trained.to_dict()[k] != features.to_dict()[k]]
        raise ValueError(f"checkpoint {path}: trained for another feature config (differs in {differ})")
    model = RiskPredictor(PredictorConfig(**payload["model_config"]), trained)
    model.load_state_dict(payload["state_dict"])
    model.eval()
    meta = {k: v for k, v in payload.items() if k != "state_dict"}
    return model, meta


def loss_curve_png(result: TrainResult, path: str | os.PathLike[str], title: str = "") -> Path:
    """Training and validation MSE per epoch (log scale), the best epoch marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    epochs = np.arange(1, len(result.train_mse) + 1)
    ax.plot(epochs, result.train_mse, label="train MSE")
    ax.plot(epochs, result.val_history, label="validation MSE")
    if result.best_epoch >= 0:
        ax.axvline(result.best_epoch + 1, color="grey", ls=":", label=f"best (epoch {result.best_epoch + 1})")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("MSE")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    return save_figure(fig, path)
