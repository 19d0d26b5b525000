"""Numpy inference for the mass estimator: stacked LSTM layers, a linear head, min-max scaling.

This is what the daemon runs, so it never imports torch. The weight arrays follow torch's
`nn.LSTM` layout exactly (gate order i, f, g, o; `weight_ih` is (4H, inputs), `weight_hh` is
(4H, H)), with torch's two bias vectors summed into one, so trained weights transfer as they are.

The cell is the one of the seed paper, eqs. (14)-(18):
    i, f, o = sigmoid(W_*x x_t + W_*h h_{t-1} + b_*),  g = tanh(W_cx x_t + W_ch h_{t-1} + b_c)
    c_t = f * c_{t-1} + i * g,  h_t = o * tanh(c_t)

For speed on one window (the daemon's case: about 100 steps, where numpy's per-call overhead, not
arithmetic, is the cost) the layers run as one fused recurrence of 9 numpy calls and a cast per
step:
- layer l handles time step k - l at step k (a wavefront), so T time steps of K layers take
  T + K - 1 steps of one small matrix product instead of K * T;
- each step's product reads [h_{k-1}; x_k; 1] from one buffer, so inputs and biases come in with
  the recurrent term (no separate add), and h_k is written straight into the next slot;
- all four gates from one exp: the sigmoids as 1 / (1 + exp(-z)), with the i, f, o rows negated
  once at load time, and the g gate as tanh(z) = 2 / (1 + exp(-2 z)) - 1, its rows scaled by -2:
  on a CPU without AVX-512, numpy's float64 exp is vectorised and its tanh is not (this 2-core
  AMD EPYC: 26 us for exp of 4,096 values, 64-95 us for tanh). The cell's own tanh stays tanh
  (over 32 x 64 values the exp form, five calls, took 18 us against tanh's 40; over one window
  7 against 1). bench/inference.py has the figures;
- the gates and the state in float32, as the network was trained (torch's default): on this
  machine numpy's float32 exp is vectorised and 4 times faster than float64's (8,192 values: 23
  against 102 us), float32 tanh 5 times. Each step's product stays float64 and is rounded to
  float32 as the exp reads it, so a window's mass does not depend on the windows batched with it
  (a float64 sum, rounded to 24 bits, comes out the same whatever order the BLAS kernel added
  its terms in, but where the orders' sums straddle a float32 rounding boundary, about 1 value
  in 10^8; the element-wise float32 functions do the same per element at any length): one
  window alone and in a batch agree within the head's float64 rounding, as the streaming and
  bulk replays must (tests/test_model.py; bench/inference.py has the figures);
- the state sits next to the gates ([c | g | f | i | o], feature-major) so f*c and i*g are one
  multiply of two adjacent blocks;
- the input min-max scaling and the target de-scaling are folded into the weights.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

GATE_ORDER = "ifgo"  # torch.nn.LSTM's order of the four row blocks of each weight matrix


def weight_shapes(n_features: int, hidden_sizes: list[int]) -> dict[str, tuple[int, ...]]:
    """The arrays a model with these sizes must carry, by name."""
    shapes: dict[str, tuple[int, ...]] = {}
    n_in = n_features
    for layer, hidden in enumerate(hidden_sizes, start=1):
        shapes[f"lstm{layer}.weight_ih"] = (4 * hidden, n_in)
        shapes[f"lstm{layer}.weight_hh"] = (4 * hidden, hidden)
        shapes[f"lstm{layer}.bias"] = (4 * hidden,)
        n_in = hidden
    shapes["head.weight"] = (1, n_in)
    shapes["head.bias"] = (1,)
    return shapes


def parameter_count(n_features: int, hidden_sizes: list[int]) -> int:
    """Numbers stored in the model file (one bias vector per LSTM layer)."""
    return sum(int(np.prod(shape)) for shape in weight_shapes(n_features, hidden_sizes).values())


def _require(metadata: Mapping[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    if key not in metadata:
        raise ValueError(f"expected metadata key {key!r}, but it is missing")
    value = metadata[key]
    if not isinstance(value, kind) or isinstance(value, bool):
        kinds = kind if isinstance(kind, tuple) else (kind,)
        wanted = " or ".join(k.__name__ for k in kinds)
        raise ValueError(
            f"expected metadata {key!r} as {wanted}, but got {type(value).__name__} {value!r}"
        )
    return value


def _float_list(values: Any, key: str, length: int) -> np.ndarray:
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (length,) or not np.all(np.isfinite(array)):
        raise ValueError(f"expected {key} as {length} finite numbers, but got {values!r}")
    return array


class LstmModel:
    """A loaded mass estimator: `predict` takes raw windows (N, T, F) and returns mass in kg."""

    def __init__(self, weights: Mapping[str, np.ndarray], metadata: Mapping[str, Any]) -> None:
        self.metadata: dict[str, Any] = dict(metadata)
        arch = _require(metadata, "architecture", dict)
        features = _require(metadata, "features", list)
        units = _require(metadata, "feature_units", list)
        self.window_len = int(_require(metadata, "window_len", int))
        self.sample_rate_hz = float(_require(metadata, "sample_rate_hz", (int, float)))
        norm = _require(metadata, "normalisation", dict)

        if arch.get("kind") != "lstm" or arch.get("gate_order", GATE_ORDER) != GATE_ORDER:
            raise ValueError(f"expected an lstm architecture with gate order ifgo, but got {arch}")
        hidden_sizes = arch.get("hidden_sizes")
        if (
            not isinstance(hidden_sizes, list)
            or not hidden_sizes
            or not all(isinstance(h, int) and h > 0 for h in hidden_sizes)
        ):
            raise ValueError(f"expected hidden_sizes as positive integers, but got {hidden_sizes}")
        self.hidden_sizes: list[int] = list(hidden_sizes)
        self.n_features = len(features)
        if arch.get("n_features", self.n_features) != self.n_features or len(units) != len(
            features
        ):
            raise ValueError(
                f"expected {arch.get('n_features')} features with one unit each, "
                f"but got features {features} and units {units}"
            )
        if self.window_len < 1 or self.sample_rate_hz <= 0:
            raise ValueError(
                f"expected window_len >= 1 and sample_rate_hz > 0, "
                f"but got {self.window_len} and {self.sample_rate_hz}"
            )

        self.feature_min = _float_list(norm.get("feature_min"), "feature_min", self.n_features)
        self.feature_max = _float_list(norm.get("feature_max"), "feature_max", self.n_features)
        target = _float_list(
            [norm.get("target_min_kg"), norm.get("target_max_kg")], "target min/max", 2
        )
        self.target_min_kg, self.target_max_kg = float(target[0]), float(target[1])
        if np.any(self.feature_max < self.feature_min) or self.target_max_kg <= self.target_min_kg:
            raise ValueError(f"expected min <= max in the normalisation, but got {norm}")

        expected = weight_shapes(self.n_features, self.hidden_sizes)
        for name, shape in expected.items():
            if name not in weights:
                raise ValueError(f"expected weight array {name!r}, but it is missing")
            array = np.asarray(weights[name])
            if array.shape != shape:
                raise ValueError(
                    f"expected weight {name!r} of shape {shape}, but got {array.shape}"
                )
            if array.dtype.kind != "f" or not np.all(np.isfinite(array)):
                raise ValueError(f"expected finite floats in weight {name!r}, but got otherwise")
        extra = sorted(set(weights) - set(expected))
        if extra:
            raise ValueError(f"expected only the weights {sorted(expected)}, but got also {extra}")
        self.weights = {name: np.asarray(weights[name]) for name in expected}
        self._fuse()

    @property
    def feature_span(self) -> np.ndarray:
        """Each feature's min-max span, 1 where the training data held one value."""
        span = self.feature_max - self.feature_min
        return np.where(span > 0, span, 1.0)

    @property
    def target_span_kg(self) -> float:
        return self.target_max_kg - self.target_min_kg

    @property
    def parameter_count(self) -> int:
        return sum(int(a.size) for a in self.weights.values())

    def _fuse(self) -> None:
        """Pack all layers into one recurrence matrix (see the module docstring)."""
        sizes = self.hidden_sizes
        offsets = [0, *np.cumsum(sizes).tolist()]
        s = offsets[-1]  # all layers' hidden units side by side
        n_f = self.n_features
        # Rows of the fused gate pre-activations: [g | f | i | o], each block holding every layer.
        block_of = {"g": 0, "f": 1, "i": 2, "o": 3}
        # Columns: what the product reads, [h (all layers) | x (layer 1's input) | 1].
        fused = np.zeros((4 * s, s + n_f + 1))
        span = self.feature_span
        w = self.weights
        for layer, hidden in enumerate(sizes):
            name = f"lstm{layer + 1}"
            w_ih = w[f"{name}.weight_ih"].astype(np.float64)
            w_hh = w[f"{name}.weight_hh"].astype(np.float64)
            b = w[f"{name}.bias"].astype(np.float64)
            own = slice(offsets[layer], offsets[layer] + hidden)
            for torch_block, gate in enumerate(GATE_ORDER):
                src = slice(torch_block * hidden, (torch_block + 1) * hidden)
                first = block_of[gate] * s + offsets[layer]
                dst = slice(first, first + hidden)
                # the sigmoids read exp(-z); g = tanh(z) = 2 sigmoid(2 z) - 1 reads exp(-2 z)
                scale = -2.0 if gate == "g" else -1.0
                fused[dst, own] = scale * w_hh[src]
                fused[dst, -1] = scale * b[src]
                if layer > 0:
                    below = slice(offsets[layer - 1], offsets[layer])
                    fused[dst, below] = scale * w_ih[src]
                else:  # x_norm = (x - min) / span, folded in
                    fused[dst, s : s + n_f] = scale * w_ih[src] / span
                    fused[dst, -1] -= scale * w_ih[src] @ (self.feature_min / span)
        # mass = target_min + y_norm * target_span, folded into the head.
        t_span = self.target_span_kg
        self._head_w = w["head.weight"].astype(np.float64)[0] * t_span
        self._head_b = float(w["head.bias"][0]) * t_span + self.target_min_kg
        self._fused = fused
        self._state = s
        self._offsets = offsets

    def predict(self, windows: np.ndarray) -> np.ndarray:
        """Mass in kg for each window of raw features, shape (N, window_len, F) -> (N,)."""
        x = np.asarray(windows, dtype=np.float64)
        if x.ndim != 3 or x.shape[1:] != (self.window_len, self.n_features):
            raise ValueError(
                f"Expected windows of shape (N, {self.window_len}, {self.n_features}), "
                f"but got {x.shape}."
            )
        if not np.all(np.isfinite(x)):
            raise ValueError("Expected finite feature values, but got NaN or infinity.")
        n, t_len, n_f = x.shape
        s = self._state
        n_layers = len(self.hidden_sizes)
        steps = t_len + n_layers - 1
        # reads[k] = [h_{k-1}; x_k; 1] for all N windows (feature-major: columns are windows).
        # Layer 1 runs past the end on zeros; nobody reads those outputs.
        reads = np.zeros((steps + 1, s + n_f + 1, n))
        reads[:t_len, s : s + n_f] = x.transpose(1, 2, 0)
        reads[:, -1] = 1.0
        f4 = np.float32
        z = np.zeros((5 * s, n), f4)  # [c | g | f | i | o]
        pre = np.empty((4 * s, n))  # the gates' pre-activations, float64 as the product gives them
        prod = np.empty((2 * s, n), f4)
        tanh_c = np.empty((s, n), f4)
        c, gates, g = z[:s], z[s:], z[s : 2 * s]
        c_g, f_i, o = z[: 2 * s], z[2 * s : 4 * s], z[4 * s :]
        fc, ig = prod[:s], prod[s:]
        one = np.ones((4 * s, n), f4)  # arrays, not Python floats: cheaper per call
        numerator = one.copy()
        numerator[:s] = 2.0  # [2 | 1 | 1 | 1]: g = 2 sigmoid(2 z) - 1, then f, i, o
        fused = self._fused
        one_g = one[:s]
        dot, tanh, exp, multiply, add = np.dot, np.tanh, np.exp, np.multiply, np.add  # local:
        divide, subtract = np.divide, np.subtract  # each is looked up ~900 times a call
        # outputs passed by position: a keyword costs more per call, as does exp's own cast
        # (exp(pre, out=gates, dtype=float32) took 3.0 us on one window's 128 values, the
        # assignment and a float32 exp 1.5 us, a float64 exp 2.1 us)
        with np.errstate(over="ignore"):  # exp(-z) -> inf below z = -88: its sigmoid is 0
            for k, (read, h) in enumerate(zip(reads[:-1], reads[1:, :s], strict=True)):
                dot(fused, read, pre)
                gates[...] = pre  # rounded to float32 here, whatever order the product took
                exp(gates, gates)
                add(gates, one, gates)
                divide(numerator, gates, gates)  # [2 sigmoid(2 z_g) | f | i | o]
                subtract(g, one_g, g)  # g = tanh(z_g)
                multiply(c_g, f_i, prod)  # [c * f | g * i]
                add(fc, ig, c)
                tanh(c, tanh_c)
                multiply(o, tanh_c, h)  # h_k (float32, exactly), where step k + 1 reads it
                if k < n_layers - 1:  # layers above k have not started: keep their state at 0
                    h[self._offsets[k + 1] :] = 0.0
                    c[self._offsets[k + 1] :] = 0.0
        last = reads[steps, self._offsets[-2] : s]
        result: np.ndarray = self._head_w @ last + self._head_b
        return result

    def predict_one(self, window: np.ndarray) -> float:
        """Mass in kg for one window of shape (window_len, F)."""
        x = np.asarray(window)
        if x.ndim != 2:
            raise ValueError(
                f"Expected one window of shape ({self.window_len}, {self.n_features}), "
                f"but got {x.shape}."
            )
        return float(self.predict(x[None])[0])
