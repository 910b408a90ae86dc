"""The table of plant-nonlinearity facts: what a certificate may rely on about a scalar plant
nonlinearity ``omega = theta(nu)`` on ``|nu| <= phi`` (DESIGN item 2).

Each row (:data:`NONLINEARITIES`, keyed by the name a system file uses) gives the function and,
for its parameters and a range ``phi``: the sector ``[a, b]`` (``a nu^2 <= omega nu <= b nu^2``),
the slope bounds ``[m, l]`` (``m <= (theta(p) - theta(q)) / (p - q) <= l``; None where only a
sector is known, which rules out the off-by-one IQC), and ``max |theta(nu)|``. The IQC checks
(``certificates.validity.iqc_check``) and the intersample range LMIs use these facts.
:class:`Nonlinearity` is one row with its parameters: hashable, compared by value, and callable,
so that it serves as ``Plant.theta``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import jax.numpy as jnp

from jaxverify.errors import SettingError


def x_minus_sin_x(nu):
    """The pendulum's uncertainty ``omega = nu - sin(nu)`` (Section 5)."""
    return nu - jnp.sin(nu)


class _Optional:
    def __repr__(self) -> str:
        return "OPTIONAL"


OPTIONAL = _Optional()
"""The default of a parameter that may be left out (None in ``Nonlinearity.params``; its row's
functions say what that means); a default of None means required."""


@dataclasses.dataclass(frozen=True)
class Row:
    """One kind of nonlinearity: its parameters and its facts as functions of ``(phi, params)``.

    Attributes:
        name: The name in system files, e.g. ``"saturation"``.
        text: How messages name it, e.g. ``"x - sin x"``.
        params: Parameter names and their defaults (None: required; :data:`OPTIONAL`: may be
            left out).
        fn: ``(nu, params) -> omega``, in JAX.
        sector, slope, bound: ``(phi, params) -> facts`` (``slope`` None: not slope-restricted).
        check: ``params -> None``, raises :class:`SettingError` for invalid parameters.
        max_phi: The largest range ``phi`` on which the facts are derived.
        source: Where the facts come from.
    """

    name: str
    text: str
    params: tuple[tuple[str, float | _Optional | None], ...]
    fn: Callable
    sector: Callable[[float, dict], tuple[float, float]]
    slope: Callable[[float, dict], tuple[float, float]] | None
    bound: Callable[[float, dict], float]
    check: Callable[[dict], None]
    source: str
    max_phi: float = math.inf


def _positive(name: str):
    def check(p: dict) -> None:
        if not p[name] > 0:
            raise SettingError(f"expected {name} > 0, got {p[name]}")
    return check


def _nonnegative(name: str):
    def check(p: dict) -> None:
        if not p[name] >= 0:
            raise SettingError(f"expected {name} >= 0, got {p[name]}")
    return check


def _no_params(p: dict) -> None:
    return None


def _sector_params(p: dict) -> None:
    if not p["lower"] <= p["upper"]:
        raise SettingError(f"expected sector lower <= upper, got [{p['lower']}, {p['upper']}]")
    gain = p["gain"] if p["gain"] is not None else (p["lower"] + p["upper"]) / 2
    if not p["lower"] <= gain <= p["upper"]:
        raise SettingError(f"expected the simulated gain inside the sector [{p['lower']}, "
                           f"{p['upper']}], got gain = {gain}")


def _sector_gain(p: dict) -> float:
    return p["gain"] if p["gain"] is not None else (p["lower"] + p["upper"]) / 2


