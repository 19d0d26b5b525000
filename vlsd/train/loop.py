"""Training the mass estimator, top to bottom: the seed paper's Table 1 options in torch.

Table 1 -> here: solver adam, initial learning rate 0.0025, gradient threshold 1, dropout 0.5,
output network "best-validation-loss" (the weights of the epoch with the lowest validation loss
are kept), validation patience unlimited unless `patience` is set. Min-max normalisation of each
feature (and of the mass) is fitted on the training set only (paper eq. 19) and travels in the
model file. Loss: RMSE of the normalised mass.

Gradient threshold: MATLAB's default GradientThresholdMethod 'l2norm' clips each learnable
parameter's gradient to norm 1 separately; `grad_clip_mode="global"` clips the norm of all
gradients together (torch's clip_grad_norm_).

Learning rate: constant (Table 1 gives only the initial value) unless `lr_drop_every` is set.

Mini-batches: the training set is reshuffled every epoch and cut into batches of exactly
`batch_size`; the remainder of each shuffle is skipped (MATLAB also drops the partial batch).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from vlsd import __version__
from vlsd.model.file import save_model
from vlsd.model.runtime import GATE_ORDER, LstmModel
from vlsd.progress import Progress
from vlsd.train.net import MassNet, to_numpy_weights, trainable_parameter_count

log = logging.getLogger(__name__)

CALLER_KEYS = ("features", "feature_units", "sample_rate_hz", "window_len")


@dataclass(frozen=True)
class TrainConfig:
    epochs: int
    batch_size: int
    lr: float = 0.0025
    dropout: float = 0.5
    grad_clip: float = 1.0
    grad_clip_mode: str = "per_parameter"  # or "global"
    seed: int = 0
    threads: int = 1  # measured faster than 2 for this small net, and far faster under load
    patience: int | None = None  # epochs without a better validation loss before stopping
    lr_drop_every: int | None = None  # MATLAB's 'piecewise' schedule: lr *= factor every N epochs
    lr_drop_factor: float = 0.1
    hidden_sizes: tuple[int, ...] = (16, 16)
    eval_batch_size: int = 4096


@dataclass
class TrainResult:
    weights: dict[str, np.ndarray]  # best-validation weights, runtime naming
    metadata: dict[str, Any]  # everything the model file needs
    history: dict[str, list[float]] = field(default_factory=dict)  # per epoch
    best_epoch: int = 0

    def model(self) -> LstmModel:
        return LstmModel(self.weights, self.metadata)

    def save(self, path: str) -> None:
        save_model(path, self.weights, self.metadata)


def _check_inputs(
    sets: dict[str, tuple[np.ndarray, np.ndarray]], config: TrainConfig, metadata: dict[str, Any]
) -> None:
    missing = [key for key in CALLER_KEYS if key not in metadata]
    if missing:
        raise ValueError(f"Expected metadata keys {list(CALLER_KEYS)}, but {missing} are missing.")
    shape = (int(metadata["window_len"]), len(metadata["features"]))
    for name, (x, y) in sets.items():
        if x.ndim != 3 or x.shape[1:] != shape or len(x) == 0:
            raise ValueError(
                f"Expected x_{name} of shape (N, {shape[0]}, {shape[1]}), got {x.shape}."
            )
        if y.shape != (len(x),):
            raise ValueError(f"Expected y_{name} of shape ({len(x)},), but got {y.shape}.")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise ValueError(f"Expected finite x_{name} and y_{name}, but got NaN or infinity.")
    if np.ptp(sets["train"][1]) <= 0:
        raise ValueError("Expected at least two different masses in y_train, but got one.")
    if config.epochs < 1 or config.batch_size < 1 or config.threads < 1:
        raise ValueError(f"Expected epochs, batch_size, threads >= 1, but got {config}.")
    if config.grad_clip_mode not in ("per_parameter", "global"):
        raise ValueError(f"Expected grad_clip_mode per_parameter or global, got {config}.")


@dataclass(frozen=True)
class MinMax:
    """Min-max normalisation fitted on the training set (features over all windows and steps,
    and the mass): paper eq. (19)."""

    feature_min: np.ndarray
    feature_max: np.ndarray
    target_min_kg: float
    target_max_kg: float

    @classmethod
    def fit(cls, x_train: np.ndarray, y_train: np.ndarray) -> MinMax:
        return cls(
            x_train.min(axis=(0, 1)).astype(np.float64),
            x_train.max(axis=(0, 1)).astype(np.float64),
            float(y_train.min()),
            float(y_train.max()),
        )

    @property
    def target_span_kg(self) -> float:
        return self.target_max_kg - self.target_min_kg

    def scale(self, x: np.ndarray, y: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        span = np.where(
            self.feature_max > self.feature_min, self.feature_max - self.feature_min, 1.0
        )
        x_norm = (x - self.feature_min) / span
        y_norm = (y - self.target_min_kg) / self.target_span_kg
        return torch.from_numpy(x_norm.astype(np.float32)), torch.from_numpy(
            y_norm.astype(np.float32)
        )

    def spec(self) -> dict[str, Any]:
        """The model file's `normalisation` entry."""
        return {
            "kind": "minmax",
            "feature_min": self.feature_min.tolist(),
            "feature_max": self.feature_max.tolist(),
            "target_min_kg": self.target_min_kg,
            "target_max_kg": self.target_max_kg,
        }


def _rmse(net: MassNet, x: torch.Tensor, y: torch.Tensor, batch: int) -> float:
    """RMSE of the normalised mass over (x, y), in evaluation mode, in batches of `batch`."""
    net.eval()
    total = 0.0
    with torch.no_grad():
        for start in range(0, len(x), batch):
            stop = start + batch
            total += float(((net(x[start:stop]) - y[start:stop]) ** 2).sum())
    return math.sqrt(total / len(x))


