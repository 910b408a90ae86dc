"""The feed-forward network pi_DNN of (dnn): a Flax MLP, its weight lists, load and save.

A :class:`Network` is the pytree the rest of jaxverify works on: weights ``W_1 .. W_{l+1}``,
biases, the activation's name and an optional output saturation ``u = sat(W_{l+1} m_l)``.
Weight files are a directory of ``W1.csv .. Wk.csv`` (+ optional ``b1.csv ..``), as in
``shared/data/pendulum_tanh_32x32``, or one ``.npz`` with arrays ``W1 .., b1 ..``.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import warnings
import zipfile
from pathlib import Path
from typing import Sequence

import jax.numpy as jnp
import numpy as np

from jaxverify._pytree import as_array, has_shape, is_concrete, pytree_dataclass, static_field
from jaxverify.activations import get_activation
from jaxverify.errors import SettingError, ShapeError, WeightsError

WEIGHTS_ENV = "JAXVERIFY_WEIGHTS"
PENDULUM_WEIGHTS = Path("data") / "pendulum_tanh_32x32"


@pytree_dataclass
class Network:
    """pi_DNN of (dnn): ``m_0 = x``, ``m_i = phi(W_i m_{i-1} + b_i)``, ``u = W_{l+1} m_l + b_{l+1}``.

    Attributes:
        weights: ``(W_1, ..., W_{l+1})``, ``W_i`` of shape ``(a_i, a_{i-1})``.
        biases: ``(b_1, ..., b_{l+1})``; zeros when bias-free (the default in the paper).
        activation: the hidden activation's name (see :mod:`jaxverify.activations`).
        u_max: if set, the applied input is ``clip(u, -u_max, u_max)``.
    """

    weights: tuple
    biases: tuple
    activation: str = static_field(default="tanh")
    u_max: float | None = static_field(default=None)

    def __post_init__(self):
        get_activation(self.activation)
        if self.u_max is not None and not self.u_max > 0:
            raise SettingError(f"expected u_max > 0 or None, got {self.u_max}")
        if not all(has_shape(w) for w in self.weights):
            return
        if len(self.weights) < 1:
            raise ShapeError("expected at least one weight matrix")
        if len(self.biases) != len(self.weights):
            raise ShapeError(
                f"expected {len(self.weights)} bias vectors, got {len(self.biases)}"
            )
        for i, w in enumerate(self.weights):
            if w.ndim != 2:
                raise ShapeError(f"expected W{i + 1} to be a matrix, got shape {tuple(w.shape)}")
            if i > 0 and w.shape[1] != self.weights[i - 1].shape[0]:
                expected = (w.shape[0], self.weights[i - 1].shape[0])
                raise ShapeError(f"expected W{i + 1} of shape {expected}, got {tuple(w.shape)}")
            b = self.biases[i]
            if has_shape(b) and tuple(b.shape) != (w.shape[0],):
                raise ShapeError(f"expected b{i + 1} of shape {(w.shape[0],)}, got {tuple(b.shape)}")
        for i, arr in enumerate(list(self.weights) + list(self.biases)):
            if is_concrete(arr) and not np.all(np.isfinite(np.asarray(arr))):
                kind = "W" if i < len(self.weights) else "b"
                index = i % len(self.weights) + 1
                raise WeightsError(f"{kind}{index} contains NaN or inf values")

    @property
    def n(self) -> int:
        """State dimension a_0."""
        return self.weights[0].shape[1]

    @property
    def m(self) -> int:
        """Input dimension (rows of W_{l+1})."""
        return self.weights[-1].shape[0]

    @property
    def widths(self) -> tuple[int, ...]:
        """Hidden widths ``(a_1, ..., a_l)``."""
        return tuple(w.shape[0] for w in self.weights[:-1])

    @property
    def has_bias(self) -> bool:
        return any(is_concrete(b) and np.any(np.asarray(b) != 0) for b in self.biases)


def network_sha256(net: Network) -> str | None:
    """SHA-256 of what the network computes: activation, ``u_max`` and every weight and bias
    (shape and float64 bytes, in order); None while the weights are traced. A certificate
    records it, and the checker compares it with the network it is given."""
    arrays = (*net.weights, *net.biases)
    if not all(is_concrete(a) for a in arrays):
        return None
    h = hashlib.sha256(f"{net.activation}|{net.u_max!r}".encode())
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a, np.float64))
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def network_from_weights(
    weights: Sequence, biases: Sequence | None = None, activation: str = "tanh",
    u_max: float | None = None,
) -> Network:
    """Build a :class:`Network` from a list of weight matrices (biases default to zero)."""
    weights = tuple(as_array(w) for w in weights)
    if biases is None:
        biases = tuple(as_array(np.zeros(w.shape[0], dtype=w.dtype)) for w in weights)
    else:
        biases = tuple(as_array(b) for b in biases)
    return Network(weights=weights, biases=biases, activation=activation, u_max=u_max)


def preactivations(net: Network, x) -> list:
    """The pre-activations ``p_1 .. p_l`` and the unsaturated output ``p_{l+1}`` at ``x``.

    ``x`` has shape ``(..., n)``; every entry has shape ``(..., a_i)``.
    """
    act = get_activation(net.activation).fn
    out, m = [], x
    for i, (w, b) in enumerate(zip(net.weights, net.biases)):
        p = m @ w.T + b
        out.append(p)
        if i < len(net.weights) - 1:
            m = act(p)
    return out


def forward(net: Network, x, saturate: bool = True):
    """``u = pi_DNN(x)`` of (dnn), clipped to ``[-u_max, u_max]`` when ``u_max`` is set."""
    u = preactivations(net, x)[-1]
    if saturate and net.u_max is not None:
        u = jnp.clip(u, -net.u_max, net.u_max)
    return u


def __getattr__(name: str):
    """``MLP``, the Flax model, made on first use (PEP 562): importing flax is 0.16-0.22 s of
    the start of every command, and only the Flax model needs it."""
    if name == "MLP":
        return _flax_mlp()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@functools.cache
def _flax_mlp() -> type:
    import flax.linen as nn

    class MLP(nn.Module):
        """Flax MLP of (dnn): ``features = (a_1, ..., a_l, m)``.

        Attributes:
            features: hidden widths followed by the output size.
            activation: the hidden activation's name.
            use_bias: bias-free by default, as in the paper.
            u_max: optional output saturation.
        """

        features: Sequence[int]
        activation: str = "tanh"
        use_bias: bool = False
        u_max: float | None = None

        @nn.compact
        def __call__(self, x):
            act = get_activation(self.activation).fn
            for i, width in enumerate(self.features):
                x = nn.Dense(width, use_bias=self.use_bias, name=f"layer_{i + 1}")(x)
                if i < len(self.features) - 1:
                    x = act(x)
            if self.u_max is not None:
                x = jnp.clip(x, -self.u_max, self.u_max)
            return x

    MLP.__qualname__ = "MLP"  # jaxverify.network.MLP, as pickle and repr look it up
    return MLP


def network_from_flax(module, params) -> Network:
    """Convert a Flax :class:`MLP` and its parameters into a :class:`Network`."""
    params = params.get("params", params)
    weights, biases = [], []
    for i, width in enumerate(module.features):
        layer = params[f"layer_{i + 1}"]
        weights.append(jnp.asarray(layer["kernel"]).T)  # Flax stores (in, out)
        biases.append(jnp.asarray(layer["bias"]) if "bias" in layer else jnp.zeros(width))
    return network_from_weights(weights, biases, module.activation, module.u_max)


def network_to_flax(net: Network) -> tuple:
    """Convert a :class:`Network` into a Flax :class:`MLP` and its parameters."""
    use_bias = net.has_bias
    module = _flax_mlp()(
        features=tuple(w.shape[0] for w in net.weights), activation=net.activation,
        use_bias=use_bias, u_max=net.u_max,
    )
    params = {}
    for i, (w, b) in enumerate(zip(net.weights, net.biases)):
        layer = {"kernel": jnp.asarray(w).T}
        if use_bias:
            layer["bias"] = jnp.asarray(b)
        params[f"layer_{i + 1}"] = layer
    return module, {"params": params}


def _read_csv(path: Path) -> np.ndarray:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise WeightsError(f"cannot read {path}: {reason}") from None
    if not text.strip():
        raise WeightsError(f"{path} is empty: expected a matrix of comma-separated numbers")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            arr = np.loadtxt(text.splitlines(), delimiter=",", ndmin=2, dtype=np.float64)
    except ValueError as exc:
        raise WeightsError(f"cannot parse {path} as comma-separated numbers: {exc}") from None
    if not np.all(np.isfinite(arr)):
        raise WeightsError(f"{path} contains NaN or inf values")
    return arr


def _indexed(names, prefix: str) -> list[int]:
    pattern = re.compile(rf"^{prefix}(\d+)$")
    return sorted(int(mt.group(1)) for nm in names if (mt := pattern.match(nm)))


def _assemble(arrays: dict, source, activation: str, u_max: float | None) -> Network:
    idx = _indexed(arrays, "W")
    if not idx:
        raise WeightsError(f"no weight matrices W1, W2, ... found in {source}")
    if idx != list(range(1, len(idx) + 1)):
        raise WeightsError(f"expected weights W1..W{len(idx)} in {source}, found W{idx}")
    weights = [np.atleast_2d(arrays[f"W{i}"]) for i in idx]
    biases = []
    for i, w in zip(idx, weights):
        b = arrays.get(f"b{i}")
        biases.append(np.zeros(w.shape[0]) if b is None else np.asarray(b, dtype=np.float64).ravel())
    return network_from_weights(weights, biases, activation, u_max)


def load_weights(path, activation: str = "tanh", u_max: float | None = None) -> Network:
    """Load a network from a directory of ``W*.csv`` (+ ``b*.csv``) or from an ``.npz`` file.

    Raises:
        WeightsError: the path is missing, holds no weights, or weights are not finite.
        ShapeError: consecutive weight matrices do not fit together.
    """
    path = Path(path)
    if not path.exists():
        raise WeightsError(
            f"weights not found at {path}; pass --weights DIR (a directory of W1.csv, W2.csv, "
            f"...) or set {WEIGHTS_ENV}; the paper's network is shared/{PENDULUM_WEIGHTS}"
        )
    if path.is_dir():
        files = {p.stem: p for p in path.glob("*.csv")}
        arrays = {name: _read_csv(p) for name, p in files.items() if re.match(r"^[Wb]\d+$", name)}
    else:
        try:
            with open(path, "rb"):
                pass
        except OSError as exc:
            raise WeightsError(f"cannot read {path}: {exc.strerror or exc}") from None
        if not zipfile.is_zipfile(path):
            raise WeightsError(
                f"expected a directory of W1.csv, W2.csv, ... or a .npz archive, got {path}, "
                f"which is not a valid .npz archive (not a zip file)"
            )
        try:
            with np.load(path) as data:
                arrays = {k: np.asarray(data[k], dtype=np.float64) for k in data.files}
        except (OSError, ValueError, TypeError, zipfile.BadZipFile) as exc:
            raise WeightsError(f"cannot read {path} as .npz: {exc}") from None
    return _assemble(arrays, path, activation, u_max)


def save_weights(net: Network, path) -> None:
    """Save to a directory of CSV files, or to ``path`` if it ends in ``.npz``."""
    path = Path(path)
    arrays = {f"W{i + 1}": np.asarray(w, dtype=np.float64) for i, w in enumerate(net.weights)}
    if net.has_bias:
        arrays.update({f"b{i + 1}": np.asarray(b, dtype=np.float64) for i, b in enumerate(net.biases)})
    if path.suffix == ".npz":
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **arrays)
        return
    path.mkdir(parents=True, exist_ok=True)
    for name, arr in arrays.items():
        np.savetxt(path / f"{name}.csv", np.atleast_2d(arr), delimiter=",", fmt="%.18e")


def find_pendulum_weights() -> Path | None:
    """Where the paper's weights are: ``$JAXVERIFY_WEIGHTS``, or ``shared/data/...`` beside the
    repository or the working directory. None if absent."""
    env = os.environ.get(WEIGHTS_ENV)
    if env:
        return Path(env)
    here = Path(__file__).resolve().parent.parent
    for root in (here.parent / "shared", Path.cwd().parent / "shared", Path.cwd() / "shared"):
        candidate = root / PENDULUM_WEIGHTS
        if (candidate / "W1.csv").exists():
            return candidate
    return None