NONLINEARITIES: dict[str, Row] = {row.name: row for row in (
    Row("x_minus_sin_x", "x - sin x", (), lambda nu, p: x_minus_sin_x(nu),
        # odd, slope 1 - cos nu in [0, 1 - cos phi] and (nu - sin nu)/nu increasing on |nu| <= pi
        sector=lambda phi, p: (0.0, (phi - math.sin(phi)) / phi),
        slope=lambda phi, p: (0.0, 1.0 - math.cos(phi)),
        bound=lambda phi, p: phi - math.sin(phi), check=_no_params,
        source="Section 5 of the paper; derivative 1 - cos nu", max_phi=math.pi),
    Row("saturation", "saturation", (("level", 1.0),),
        lambda nu, p: jnp.clip(nu, -p["level"], p["level"]),
        sector=lambda phi, p: (min(1.0, p["level"] / phi), 1.0),
        slope=lambda phi, p: (0.0 if phi > p["level"] else 1.0, 1.0),
        bound=lambda phi, p: min(phi, p["level"]), check=_positive("level"),
        source="clip(nu, -level, level): slope in {0, 1}, sat(phi)/phi = level/phi"),
    Row("dead_zone", "dead zone", (("width", 1.0),),
        lambda nu, p: nu - jnp.clip(nu, -p["width"], p["width"]),
        sector=lambda phi, p: (0.0, max(0.0, 1.0 - p["width"] / phi)),
        slope=lambda phi, p: (0.0 if p["width"] > 0 else 1.0, 1.0 if phi > p["width"] else 0.0),
        bound=lambda phi, p: max(0.0, phi - p["width"]), check=_nonnegative("width"),
        source="nu - clip(nu, -width, width): slope in {0, 1}, dz(phi)/phi = 1 - width/phi"),
    Row("sector", "a sector-bounded uncertainty", (("lower", None), ("upper", None),
                                                    ("gain", OPTIONAL)),
        lambda nu, p: _sector_gain(p) * nu,  # simulated as the linear member omega = gain nu
        sector=lambda phi, p: (p["lower"], p["upper"]), slope=None,
        bound=lambda phi, p: max(abs(p["lower"]), abs(p["upper"])) * phi,
        check=_sector_params,
        source="given: any omega with (omega - lower nu)(upper nu - omega) >= 0; simulated as "
               "omega = gain nu (default the sector's middle)"),
)}
"""The plant nonlinearities whose facts are known, by system-file name."""


@dataclasses.dataclass(frozen=True)
class Nonlinearity:
    """One row of :data:`NONLINEARITIES` with its parameters: ``omega = theta(nu)``.

    Callable (``Plant.theta``), hashable and compared by value. ``sector(phi)``,
    ``slope(phi)`` (None where not slope-restricted) and ``bound(phi)`` give its facts on
    ``|nu| <= phi``.
    """

    kind: str
    params: tuple[tuple[str, float], ...] = ()

    def __post_init__(self):
        if self.kind not in NONLINEARITIES:
            raise SettingError(f"expected a nonlinearity in {sorted(NONLINEARITIES)}, got "
                               f"{self.kind!r}; for another one extend jaxverify.nonlinearities."
                               f"NONLINEARITIES with its sector, slope and bound")
        row = NONLINEARITIES[self.kind]
        allowed = dict(row.params)
        given = dict(self.params)
        unknown = sorted(set(given) - set(allowed))
        if unknown:
            raise SettingError(f"expected parameters of {row.name} among {sorted(allowed)}, got "
                               f"{unknown}")
        missing = sorted(k for k, d in allowed.items() if d is None and k not in given)
        if missing:
            raise SettingError(f"expected the parameters {missing} of {row.name}")
        full = tuple((k, None if (v := given.get(k, d)) is None or v is OPTIONAL else float(v))
                     for k, d in row.params)
        object.__setattr__(self, "params", full)
        row.check(self._p)

    @property
    def row(self) -> Row:
        return NONLINEARITIES[self.kind]

    @property
    def _p(self) -> dict:
        return dict(self.params)

    @property
    def name(self) -> str:
        args = ", ".join(f"{k} = {v:g}" for k, v in self.params if v is not None)
        return self.row.text + (f" ({args})" if args else "")

    def __call__(self, nu):
        return self.row.fn(nu, self._p)

    def _phi(self, phi: float) -> float:
        phi = float(phi)
        if not 0 < phi <= self.row.max_phi:
            raise SettingError(f"expected the range 0 < phi <= {self.row.max_phi:g} of "
                               f"{self.name} (where its facts are derived), got {phi:g}")
        return phi

    def sector(self, phi: float) -> tuple[float, float]:
        return tuple(float(v) for v in self.row.sector(self._phi(phi), self._p))

    def slope(self, phi: float) -> tuple[float, float] | None:
        if self.row.slope is None:
            return None
        return tuple(float(v) for v in self.row.slope(self._phi(phi), self._p))

    def bound(self, phi: float) -> float:
        return float(self.row.bound(self._phi(phi), self._p))


X_MINUS_SIN_X = Nonlinearity("x_minus_sin_x")
"""The pendulum's ``x - sin x``."""


def nonlinearity_facts(theta: Callable) -> Nonlinearity | None:
    """The facts of ``theta``: itself if it is a :class:`Nonlinearity`, the row of
    :func:`x_minus_sin_x` for that function, None if unknown (the IQCs are then not checked)."""
    if isinstance(theta, Nonlinearity):
        return theta
    return X_MINUS_SIN_X if theta is x_minus_sin_x else None
