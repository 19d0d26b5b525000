"""An ensemble of networks as one model file: the members side by side in one wider network.

K networks of the same inputs and windows, each of layers (H_1, H_2, ...), are one network of
layers (sum of the H_1, sum of the H_2, ...) whose weight matrices are block-diagonal: each
member's cells read only its own cells below and its own state, and the head averages the
members' outputs. So the runtime (`vlsd.model.runtime`) runs an ensemble as it runs one network,
one product per step, and nothing of it knows about ensembles; the daemon's budget sees one
window through one wider matrix, not K networks one after another.

The members may have been normalised differently (trained on different datasets): the merged
file keeps the first member's normalisation and rewrites the others' first layer and head so
each still sees its own scaled inputs and gives its own mass:
    x_k = (x - min_k) / span_k = x_1 * (span_1 / span_k) + (min_1 - min_k) / span_k
with x_1 = (x - min_1) / span_1, and mass_k = tmin_k + y_k * tspan_k.
The metadata is the first member's, with the wider sizes, `training` only the members' count
and their summed training time, and an `ensemble` entry naming each member (its training seed,
best epoch and validation RMSE, its dataset, its file where known).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from vlsd.model.runtime import LstmModel, weight_shapes

# What every member must share for their windows to be the same windows.
SHARED_KEYS = (
    "features",
    "feature_units",
    "sample_rate_hz",
    "window_len",
    "gate",
    "mass_range_kg",
    "truck_profile",
)


def merge(
    models: Sequence[LstmModel], names: Sequence[str] | None = None
) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The weights and metadata of one model whose mass is the mean of `models`' masses."""
    if len(models) < 2:
        raise ValueError(f"expected at least two networks to merge, but got {len(models)}")
    first = models[0]
    n_layers = len(first.hidden_sizes)
    for i, model in enumerate(models[1:], start=2):
        for key in SHARED_KEYS:
            if model.metadata.get(key) != first.metadata.get(key):
                raise ValueError(
                    f"expected every network to share {key!r}, but network {i} has "
                    f"{model.metadata.get(key)!r} where the first has {first.metadata.get(key)!r}"
                )
        if len(model.hidden_sizes) != n_layers:
            raise ValueError(
                f"expected {n_layers} layers in every network, but network {i} has "
                f"{len(model.hidden_sizes)}"
            )
    sizes = [sum(m.hidden_sizes[layer] for m in models) for layer in range(n_layers)]
    shapes = weight_shapes(first.n_features, sizes)
    out = {name: np.zeros(shape) for name, shape in shapes.items()}
    span_1, t_span_1 = first.feature_span, first.target_span_kg
    starts = [0] * n_layers  # where each layer's block of the current member begins
    head_bias = 0.0
    for model in models:
        w = {name: np.asarray(a, dtype=np.float64) for name, a in model.weights.items()}
        span_k = model.feature_span
        for layer, hidden in enumerate(model.hidden_sizes):
            name, start = f"lstm{layer + 1}", starts[layer]
            rows = np.concatenate(
                [np.arange(start, start + hidden) + gate * sizes[layer] for gate in range(4)]
            )
            w_ih, bias = w[f"{name}.weight_ih"], w[f"{name}.bias"]
            if layer == 0:  # the member's scaling, expressed in the first member's
                bias = bias + w_ih @ ((first.feature_min - model.feature_min) / span_k)
                reads = np.arange(first.n_features)  # the inputs, shared
                w_ih = w_ih * (span_1 / span_k)
            else:  # its own cells of the layer below (already placed: starts moved past them)
                below = model.hidden_sizes[layer - 1]
                reads = np.arange(starts[layer - 1] - below, starts[layer - 1])
            own = np.arange(start, start + hidden)
            out[f"{name}.weight_ih"][np.ix_(rows, reads)] = w_ih
            out[f"{name}.weight_hh"][np.ix_(rows, own)] = w[f"{name}.weight_hh"]
            out[f"{name}.bias"][rows] = bias
            starts[layer] += hidden
        t_span_k = model.target_span_kg
        last = starts[-1] - model.hidden_sizes[-1]
        scale = t_span_k / (len(models) * t_span_1)
        out["head.weight"][0, last : starts[-1]] = w["head.weight"][0] * scale
        head_bias += (
            float(w["head.bias"][0]) * t_span_k + model.target_min_kg - first.target_min_kg
        ) / (len(models) * t_span_1)
    out["head.bias"][0] = head_bias

    metadata = dict(first.metadata)
    metadata["architecture"] = {**first.metadata["architecture"], "hidden_sizes": sizes}
    walls = [m.metadata.get("training", {}).get("wall_s") for m in models]
    metadata["training"] = {  # each member's own is under "ensemble"
        "members": len(models),
        "wall_s": sum(walls) if all(isinstance(w, int | float) for w in walls) else None,
    }
    metadata["ensemble"] = {
        "members": [
            _member_summary(m, None if names is None else names[i]) for i, m in enumerate(models)
        ],
        "how": "mean of the members' masses; block-diagonal weights (vlsd.model.ensemble)",
    }
    return out, metadata


def _member_summary(model: LstmModel, name: str | None) -> dict[str, Any]:
    training = model.metadata.get("training", {})
    summary = {
        "hidden_sizes": model.hidden_sizes,
        "seed": training.get("seed"),
        "best_epoch": training.get("best_epoch"),
        "best_val_rmse_kg": training.get("best_val_rmse_kg"),
        "dataset": model.metadata.get("dataset", {}).get("digest"),
    }
    if name is not None:
        summary["file"] = name
    return summary


__all__ = ["SHARED_KEYS", "merge"]
