"""Local inference: evaluate a published policy version with numpy, without the server.

A :class:`LocalPolicy` is built from the ``apprentice.v1.Policy`` message
(:meth:`LocalPolicy.from_proto`, what ``GetPolicy`` and ``WatchPolicy`` send) or from the JSON
of ``GET /v1/runs/{id}/policy`` (:meth:`LocalPolicy.from_json`). It computes what the server's
``Policies.Act`` computes (``src/learn/model.rs``):

- parts: linear (``scores = W phi(x)``, phi the identity ``[z, 1]``, random Fourier features
  ``[z, 1, s cos(omega z + b)]`` or the degree-2 polynomial ``[z, 1, z_i z_j for i <= j]``, with z
  the observation or its standardisation ``(x - input_mean) * input_scale``, all in float64),
  MLP (``(x - mean) * scale`` then dense layers
  with ReLU between them, in float32) and CNN (valid convolutions over a frames x height x
  width x channels image, then dense layers), and Beta (PPO's network, acting with each
  Beta's mean mapped onto the box);
- structures: single, ensemble (continuous: the mean of the members' clipped actions; discrete:
  the argmax of their mean softmax probabilities), mixture (SMILe: part j acts when the draw
  falls in its share of [0, 1)), per-timestep (Forward Training: part ``t // steps_per_part``);
- observations: uint8 arrays (pixels) read as ``b / 255`` in float32, as the server reads
  ``observation_bytes``; anything else is cast to float32;
- actions: continuous scores are rounded to float32 and clipped to ``[low, high]`` (a NaN score
  becomes ``low``); a discrete action is the index of the largest score, the lowest on ties; a
  multi-discrete action takes that index within each component's block of ``nvec[k]`` scores
  (and its probabilities are each block's softmax).

Sums run in the order the server runs them (a dense layer adds ``W[:, 0] x[0]``, then
``W[:, 1] x[1]``, ... to the bias), and ``cos`` and ``exp`` are the C library's, so linear and
MLP parts give the server's numbers bit for bit. The CNN's convolutions are matrix products
whose summation order the server leaves to its BLAS, so a CNN part agrees to float32 rounding.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import numpy as np

from ._proto import types_pb2 as pb

__all__ = [
    "ActionSpace",
    "FeatureMap",
    "LinearPart",
    "MlpPart",
    "BetaPart",
    "CnnPart",
    "as_float32",
    "LocalPolicy",
    "action_from_scores",
    "block_softmax",
    "softmax",
]

#: Numbers given as a sequence or an array.
ArrayLike: TypeAlias = Sequence[float] | np.ndarray

# Products held at once by the sequential matrix-vector product (about 32 MiB of float64).
_CHUNK_NUMBERS = 1 << 22


def _sequential_matvec(weights: np.ndarray, x: np.ndarray, bias: np.ndarray | None = None) -> np.ndarray:
    """``x @ weights.T (+ bias)`` summed as nalgebra's gemv sums it: for each output i,
    ``((bias_i + W_i0 x_0) + W_i1 x_1) + ...`` in the dtype of ``weights``.

    ``weights`` is (outputs, inputs), ``x`` is (batch, inputs); returns (batch, outputs).
    """
    outputs, inputs = weights.shape
    batch = x.shape[0]
    out = np.empty((batch, outputs), dtype=weights.dtype)
    if batch == 0:
        return out
    rows = max(1, _CHUNK_NUMBERS // max(1, outputs * (inputs + 1)))
    for start in range(0, batch, rows):
        xs = x[start : start + rows].astype(weights.dtype, copy=False)
        products = xs[:, None, :] * weights[None, :, :]
        if bias is not None:
            products = np.concatenate([np.broadcast_to(bias, (xs.shape[0], outputs))[:, :, None], products], axis=2)
        out[start : start + rows] = np.add.accumulate(products, axis=2)[:, :, -1]
    return out


# Partial sums of the random Fourier dot products (src/learn/features.rs, `dot`).
_DOT_LANES = 8


def _lane_dots(omega: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``x @ omega.T`` summed as the server sums random Fourier dot products: eight partial
    sums ``p_r`` over the inputs j = r mod 8 (for j below the last multiple of 8), added as
    ``((p0 + p1) + (p2 + p3)) + ((p4 + p5) + (p6 + p7))``, plus the in-order sum of the rest.

    ``omega`` is (D, n), ``x`` is (batch, n) float64; returns (batch, D).
    """
    features, inputs = omega.shape
    batch = x.shape[0]
    whole = inputs - inputs % _DOT_LANES
    out = np.empty((batch, features), dtype=np.float64)
    rows = max(1, _CHUNK_NUMBERS // max(1, features * inputs))
    for start in range(0, batch, rows):
        products = x[start : start + rows, None, :] * omega[None, :, :]
        b = products.shape[0]
        if whole:
            lanes = products[:, :, :whole].reshape(b, features, whole // _DOT_LANES, _DOT_LANES)
            p = np.add.accumulate(lanes, axis=2)[:, :, -1, :]
        else:
            p = np.full((b, features, _DOT_LANES), -0.0)
        low = (p[..., 0] + p[..., 1]) + (p[..., 2] + p[..., 3])
        high = (p[..., 4] + p[..., 5]) + (p[..., 6] + p[..., 7])
        total = low + high
        if whole < inputs:
            total = total + np.add.accumulate(products[:, :, whole:], axis=2)[:, :, -1]
        out[start : start + rows] = total
    return out


def _libm(fn: Callable[[float], float], values: np.ndarray) -> np.ndarray:
    """Applies a ``math`` function (the C library's, as Rust's ``f64::cos``/``exp`` are)
    elementwise."""
    flat = values.ravel().tolist()
    return np.fromiter(map(fn, flat), dtype=np.float64, count=len(flat)).reshape(values.shape)


def _libm_safe_exp(values: np.ndarray) -> np.ndarray:
    def exp(v: float) -> float:
        if math.isnan(v):
            return math.nan
        try:
            return math.exp(v)
        except OverflowError:
            return math.inf

    return _libm(exp, values)


def _libm_cos(values: np.ndarray) -> np.ndarray:
    def cos(v: float) -> float:
        return math.cos(v) if math.isfinite(v) else math.nan

    return _libm(cos, values)


@dataclass(frozen=True)
class ActionSpace:
    """A run's actions: ``n`` discrete ones, a box ``[low, high]`` per dimension, or gymnasium's
    ``MultiDiscrete``: one index per component, component k in ``0 .. nvec[k] - 1``."""

    discrete_n: int | None = None
    low: np.ndarray | None = None
    high: np.ndarray | None = None
    nvec: tuple[int, ...] | None = None

    @property
    def is_discrete(self) -> bool:
        return self.discrete_n is not None

    @property
    def is_multi_discrete(self) -> bool:
        return self.nvec is not None

    @property
    def is_categorical(self) -> bool:
        """Discrete or multi-discrete: actions chosen among classes, by softmax."""
        return self.is_discrete or self.is_multi_discrete

    @property
    def blocks(self) -> tuple[int, ...]:
        """The softmax blocks of the scores: ``(n,)``, or ``nvec``; empty for a box."""
        if self.discrete_n is not None:
            return (int(self.discrete_n),)
        return self.nvec or ()

    @property
    def outputs(self) -> int:
        """Scores per state: n for discrete spaces, sum(nvec) for multi-discrete ones (one block
        per component, in order), the dimension for continuous ones."""
        if self.is_categorical:
            return sum(self.blocks)
        return len(self.bounds[0])

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` of a continuous space, float32; a ``ValueError`` for a discrete one."""
        if self.low is None or self.high is None:
            raise ValueError("a discrete action space has no bounds")
        return self.low, self.high

    @classmethod
    def discrete(cls, n: int) -> ActionSpace:
        return cls(discrete_n=int(n))

    @classmethod
    def continuous(cls, low: ArrayLike, high: ArrayLike) -> ActionSpace:
        return cls(low=np.asarray(low, dtype=np.float32), high=np.asarray(high, dtype=np.float32))

    @classmethod
    def multi_discrete(cls, nvec: Sequence[int] | np.ndarray) -> ActionSpace:
        return cls(nvec=tuple(int(n) for n in np.asarray(nvec).ravel()))

    @classmethod
    def from_proto(cls, space: pb.ActionSpace) -> ActionSpace:
        kind = space.WhichOneof("kind")
        if kind == "discrete":
            return cls.discrete(space.discrete.n)
        if kind == "continuous":
            return cls.continuous(space.continuous.low, space.continuous.high)
        if kind == "multi_discrete":
            return cls.multi_discrete(space.multi_discrete.nvec)
        raise ValueError("action_space: set continuous, discrete or multi_discrete")

    @classmethod
    def from_json(cls, space: Mapping[str, Any]) -> ActionSpace:
        if "discrete" in space:
            return cls.discrete(space["discrete"]["n"])
        if "continuous" in space:
            return cls.continuous(space["continuous"]["low"], space["continuous"]["high"])
        if "multi_discrete" in space:
            return cls.multi_discrete(space["multi_discrete"]["nvec"])
        raise ValueError("action_space: set continuous, discrete or multi_discrete")

    def to_proto(self) -> pb.ActionSpace:
        if self.is_discrete:
            return pb.ActionSpace(discrete=pb.DiscreteSpace(n=self.outputs))
        if self.nvec is not None:
            return pb.ActionSpace(multi_discrete=pb.MultiDiscreteSpace(nvec=list(self.nvec)))
        low, high = self.bounds
        return pb.ActionSpace(continuous=pb.ContinuousSpace(low=low.tolist(), high=high.tolist()))


def _standardization(
    n: int, mean: ArrayLike | None, scale: ArrayLike | None
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The input standardisation as float64 arrays of n values, or ``(None, None)`` for none."""
    mean_a = np.asarray(mean if mean is not None else [], dtype=np.float64)
    scale_a = np.asarray(scale if scale is not None else [], dtype=np.float64)
    if mean_a.size == 0 and scale_a.size == 0:
        return None, None
    if mean_a.shape != (n,) or scale_a.shape != (n,):
        raise ValueError(
            f"feature_map: input_mean has {mean_a.size} values and input_scale {scale_a.size}, the map has {n} inputs"
        )
    return mean_a, scale_a


@dataclass(frozen=True)
class FeatureMap:
    """phi(x) = [z_1 .. z_n, 1] (identity); with ``omega`` (D x n), ``phase`` (D) and
    ``scale``, [z_1 .. z_n, 1, s cos(omega_1 . z + b_1), ..., s cos(omega_D . z + b_D)]; or with
    ``polynomial``, [z_1 .. z_n, 1, z_1 z_1, z_1 z_2, ..., z_1 z_n, z_2 z_2, ..., z_n z_n].

    z is the observation in float64, or with ``input_mean`` and ``input_scale`` (the input
    standardisation fitted on the run's data) z = (x - input_mean) * input_scale."""

    input_dim: int
    omega: np.ndarray | None = None
    phase: np.ndarray | None = None
    scale: float = 0.0
    polynomial: bool = False
    input_mean: np.ndarray | None = None
    input_scale: np.ndarray | None = None

    @property
    def dim(self) -> int:
        """The length of phi(x): n + 1, plus D random features or n(n + 1)/2 products."""
        n = self.input_dim
        if self.polynomial:
            return n + 1 + n * (n + 1) // 2
        return n + 1 + (0 if self.phase is None else len(self.phase))

    @classmethod
    def from_proto(cls, fm: pb.FeatureMap) -> FeatureMap:
        n = int(fm.input_dim)
        mean, scale = _standardization(n, fm.input_mean, fm.input_scale)
        kind = fm.WhichOneof("kind")
        if kind == "random_fourier":
            rff = fm.random_fourier
            omega = np.asarray(rff.omega, dtype=np.float64)
            phase = np.asarray(rff.phase, dtype=np.float64)
            return cls(n, omega.reshape(len(phase), n), phase, float(rff.scale), input_mean=mean, input_scale=scale)
        return cls(n, polynomial=kind == "polynomial", input_mean=mean, input_scale=scale)

    @classmethod
    def from_json(cls, fm: Mapping[str, Any]) -> FeatureMap:
        n = int(fm["input_dim"])
        mean, scale = _standardization(n, fm.get("input_mean"), fm.get("input_scale"))
        kind = fm.get("kind")
        if kind == "random_fourier":
            phase = np.asarray(fm["phase"], dtype=np.float64)
            omega = np.asarray(fm["omega"], dtype=np.float64).reshape(len(phase), n)
            return cls(n, omega, phase, float(fm["scale"]), input_mean=mean, input_scale=scale)
        return cls(n, polynomial=kind == "polynomial", input_mean=mean, input_scale=scale)

    def standardize(self, x: np.ndarray) -> np.ndarray:
        """z of a (batch, n) float32 array, float64: (x - input_mean) * input_scale, or x."""
        z = x.astype(np.float64)
        if self.input_mean is not None and self.input_scale is not None:
            z = (z - self.input_mean[None, :]) * self.input_scale[None, :]
        return z

    def apply(self, x: np.ndarray) -> np.ndarray:
        """phi of a (batch, n) float32 array, as (batch, dim) float64."""
        z = self.standardize(x)
        parts = [z, np.ones((x.shape[0], 1))]
        if self.omega is not None and self.phase is not None:
            dots = _lane_dots(self.omega, z)
            parts.append(self.scale * _libm_cos(dots + self.phase[None, :]))
        elif self.polynomial:
            # Row-major i <= j: z_1 z_1, z_1 z_2, ..., z_n z_n, as the server orders them.
            rows, cols = np.triu_indices(self.input_dim)
            parts.append(z[:, rows] * z[:, cols])
        return np.concatenate(parts, axis=1)


@dataclass(frozen=True)
class LinearPart:
    """scores = W phi(x), W (outputs x features) float64."""

    feature_map: FeatureMap
    weights: np.ndarray

    @property
    def input_dim(self) -> int:
        return self.feature_map.input_dim

    @property
    def outputs(self) -> int:
        return int(self.weights.shape[0])

    @classmethod
    def from_fields(cls, feature_map: FeatureMap, outputs: int, features: int, weights: ArrayLike) -> LinearPart:
        w = np.asarray(weights, dtype=np.float64)
        if w.size != outputs * features:
            raise ValueError(f"weights: has {w.size} values, not outputs x features = {outputs} x {features}")
        if features != feature_map.dim:
            raise ValueError(f"features: is {features}, but the feature map gives {feature_map.dim} features")
        return cls(feature_map, w.reshape(outputs, features))

    def scores(self, x: np.ndarray) -> np.ndarray:
        """(batch, outputs) float64 scores of (batch, n) float32 observations."""
        return _sequential_matvec(self.weights, self.feature_map.apply(x))


def _dense_from_proto(layer: pb.DenseLayer) -> tuple[np.ndarray, np.ndarray]:
    w = np.asarray(layer.weights, dtype=np.float32).reshape(layer.outputs, layer.inputs)
    return w, np.asarray(layer.bias, dtype=np.float32)


def _dense_from_json(layer: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    w = np.asarray(layer["weights"], dtype=np.float32).reshape(layer["outputs"], layer["inputs"])
    return w, np.asarray(layer["bias"], dtype=np.float32)


def _relu(v: np.ndarray) -> np.ndarray:
    # f32::max(v, 0.0): a NaN becomes 0, like np.fmax.
    out: np.ndarray = np.fmax(v, np.float32(0.0))
    return out


@dataclass(frozen=True)
class MlpPart:
    """scores = L_n(relu(... relu(L_1((x - input_mean) * input_scale)))), in float32."""

    layers: tuple[tuple[np.ndarray, np.ndarray], ...]
    input_mean: np.ndarray
    input_scale: np.ndarray

    @property
    def input_dim(self) -> int:
        return len(self.input_mean)

    @property
    def outputs(self) -> int:
        return int(self.layers[-1][0].shape[0])

    def scores(self, x: np.ndarray) -> np.ndarray:
        finite = np.isfinite(x).all(axis=1)
        a = (x.astype(np.float32) - self.input_mean) * self.input_scale
        last = len(self.layers) - 1
        for i, (w, b) in enumerate(self.layers):
            a = _sequential_matvec(w, a, b)
            if i < last:
                a = _relu(a)
        out: np.ndarray = a.astype(np.float64)
        # The server's network refuses a non-finite observation and scores it NaN.
        out[~finite] = np.nan
        return out


@dataclass(frozen=True)
class CnnPart:
    """The CNN of ``NeuralLearner``: valid convolutions with ReLU over the image, the flattened
    feature maps (channel, row, column) followed by the normalised extra features, ReLU dense
    layers and the outputs.

    The image is ``frames`` x ``height`` x ``width`` x ``channels`` values, channels last as
    gymnasium gives them and the worker's stacked frames oldest first (gymnasium's
    ``FrameStackObservation``); channel ``c`` of frame ``f`` is the network's input channel
    ``f * channels + c``."""

    height: int
    width: int
    extra: int
    kernels: tuple[int, ...]
    strides: tuple[int, ...]
    conv: tuple[tuple[np.ndarray, np.ndarray], ...]
    hidden: tuple[tuple[np.ndarray, np.ndarray], ...]
    output: tuple[np.ndarray, np.ndarray]
    extra_mean: np.ndarray
    extra_scale: np.ndarray
    channels: int = 1
    frames: int = 1

    @property
    def image_len(self) -> int:
        return self.frames * self.height * self.width * self.channels

    @property
    def input_dim(self) -> int:
        return self.image_len + self.extra

    @property
    def outputs(self) -> int:
        return int(self.output[0].shape[0])

    @staticmethod
    def _convolve(images: np.ndarray, w: np.ndarray, b: np.ndarray, k: int, s: int) -> np.ndarray:
        """images (batch, C, H, W) -> ReLU(conv) (batch, filters, H', W'), patches ordered
        (channel, kernel row, kernel column)."""
        batch, channels, h, wd = images.shape
        oh, ow = (h - k) // s + 1, (wd - k) // s + 1
        patches = np.empty((batch, oh, ow, channels, k, k), dtype=np.float32)
        for ky in range(k):
            for kx in range(k):
                patches[:, :, :, :, ky, kx] = images[
                    :, :, ky : ky + s * (oh - 1) + 1 : s, kx : kx + s * (ow - 1) + 1 : s
                ].transpose(0, 2, 3, 1)
        cols = patches.reshape(batch, oh * ow, channels * k * k)
        out = _relu(cols @ w.T + b)  # (batch, positions, filters)
        maps: np.ndarray = out.transpose(0, 2, 1).reshape(batch, w.shape[0], oh, ow)
        return maps

    def scores(self, x: np.ndarray) -> np.ndarray:
        finite = np.isfinite(x).all(axis=1)
        x = x.astype(np.float32)
        batch = x.shape[0]
        image = self.image_len
        a = (
            x[:, :image]
            .reshape(batch, self.frames, self.height, self.width, self.channels)
            .transpose(0, 1, 4, 2, 3)
            .reshape(batch, self.frames * self.channels, self.height, self.width)
        )
        for (w, b), k, s in zip(self.conv, self.kernels, self.strides, strict=True):
            a = self._convolve(a, w, b, k, s)
        extras = (x[:, image:] - self.extra_mean) * self.extra_scale
        h = np.concatenate([a.reshape(batch, -1), extras], axis=1)
        for w, b in self.hidden:
            h = _relu(_sequential_matvec(w, h, b))
        out = _sequential_matvec(self.output[0], h, self.output[1]).astype(np.float64)
        out[~finite] = np.nan
        return out


@dataclass(frozen=True)
class BetaPart:
    """PPO's two-head network: ``network`` gives a_1..a_k, b_1..b_k and a value v; with
    alpha = 1 + softplus(a) and beta = 1 + softplus(b), the part scores the Beta means mapped
    onto the box, low + (high - low) * alpha / (alpha + beta) (float64)."""

    network: MlpPart
    low: np.ndarray
    high: np.ndarray

    @property
    def input_dim(self) -> int:
        return self.network.input_dim

    @property
    def outputs(self) -> int:
        return len(self.low)

    def scores(self, x: np.ndarray) -> np.ndarray:
        k = self.outputs
        raw = self.network.scores(x)  # float64 copies of the network's float32 outputs

        def softplus(v: float) -> float:
            # As the server: x above 30, else ln_1p(exp(x)), with the C library's functions.
            if math.isnan(v):
                return math.nan
            return v if v > 30.0 else math.log1p(math.exp(v))

        def concentration(v: np.ndarray) -> np.ndarray:
            return 1.0 + _libm(softplus, v)

        alpha, beta = concentration(raw[:, :k]), concentration(raw[:, k : 2 * k])
        low, high = self.low.astype(np.float64), self.high.astype(np.float64)
        means: np.ndarray = low + (high - low) * (alpha / (alpha + beta))
        return means


Part: TypeAlias = LinearPart | MlpPart | CnnPart | BetaPart


def as_float32(observations: ArrayLike) -> np.ndarray:
    """Observations as the server reads them: uint8 values (pixels, sent as
    ``observation_bytes``) are ``b / 255`` in float32, anything else is cast to float32."""
    x = np.asarray(observations)
    if x.dtype == np.uint8:
        scaled: np.ndarray = x.astype(np.float32) / np.float32(255.0)
        return scaled
    return x.astype(np.float32)


def softmax(scores: np.ndarray) -> np.ndarray:
    """Row-wise softmax as the server computes it: exp(s - max s) / sum (float64)."""
    m = np.fmax.reduce(scores, axis=1, initial=-np.inf)[:, None]
    p = _libm_safe_exp(scores - m)
    total = np.add.accumulate(p, axis=1)[:, -1:]
    return p / total


def block_softmax(scores: np.ndarray, space: ActionSpace) -> np.ndarray:
    """The softmax of each block of a categorical space's scores (one block for a discrete
    space, one per component for a multi-discrete one), side by side, (batch, outputs)."""
    out = np.empty_like(scores, dtype=np.float64)
    start = 0
    for n in space.blocks:
        out[:, start : start + n] = softmax(scores[:, start : start + n])
        start += n
    return out


def _argmax(scores: np.ndarray) -> np.ndarray:
    """The index of the largest score per row, the lowest on ties; a NaN best is replaced by
    every next index (as the server does)."""
    best = np.zeros(scores.shape[0], dtype=np.int64)
    best_score = scores[:, 0].copy()
    for k in range(1, scores.shape[1]):
        s = scores[:, k]
        take = (s > best_score) | np.isnan(best_score)
        best = np.where(take, k, best)
        best_score = np.where(take, s, best_score)
    return best


def action_from_scores(scores: np.ndarray, space: ActionSpace) -> np.ndarray:
    """Continuous: float32(score) clipped to [low, high] (NaN becomes low), (batch, k) float32.
    Discrete: the index of the largest score, the lowest on ties, (batch,) int64.
    Multi-discrete: the same within each component's block, (batch, components) int64."""
    if space.nvec is not None:
        columns = []
        start = 0
        for n in space.nvec:
            columns.append(_argmax(scores[:, start : start + n]))
            start += n
        return np.stack(columns, axis=1)
    if not space.is_discrete:
        low, high = space.bounds
        clipped: np.ndarray = np.fmin(np.fmax(scores.astype(np.float32), low), high)
        return clipped
    return _argmax(scores)


def _mlp_from_proto(p: pb.MlpPart) -> MlpPart:
    return MlpPart(
        tuple(_dense_from_proto(layer) for layer in p.layers),
        np.asarray(p.input_mean, dtype=np.float32),
        np.asarray(p.input_scale, dtype=np.float32),
    )


def _mlp_from_json(part: Mapping[str, Any]) -> MlpPart:
    return MlpPart(
        tuple(_dense_from_json(layer) for layer in part["layers"]),
        np.asarray(part["input_mean"], dtype=np.float32),
        np.asarray(part["input_scale"], dtype=np.float32),
    )


def _part_from_proto(part: pb.PolicyPart) -> Part:
    kind = part.WhichOneof("kind")
    if kind == "linear":
        linear = part.linear
        return LinearPart.from_fields(
            FeatureMap.from_proto(linear.feature_map), linear.outputs, linear.features, linear.weights
        )
    if kind == "mlp":
        return _mlp_from_proto(part.mlp)
    if kind == "beta":
        beta = part.beta
        return BetaPart(
            _mlp_from_proto(beta.network),
            np.asarray(beta.low, dtype=np.float32),
            np.asarray(beta.high, dtype=np.float32),
        )
    if kind == "cnn":
        cnn = part.cnn
        return CnnPart(
            cnn.height,
            cnn.width,
            cnn.extra,
            tuple(int(k) for k in cnn.kernels),
            tuple(int(s) for s in cnn.strides),
            tuple(_dense_from_proto(c) for c in cnn.conv),
            tuple(_dense_from_proto(d) for d in [cnn.hidden, *cnn.more_hidden]),
            _dense_from_proto(cnn.output),
            np.asarray(cnn.extra_mean, dtype=np.float32),
            np.asarray(cnn.extra_scale, dtype=np.float32),
            max(1, int(cnn.channels)),
            max(1, int(cnn.frames)),
        )
    raise ValueError("parts: a part sets none of linear, mlp, cnn, beta")


def _part_from_json(part: Mapping[str, Any]) -> Part:
    kind = part.get("kind")
    if kind == "linear":
        return LinearPart.from_fields(
            FeatureMap.from_json(part["feature_map"]), part["outputs"], part["features"], part["weights"]
        )
    if kind == "mlp":
        return _mlp_from_json(part)
    if kind == "beta":
        return BetaPart(
            _mlp_from_json(part["network"]),
            np.asarray(part["low"], dtype=np.float32),
            np.asarray(part["high"], dtype=np.float32),
        )
    if kind == "cnn":
        return CnnPart(
            int(part["height"]),
            int(part["width"]),
            int(part["extra"]),
            tuple(int(k) for k in part["kernels"]),
            tuple(int(s) for s in part["strides"]),
            tuple(_dense_from_json(c) for c in part["conv"]),
            tuple(_dense_from_json(d) for d in [part["hidden"], *part.get("more_hidden", [])]),
            _dense_from_json(part["output"]),
            np.asarray(part["extra_mean"], dtype=np.float32),
            np.asarray(part["extra_scale"], dtype=np.float32),
            int(part.get("channels", 1)),
            int(part.get("frames", 1)),
        )
    raise ValueError(f"parts: unknown part kind {kind!r}")


_STRUCTURES = {
    pb.POLICY_STRUCTURE_UNSPECIFIED: "single",
    pb.POLICY_STRUCTURE_SINGLE: "single",
    pb.POLICY_STRUCTURE_ENSEMBLE: "ensemble",
    pb.POLICY_STRUCTURE_MIXTURE: "mixture",
    pb.POLICY_STRUCTURE_PER_TIMESTEP: "per_timestep",
}


@dataclass
class LocalPolicy:
    """A policy version evaluated locally with numpy; see the module docs for the formulas.

    Attributes:
        structure: ``"single"``, ``"ensemble"``, ``"mixture"`` or ``"per_timestep"``.
        parts: the fitted parts (:class:`LinearPart`, :class:`MlpPart`, :class:`CnnPart`,
            :class:`BetaPart`).
        action_space: where the actions live.
        mixture_weights: a mixture's part probabilities.
        steps_per_part: a per-timestep policy's block length.
        expert_noise: DART's noise for the next rollouts (a k x k covariance, or one
            random-action probability); empty otherwise.
        version: the policy version (1 is the initial, untrained policy).
        run_id: the run it belongs to.
    """

    structure: str
    parts: list[Part]
    action_space: ActionSpace
    mixture_weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    steps_per_part: int = 0
    expert_noise: np.ndarray = field(default_factory=lambda: np.zeros(0))
    version: int = 0
    run_id: str = ""

    def __post_init__(self) -> None:
        if not self.parts:
            raise ValueError("a policy needs at least one part")
        for j, part in enumerate(self.parts):
            if part.input_dim != self.parts[0].input_dim:
                raise ValueError(f"parts[{j}]: input dimension {part.input_dim} differs from part 0's")
            if part.outputs != self.action_space.outputs:
                raise ValueError(
                    f"parts[{j}]: {part.outputs} outputs, the action space has {self.action_space.outputs}"
                )
            if isinstance(part, BetaPart):
                if part.network.outputs != 2 * part.outputs + 1:
                    raise ValueError(
                        f"parts[{j}].network: {part.network.outputs} outputs, a Beta part over "
                        f"{part.outputs} action dimensions needs {2 * part.outputs + 1}"
                    )
                bounds = None if self.action_space.is_discrete else self.action_space.bounds
                if bounds is None or not (np.array_equal(part.low, bounds[0]) and np.array_equal(part.high, bounds[1])):
                    raise ValueError(f"parts[{j}]: a Beta part needs the policy's continuous bounds")
        if self.structure == "single" and len(self.parts) != 1:
            raise ValueError(f"a single policy has exactly one part, not {len(self.parts)}")
        if self.structure == "mixture" and len(self.mixture_weights) != len(self.parts):
            raise ValueError("mixture_weights: one per part")
        if self.structure == "per_timestep" and self.steps_per_part < 1:
            raise ValueError("steps_per_part: must be at least 1")

    # -- construction ---------------------------------------------------------------------

    @classmethod
    def from_proto(cls, policy: pb.Policy) -> LocalPolicy:
        """From the ``Policy`` message of ``GetPolicy``, ``WatchPolicy`` (with weights)."""
        space = ActionSpace.from_proto(policy.action_space)
        if len(policy.parts) == 0:
            parts: list[Part] = [
                LinearPart.from_fields(
                    FeatureMap.from_proto(policy.feature_map),
                    policy.outputs,
                    policy.features,
                    policy.weights,
                )
            ]
            structure = "single"
        else:
            parts = [_part_from_proto(p) for p in policy.parts]
            structure = _STRUCTURES.get(policy.structure, "single")
        return cls(
            structure=structure,
            parts=parts,
            action_space=space,
            mixture_weights=np.asarray(policy.mixture_weights, dtype=np.float64),
            steps_per_part=int(policy.steps_per_part),
            expert_noise=np.asarray(policy.expert_noise, dtype=np.float64),
            version=int(policy.version),
            run_id=policy.run_id,
        )

    @classmethod
    def from_json(cls, policy: Mapping[str, Any]) -> LocalPolicy:
        """From the JSON of ``GET /v1/runs/{id}/policy``."""
        space = ActionSpace.from_json(policy["action_space"])
        parts_json = policy.get("parts") or []
        if not parts_json:
            parts: list[Part] = [
                LinearPart.from_fields(
                    FeatureMap.from_json(policy["feature_map"]),
                    policy["outputs"],
                    policy["features"],
                    policy["weights"],
                )
            ]
            structure = "single"
        else:
            parts = [_part_from_json(p) for p in parts_json]
            structure = policy.get("structure", "single")
        return cls(
            structure=structure,
            parts=parts,
            action_space=space,
            mixture_weights=np.asarray(policy.get("mixture_weights") or [], dtype=np.float64),
            steps_per_part=int(policy.get("steps_per_part") or 0),
            expert_noise=np.asarray(policy.get("expert_noise") or [], dtype=np.float64),
            version=int(policy.get("version", 0)),
            run_id=str(policy.get("run_id", "")),
        )

    # -- evaluation -----------------------------------------------------------------------

    @property
    def input_dim(self) -> int:
        """The length of an observation."""
        return self.parts[0].input_dim

    def _observations(self, observations: ArrayLike) -> np.ndarray:
        x = as_float32(observations)
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[1] != self.input_dim:
            raise ValueError(
                f"observations: shape {np.shape(observations)}, expected (batch, {self.input_dim}) "
                f"or ({self.input_dim},)"
            )
        return x

    def acting_part(self, t: int = 0, draw: float = 0.0) -> Part | None:
        """The part that acts at step ``t`` under ``draw``; ``None`` for an ensemble (all act)."""
        if self.structure == "single":
            return self.parts[0]
        if self.structure == "ensemble":
            return None
        if self.structure == "mixture":
            cumulative = 0.0
            for part, w in zip(self.parts, self.mixture_weights.tolist(), strict=True):
                cumulative += w
                if draw < cumulative:
                    return part
            return self.parts[-1]
        index = int(t) // self.steps_per_part
        return self.parts[min(index, len(self.parts) - 1)]

    def scores(self, observations: ArrayLike, t: int = 0, draw: float = 0.0) -> np.ndarray:
        """The acting part's raw scores, (batch, outputs) float64 (not for ensembles)."""
        part = self.acting_part(t, draw)
        if part is None:
            raise ValueError("an ensemble has no single part's scores; use member_actions")
        return part.scores(self._observations(observations))

    def member_actions(self, observations: ArrayLike) -> np.ndarray:
        """Each part's action as numbers, (parts, batch, outputs): clipped continuous actions
        (float64), or softmax probabilities (of each component, for multi-discrete spaces)."""
        x = self._observations(observations)
        members = []
        for part in self.parts:
            s = part.scores(x)
            if self.action_space.is_categorical:
                members.append(block_softmax(s, self.action_space))
            else:
                low, high = self.action_space.bounds
                lo, hi = low.astype(np.float64), high.astype(np.float64)
                members.append(np.fmin(np.fmax(s, lo), hi))
        return np.stack(members)

    def probabilities(self, observations: ArrayLike, t: int = 0, draw: float = 0.0) -> np.ndarray:
        """Discrete policies: p(a | x), (batch, n), averaged over an ensemble's members or a
        mixture's parts (by weight); the acting part's for the others. Multi-discrete policies:
        each component's probabilities side by side, (batch, sum(nvec))."""
        if not self.action_space.is_categorical:
            raise ValueError("probabilities are for discrete and multi-discrete action spaces")
        x = self._observations(observations)
        if self.structure == "ensemble":
            w = 1.0 / len(self.parts)
            weighted = [(w, p) for p in self.parts]
        elif self.structure == "mixture":
            weighted = list(zip(self.mixture_weights.tolist(), self.parts, strict=True))
        else:
            acting = self.acting_part(t, draw)
            assert acting is not None  # only an ensemble has no acting part
            weighted = [(1.0, acting)]
        total = np.zeros((x.shape[0], self.action_space.outputs))
        for w, part in weighted:
            total = total + block_softmax(part.scores(x), self.action_space) * w
        return total

    def act_batch(self, observations: ArrayLike, t: int = 0, draw: float = 0.0) -> np.ndarray:
        """Actions for a (batch, n) array of observations at step ``t`` under ``draw`` in
        [0, 1): (batch,) int64 for discrete spaces, (batch, components) int64 for multi-discrete
        ones, (batch, k) float32 for continuous ones."""
        x = self._observations(observations)
        part = self.acting_part(t, draw)
        if part is not None:
            return action_from_scores(part.scores(x), self.action_space)
        if self.action_space.is_categorical:
            return action_from_scores(self.probabilities(x), self.action_space)
        members = self.member_actions(x)
        mean = np.add.accumulate(members, axis=0)[-1] / len(self.parts)
        return action_from_scores(mean, self.action_space)

    def act(self, observation: ArrayLike, t: int = 0, draw: float = 0.0) -> int | np.ndarray:
        """The action in one state: an ``int`` for discrete spaces, an int64 array of one index
        per component for multi-discrete ones, a float32 array for continuous ones."""
        actions = self.act_batch(as_float32(observation).reshape(1, -1), t, draw)
        return int(actions[0]) if self.action_space.is_discrete else actions[0]

    __call__ = act

    def disagreement(self, observation: ArrayLike) -> float:
        """How much an ensemble's members disagree in one state: the trace of the covariance of
        their actions (continuous: each dimension scaled by its range; discrete: of their
        probability vectors). 0 for a policy that is not an ensemble."""
        if self.structure != "ensemble" or len(self.parts) < 2:
            return 0.0
        members = self.member_actions(as_float32(observation).reshape(1, -1))[:, 0, :]
        if self.action_space.is_categorical:
            scale = np.ones(members.shape[1])
        else:
            low, high = self.action_space.bounds
            ranges = (high - low).astype(np.float64)
            ok = np.isfinite(ranges) & (ranges > 0)
            scale = np.where(ok, 1.0 / np.where(ok, ranges, 1.0), 1.0)
        var = members.var(axis=0)
        return float(np.sum(var * scale * scale))

    def perturb_expert(self, action: int | np.ndarray, rng: np.random.Generator) -> int | np.ndarray:
        """DART: the expert's action with this version's noise (Gaussian with covariance
        ``expert_noise``, clipped; or, discrete, a uniformly random action with probability
        ``expert_noise[0]``; multi-discrete, each component independently so). Unchanged when
        the version carries no noise."""
        if self.expert_noise.size == 0:
            return action
        if self.action_space.nvec is not None:
            indices: np.ndarray = np.array(action, dtype=np.int64)
            for k, n in enumerate(self.action_space.nvec):
                if rng.random() < float(self.expert_noise[0]):
                    indices[k] = int(rng.integers(0, n))
            return indices
        if self.action_space.is_discrete:
            if rng.random() < float(self.expert_noise[0]):
                return int(rng.integers(0, self.action_space.outputs))
            return action
        k = self.action_space.outputs
        try:
            chol = np.linalg.cholesky(self.expert_noise.reshape(k, k))
        except np.linalg.LinAlgError:
            return action
        eps = chol @ rng.standard_normal(k)
        values = np.asarray(action, dtype=np.float32) + eps.astype(np.float32)
        low, high = self.action_space.bounds
        noisy: np.ndarray = np.fmin(np.fmax(values, low), high)
        return noisy