def _train_epoch(
    net: MassNet,
    optimizer: torch.optim.Optimizer,
    xt: torch.Tensor,
    yt: torch.Tensor,
    order: torch.Tensor,
    batch: int,
    config: TrainConfig,
) -> float:
    """One pass over the shuffled training set in full batches; returns its RMSE loss."""
    net.train()
    sum_sq, seen = 0.0, 0
    for start in range(0, len(xt) - batch + 1, batch):
        idx = order[start : start + batch]
        loss = torch.sqrt(torch.mean((net(xt[idx]) - yt[idx]) ** 2))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip_mode == "global":
            torch.nn.utils.clip_grad_norm_(net.parameters(), config.grad_clip)
        else:
            for param in net.parameters():
                torch.nn.utils.clip_grad_norm_(param, config.grad_clip)
        optimizer.step()
        sum_sq += float(loss.detach()) ** 2 * len(idx)
        seen += len(idx)
    return math.sqrt(sum_sq / seen)


def train(
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_val: np.ndarray,
    y_val: np.ndarray,
    config: TrainConfig,
    metadata: dict[str, Any],
    progress: bool = True,
) -> TrainResult:
    """Train on raw windows (N, T, F) and masses in kg (N,); keep the best-validation weights."""
    t_start = time.monotonic()
    _check_inputs({"train": (x_train, y_train), "val": (x_val, y_val)}, config, metadata)
    norm = MinMax.fit(x_train, y_train)
    xt, yt = norm.scale(x_train, y_train)
    xv, yv = norm.scale(x_val, y_val)

    # Determinism: one seed for init, shuffling and dropout; fixed threads; deterministic kernels.
    saved_threads = torch.get_num_threads()
    saved_deterministic = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(config.threads)
    torch.use_deterministic_algorithms(True)
    try:
        torch.manual_seed(config.seed)
        net = MassNet(xt.shape[2], config.hidden_sizes, config.dropout)
        log.info(
            "MassNet %s: %d trainable parameters (%d in the model file)",
            list(config.hidden_sizes),
            trainable_parameter_count(net),
            sum(a.size for a in to_numpy_weights(net).values()),
        )
        history, best_epoch, best_loss, best_weights = _epochs(
            net, xt, yt, xv, yv, config, norm.target_span_kg, progress
        )
    finally:
        torch.set_num_threads(saved_threads)
        torch.use_deterministic_algorithms(saved_deterministic)

    meta: dict[str, Any] = dict(metadata)
    meta["architecture"] = {
        "kind": "lstm",
        "n_features": int(xt.shape[2]),
        "hidden_sizes": list(config.hidden_sizes),
        "output": "last",
        "head": "linear",
        "gate_order": GATE_ORDER,
        "dropout": config.dropout,
    }
    meta["normalisation"] = norm.spec()
    meta["vlsd_version"] = __version__
    meta["training"] = {
        **{k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()},
        "epochs_run": len(history["val_loss"]),
        "best_epoch": best_epoch,
        "best_val_loss": best_loss,
        "best_val_rmse_kg": best_loss * norm.target_span_kg,
        "final_train_loss": history["train_loss"][-1],
        "n_train": int(len(xt)),
        "n_val": int(len(xv)),
        "wall_s": round(time.monotonic() - t_start, 3),
        "s_per_epoch_median": round(float(np.median(history["epoch_s"])), 4),
        "torch_version": torch.__version__,
        "trainable_parameters": trainable_parameter_count(net),
    }
    return TrainResult(best_weights, meta, history, best_epoch)


def _epochs(
    net: MassNet,
    xt: torch.Tensor,
    yt: torch.Tensor,
    xv: torch.Tensor,
    yv: torch.Tensor,
    config: TrainConfig,
    span_kg: float,
    progress: bool,
) -> tuple[dict[str, list[float]], int, float, dict[str, np.ndarray]]:
    """The epochs: learning-rate schedule, shuffle, train, validate, keep the best weights,
    stop on patience. Returns (history, best epoch, best validation loss, its weights)."""
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr)
    shuffler = torch.Generator().manual_seed(config.seed)
    n_train = len(xt)
    batch = min(config.batch_size, n_train)
    history: dict[str, list[float]] = {
        "train_loss": [],
        "val_loss": [],
        "val_rmse_kg": [],
        "epoch_s": [],
    }
    best_loss, best_epoch, best_weights = math.inf, 0, to_numpy_weights(net)
    bar = Progress(config.epochs, "train", enabled=None if progress else False)
    for epoch in range(1, config.epochs + 1):
        t_epoch = time.monotonic()
        if config.lr_drop_every and epoch > 1 and (epoch - 1) % config.lr_drop_every == 0:
            for group in optimizer.param_groups:
                group["lr"] *= config.lr_drop_factor
        order = torch.randperm(n_train, generator=shuffler)
        train_loss = _train_epoch(net, optimizer, xt, yt, order, batch, config)
        val_loss = _rmse(net, xv, yv, config.eval_batch_size)
        history["train_loss"].append(train_loss)
        history["val_loss"].append(val_loss)
        history["val_rmse_kg"].append(val_loss * span_kg)
        history["epoch_s"].append(time.monotonic() - t_epoch)
        if val_loss < best_loss:
            best_loss, best_epoch, best_weights = val_loss, epoch, to_numpy_weights(net)
        bar.update(
            1,
            suffix=f"train {train_loss:.4f} val {val_loss:.4f} "
            f"({val_loss * span_kg:.0f} kg, best {best_loss * span_kg:.0f})",
        )
        if config.patience is not None and epoch - best_epoch >= config.patience:
            break
    bar.close()
    return history, best_epoch, best_loss, best_weights
