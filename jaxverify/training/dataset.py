"""Expert demonstrations as a data set: :class:`Dataset`, a seeded box of states, and the
``.npz`` + ``.json`` files (each written atomically) that ``jaxverify train`` keeps."""

from __future__ import annotations

import dataclasses
import json
import zipfile
from pathlib import Path

import jax
import numpy as np

from jaxverify._atomic import atomic_write
from jaxverify.errors import SettingError, ShapeError

DATASET_FORMAT = "jaxverify-dataset"
DATASET_VERSION = 1


def jsonable(value):
    """A number or nested list of ``value`` (float64), for the JSON settings."""
    arr = np.asarray(value, dtype=np.float64)
    return float(arr) if arr.ndim == 0 else arr.tolist()


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    """Expert demonstrations: the states where the expert answered and its actions.

    Attributes:
        states: shape ``(N, n)``, float64.
        actions: shape ``(N, m)``, float64.
        infeasible: indices, into the states the expert was asked about, where it gave no
            action (MPC infeasible or solver failure); those states are not in ``states``.
        infeasible_states: those states, shape ``(len(infeasible), n)``.
        settings: how it was made (expert, its settings, solver status counts); JSON-able.
    """

    states: np.ndarray
    actions: np.ndarray
    infeasible: np.ndarray
    infeasible_states: np.ndarray
    settings: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        s, a = np.shape(self.states), np.shape(self.actions)
        if len(s) != 2 or len(a) != 2 or a[0] != s[0]:
            raise ShapeError(f"expected states (N, n) and actions (N, m), got {s} and {a}")
        if np.shape(self.infeasible) != (np.shape(self.infeasible_states)[0],):
            raise ShapeError(
                f"expected one infeasible index per infeasible state, got "
                f"{np.shape(self.infeasible)} and {np.shape(self.infeasible_states)}"
            )

    @property
    def size(self) -> int:
        return int(self.states.shape[0])

    @property
    def infeasible_count(self) -> int:
        return len(self.infeasible)

    @property
    def requested(self) -> int:
        """How many states the expert was asked about."""
        return self.size + self.infeasible_count


def sample_box(key_or_seed, lower, upper, count: int) -> np.ndarray:
    """``count`` states drawn uniformly from the box ``[lower, upper]``, shape ``(count, n)``.

    Args:
        key_or_seed: a ``jax.random`` key or an int seed.
        lower, upper: the box's corners, shape ``(n,)``.
    """
    lower, upper = (np.atleast_1d(np.asarray(c, np.float64)) for c in (lower, upper))
    if lower.shape != upper.shape or lower.ndim != 1:
        raise ShapeError(f"expected box corners of one shape (n,), got {lower.shape} and "
                         f"{upper.shape}")
    if not np.all(lower <= upper) or not np.all(np.isfinite(lower + upper)):
        raise SettingError(f"expected finite lower <= upper, got {lower.tolist()} and "
                           f"{upper.tolist()}")
    if not (isinstance(count, (int, np.integer)) and count >= 1):
        raise SettingError(f"expected a sample count >= 1, got {count!r}")
    key = jax.random.PRNGKey(key_or_seed) if isinstance(key_or_seed, (int, np.integer)) \
        else key_or_seed
    unit = np.asarray(jax.random.uniform(key, (int(count), lower.size)), np.float64)
    return lower + unit * (upper - lower)


def _paths(path) -> tuple[Path, Path]:
    path = Path(path)
    base = path.with_suffix("") if path.suffix in (".npz", ".json") else path
    return base.with_name(base.name + ".npz"), base.with_name(base.name + ".json")


def save_dataset(ds: Dataset, path) -> tuple[Path, Path]:
    """Write ``path.npz`` (arrays) and ``path.json`` (settings and counts), each atomically.

    ``path`` may end in ``.npz``; returns the two paths written.
    """
    npz, js = _paths(path)
    npz.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"states": np.asarray(ds.states, np.float64),
              "actions": np.asarray(ds.actions, np.float64),
              "infeasible": np.asarray(ds.infeasible, np.int64),
              "infeasible_states": np.asarray(ds.infeasible_states, np.float64)}
    meta = {"format": DATASET_FORMAT, "version": DATASET_VERSION, "size": ds.size,
            "n": int(ds.states.shape[1]), "m": int(ds.actions.shape[1]),
            "requested": ds.requested, "infeasible_count": ds.infeasible_count,
            "settings": ds.settings}
    text = json.dumps(meta, indent=2, default=jsonable) + "\n"
    atomic_write(npz, lambda fh: np.savez(fh, **arrays))
    atomic_write(js, lambda fh: fh.write(text.encode()))
    return npz, js


def load_dataset(path) -> Dataset:
    """Read a data set written by :func:`save_dataset` (``path`` with or without ``.npz``).

    Raises:
        SettingError: a file is missing, unreadable, or not a jaxverify data set.
        ShapeError: the arrays do not fit together or disagree with the JSON's counts.
    """
    npz, js = _paths(path)
    missing = [str(p) for p in (npz, js) if not p.is_file()]
    if missing:
        raise SettingError(f"expected a data set file {missing[0]}, got no such file")
    try:
        meta = json.loads(js.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SettingError(f"expected {js} to be a JSON document, got {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != DATASET_FORMAT:
        got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise SettingError(f"expected {js} of format {DATASET_FORMAT!r}, got {got!r}")
    if meta.get("version") != DATASET_VERSION:
        raise SettingError(f"expected {js} of version {DATASET_VERSION}, got "
                           f"{meta.get('version')!r}")
    if not zipfile.is_zipfile(npz):
        raise SettingError(f"expected {npz} to be a .npz archive, got a file that is not one")
    try:
        with np.load(npz, allow_pickle=False) as data:
            arrays = {k: np.asarray(data[k]) for k in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise SettingError(f"expected {npz} to be a .npz archive, got {exc}") from None
    expected = {"states": (meta.get("size"), meta.get("n")),
                "actions": (meta.get("size"), meta.get("m")),
                "infeasible": (meta.get("infeasible_count"),),
                "infeasible_states": (meta.get("infeasible_count"), meta.get("n"))}
    if not set(expected) <= set(arrays):
        raise SettingError(f"expected arrays {list(expected)} in {npz}, got {sorted(arrays)}")
    for k, shape in expected.items():
        if tuple(arrays[k].shape) != shape:
            raise ShapeError(f"expected {k} of shape {shape} in {npz} (from {js.name}), got "
                             f"{tuple(arrays[k].shape)}")
    states, actions = arrays["states"], arrays["actions"]
    if not (np.all(np.isfinite(states)) and np.all(np.isfinite(actions))):
        raise SettingError(f"expected finite states and actions in {npz}, got NaN or inf")
    return Dataset(states=states.astype(np.float64), actions=actions.astype(np.float64),
                   infeasible=arrays["infeasible"].astype(np.int64),
                   infeasible_states=arrays["infeasible_states"].astype(np.float64),
                   settings=meta.get("settings", {}))
