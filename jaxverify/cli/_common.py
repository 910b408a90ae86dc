"""What the ``jaxverify`` commands share: exit codes, the usage error, parsers of numbers,
states and matrices, and loading the network and a certificate."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jaxverify.errors import JaxVerifyError

EXIT_USAGE = 2
WEIGHTS_HELP = ("directory of W1.csv.. or .npz (default: shared/data/pendulum_tanh_32x32 or "
                "$JAXVERIFY_WEIGHTS)")


class CLIError(Exception):
    """Bad command-line input: ``flag`` and what was expected."""

    def __init__(self, flag: str, message: str):
        super().__init__(f"{flag}: {message}")


def parse_floats(text: str, flag: str) -> list[float]:
    """``"0.19,3.5"`` -> ``[0.19, 3.5]``."""
    try:
        values = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise CLIError(flag, f"expected comma-separated numbers, got {text!r}") from None
    if not values or not all(np.isfinite(values)):
        raise CLIError(flag, f"expected finite comma-separated numbers, got {text!r}")
    return values


def parse_states(text: str, n: int, flag: str) -> np.ndarray:
    """``"0.19,3.5;0.43,3.0"`` -> array (N, n)."""
    rows = [parse_floats(row, flag) for row in text.split(";") if row.strip()]
    if not rows or any(len(r) != n for r in rows):
        raise CLIError(flag, f"expected states of {n} numbers each ('a,b' or 'a,b;c,d'), got {text!r}")
    return np.asarray(rows, dtype=np.float64)


def parse_varthetas(text: str, flag: str = "--vartheta") -> list[int]:
    values = parse_floats(text, flag)
    if any(v < 1 or v != int(v) for v in values):
        raise CLIError(flag, f"expected integers >= 1 (e.g. 4 or 1,2,3,4), got {text!r}")
    return [int(v) for v in values]


def parse_spd(text: str, n: int, flag: str) -> np.ndarray:
    """``"a,b;c,d"`` -> a symmetric positive-definite (n, n) matrix."""
    rows = [parse_floats(row, flag) for row in text.split(";") if row.strip()]
    if len(rows) != n or any(len(r) != n for r in rows):
        shape = (len(rows), len(rows[0]) if rows else 0) if len({len(r) for r in rows}) <= 1 else "ragged"
        raise CLIError(flag, f"expected a {n}x{n} matrix 'a,b;c,d', got shape {shape} from {text!r}")
    mat = np.asarray(rows, dtype=np.float64)
    if not np.allclose(mat, mat.T):
        raise CLIError(flag, f"expected a symmetric matrix, got {text!r}")
    if np.linalg.eigvalsh(mat).min() <= 0:
        raise CLIError(flag, f"expected a positive-definite matrix, got eigenvalues {np.linalg.eigvalsh(mat)}")
    return mat


def load_network(weights: str | None, u_max: float | None):
    from jaxverify.network import WEIGHTS_ENV, find_pendulum_weights, load_weights

    path = Path(weights) if weights else find_pendulum_weights()
    if path is None:
        raise CLIError(
            "--weights",
            "the paper's weights were not found; pass --weights DIR (W1.csv, W2.csv, ...), set "
            f"{WEIGHTS_ENV}, or place shared/data/pendulum_tanh_32x32 beside the repository",
        )
    try:
        return load_weights(path, u_max=u_max), path
    except JaxVerifyError as exc:
        raise CLIError("--weights", str(exc)) from None


def read_certificate(path: str, flag: str = "--certificate"):
    """The :class:`~jaxverify.certificates.Certificate` in the JSON file ``path``."""
    from jaxverify.certificates import Certificate

    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise CLIError(flag, f"cannot read {path} as JSON: {exc}") from None
    try:
        return Certificate.from_json_dict(doc)
    except JaxVerifyError as exc:
        raise CLIError(flag, str(exc)) from None
