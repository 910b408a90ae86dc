"""What every certificate problem shares: settings checks, the network model, the variables,
and the local-validity LMIs (DESIGN.md, Math conventions 1-5).

A certificate is built in two steps: the scheme module (``time_triggered``, ``event_triggered``)
assembles a :class:`Problem` (variables, LMIs as JAX functions, settings, the reasons why the
result would not be a proof), and :func:`jaxverify.certificates.roa.solve_problem` solves it
for an objective and returns a :class:`~jaxverify.certificates._result.Certificate`.

Local validity (region, range and intersample LMIs, the IQC check) is in
:mod:`jaxverify.certificates._validity`; its names are re-exported here.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp
import numpy as np

from jaxverify.bounds import Interval, network_sectors
from jaxverify.certificates._sdp import (
    LMI,
    SolverOptions,
    VariableSpec,
    full,
    nonneg_vector,
    require_solvers,
    symmetric,
)
from jaxverify.certificates._theorem1_blocks import PROFILES, Theorem1Structure
from jaxverify.certificates._validity import (  # noqa: F401  (re-exported)
    GAP_INTERSAMPLE,
    intersample_bounds,
    iqc_check,
    omega_bound,
    validity_lmis,
)
from jaxverify.errors import SettingError, ShapeError, UnsoundSettingError

OBJECTIVES = ("trace", "logdet")
SATURATION_MODES = ("model", "ignore")
CLARABEL_TOLERANCES = (("tol_feas", 1e-8), ("tol_gap_abs", 1e-8), ("tol_gap_rel", 1e-8))
"""Clarabel's own default tolerances (tighter ones cost iterations and end "inaccurate")."""
DEFAULT_OPTIONS = SolverOptions(solver="IPM", fallback=None, eps=1e-5, nonstrict_eps=1e-6)
"""Solver options of the ``certify_*`` functions when none are given: the built-in IPM alone.
When it stops without a feasible point and without an infeasibility certificate (problems at
the edge of feasibility), the result is ``solver_error`` with a hint; Clarabel as fallback
(``SolverOptions(fallback="CLARABEL", fallback_kwargs=CLARABEL_TOLERANCES)``, CLI
``--fallback CLARABEL``) then takes minutes on the paper's network, so it is not the default.

The margins imposed in the solve (``eps`` on strict, ``nonstrict_eps`` on nonstrict LMIs) are
larger than the solver's residuals, so that the returned point passes the float64 check, which
still only asks ``check_margin = 1e-9`` of strict and 0 of nonstrict constraints. On the
paper's network (Theorem 1, paper profile) this took 31 instead of 44 Clarabel iterations
and gave a verified point where the tight defaults gave ``solver_inaccurate``.
"""


def default_options(options: SolverOptions | None) -> SolverOptions:
    """``options``, or :data:`DEFAULT_OPTIONS` when None."""
    return DEFAULT_OPTIONS if options is None else options


def check_real(name: str, value: Any, *, lo: float | None = None, hi: float | None = None,
               strict_lo: bool = False) -> float:
    """``float(value)``, finite and in range, else :class:`SettingError` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise SettingError(f"expected {name} a real number, got {value!r}")
    value = float(value)
    below = lo is not None and (value <= lo if strict_lo else value < lo)
    if not math.isfinite(value) or below or (hi is not None and value > hi):
        rng = f"{'(' if strict_lo else '['}{lo if lo is not None else '-inf'}, " \
              f"{hi if hi is not None else 'inf'}]"
        raise SettingError(f"expected {name} finite and in {rng}, got {value!r}")
    return value


def xi_ratio_lmis(xi_ratio: Any) -> list[LMI]:
    """``[Xi_1 - xi_ratio Xi_2 >= 0]`` (nonstrict, named ``xi_ratio``), or ``[]`` for None.

    Not part of Theorems 1 and 2: an extra constraint on the trigger matrices, so a
    certificate with it is as sound as one without. The trace objective leaves Xi free, and
    both (ma1) and (ma2) gain from a large Xi_2 and a small Xi_1, so without it the solver
    returns a trigger whose ``beta`` (as2) / ``S`` (st3) is negative as soon as the error is
    not zero: a transmission at every check. ``xi_ratio = 1`` weights the error no more than
    the state."""
    if xi_ratio is None:
        return []
    c = check_real("xi_ratio", xi_ratio, lo=0.0, strict_lo=True)
    return [LMI("xi_ratio", lambda v: v["Xi1"] - c * v["Xi2"], False, ">=0")]


def check_vartheta(name: str, value: Any) -> int:
    """An integer sampling interval ``>= 1`` (Section 3.1: ``vartheta in N_{>=1}``)."""
    v = check_real(name, value, lo=1.0)
    if v != int(v):
        raise SettingError(f"expected {name} an integer >= 1 (a number of steps), got {value!r}")
    return int(v)


def check_common(*, delta_rho: Any, delta_sigma: Any, profile: str, objective: str,
                 saturation: str, options: Any) -> tuple[float, float | None]:
    """Checks the settings every scheme has; returns ``(delta_rho, delta_sigma)`` as floats.

    Raises:
        SettingError: On a bad profile, objective, saturation mode, delta_rho or delta_sigma.
        SolverError: If the solver (or its fallback) is not installed.
    """
    if profile not in PROFILES:
        raise SettingError(f"expected profile in {PROFILES}, got {profile!r}")
    if objective not in OBJECTIVES:
        raise SettingError(f"expected objective in {OBJECTIVES}, got {objective!r}")
    if saturation not in SATURATION_MODES:
        raise SettingError(f"expected saturation in {SATURATION_MODES}, got {saturation!r}")
    dr = check_real("delta_rho", delta_rho, lo=0.0, strict_lo=True)
    ds = None if delta_sigma is None else check_real("delta_sigma", delta_sigma, lo=0.0,
                                                     strict_lo=True)
    require_solvers(options)
    return dr, ds


@dataclasses.dataclass(frozen=True, eq=False)
class NetworkModel:
    """The network as the LMIs see it: weights, local sectors, region, input bound.

    Attributes:
        weights: ``(W_1, ..., W_{l+1})``, plus ``I_m`` when the saturation is modelled as one
            more sector-bounded layer ``m_{l+1} = sat(W_{l+1} m_l)``, ``u = I m_{l+1}``.
        W1: first-layer weights (the region LMIs).
        rho, sigma: local sectors of every modelled neuron (hidden, then saturation).
        p_bar: first-layer pre-activation bounds (``|W_{1,j} x| <= p_bar_j``).
        u_bound: bound on the applied ``|u_i|`` when the held state is in the region.
        saturation: ``"modelled"``, ``"ignored"`` or ``"none"`` (the network has no u_max).
        reasons: why these choices do not give a proof (empty when sound).
        info: JSON-able facts for ``settings`` (true sigma, the output interval, ...).
    """

    weights: tuple
    W1: np.ndarray
    rho: np.ndarray
    sigma: np.ndarray
    p_bar: np.ndarray
    u_bound: np.ndarray
    saturation: str
    reasons: tuple[str, ...]
    info: dict


def network_model(net: Any, *, delta_rho: float, delta_sigma: float | None, profile: str,
                  saturation: str = "model",
                  sectors: tuple[Any, Any] | None = None) -> NetworkModel:
    """IBP over ``p_1 in [-delta_rho, delta_rho]`` (``p* = 0``) and the local sectors.

    Sound profile: sigma from the activation; a ``delta_sigma`` above it is used (a wider
    sector), one below raises. The saturation, if ``net.u_max`` is set and
    ``saturation="model"``, becomes one more layer with its IBP sector (DESIGN item 5).
    Paper profile: ``sigma = delta_sigma`` (default 1) for every hidden neuron, IBP with the
    paper's radius rule, the saturation ignored; each choice is a reason.

    Args:
        sectors: ``(rho, sigma)`` for every modelled neuron, replacing the computed ones (tests,
            negative controls). Sound iff they contain the computed sectors.

    Raises:
        SettingError: A network with biases. UnsoundSettingError: ``delta_sigma`` too small
            (sound profile). ShapeError: ``sectors`` of the wrong length.
    """
    if net.has_bias:
        raise SettingError("expected a bias-free network (Section 3.2: p* = 0 at x* = 0), "
                           "got non-zero biases")
    a1 = net.widths[0]
    box = Interval(jnp.full((a1,), -delta_rho), jnp.full((a1,), delta_rho))
    ns = network_sectors(net, box, start="preactivation", radius_rule=profile)
    rho_h, sigma_true = np.asarray(ns.rho, np.float64), np.asarray(ns.sigma, np.float64)
    out = ns.intervals[-1]
    u_bar = np.maximum(np.abs(np.asarray(out.lower)), np.abs(np.asarray(out.upper)))
    reasons: list[str] = []
    info: dict[str, Any] = {"sigma_true_max": float(sigma_true.max()),
                            "rho_min": float(rho_h.min()), "output_bound": u_bar.tolist()}
    weights = tuple(np.asarray(w, np.float64) for w in net.weights)
    if profile == "sound":
        if delta_sigma is not None and np.any(delta_sigma < sigma_true):
            raise UnsoundSettingError(
                f"delta_sigma = {delta_sigma:g} is below the activation's sector bound "
                f"{sigma_true.max():g} on the region (DESIGN.md item 1); expected delta_sigma >= "
                f"{sigma_true.max():g}, or leave delta_sigma unset, or use profile='paper'")
        sigma_h = sigma_true if delta_sigma is None else np.full_like(sigma_true, delta_sigma)
        rho, sigma = rho_h, sigma_h
        if net.u_max is None:
            mode = "none"
        elif saturation == "model":
            mode = "modelled"
            weights = weights + (np.eye(net.m),)
            rho = np.concatenate([rho, np.asarray(ns.output_rho, np.float64)])
            sigma = np.concatenate([sigma, np.asarray(ns.output_sigma, np.float64)])
        else:
            mode = "ignored"
            reasons.append(f"input saturation u_max={net.u_max:g} not modelled: the LMIs assume "
                           f"u = W_(l+1) m_l (saturation='ignore', DESIGN item 5)")
    else:
        ds = 1.0 if delta_sigma is None else delta_sigma
        sigma_h = np.full_like(sigma_true, ds)
        note = (f", below the activation's bound {sigma_true.max():g}"
                if np.any(ds < sigma_true) else "")
        reasons.append(f"paper profile: sigma = delta_sigma = {ds:g} for every neuron, not "
                       f"computed from the activation{note} (DESIGN item 1)")
        reasons.append("paper profile: IBP with the paper's radius rule |W r| for layers >= 2, "
                       "which may not contain the pre-activations")
        swapped = rho_h > sigma_h
        if np.any(swapped):
            reasons.append(f"paper profile: rho > sigma at {int(swapped.sum())} neurons; the "
                           f"paper's (dnnqc) then encodes the sector [sigma, rho]")
        rho, sigma = np.minimum(rho_h, sigma_h), np.maximum(rho_h, sigma_h)  # same M_DNN
        mode = "none" if net.u_max is None else "ignored"
        if net.u_max is not None:
            reasons.append(f"paper profile: input saturation u_max={net.u_max:g} not modelled "
                           f"(DESIGN item 5)")
    if sectors is not None:
        rho_o, sigma_o = (np.broadcast_to(np.asarray(s, np.float64), rho.shape).copy()
                          for s in sectors)
        if not (np.all(rho_o <= rho) and np.all(sigma_o >= sigma)):
            reasons.append("caller-supplied sectors do not contain the computed local sectors")
        rho, sigma = rho_o, sigma_o
        info["sectors"] = "caller"
    u_bound = u_bar if net.u_max is None else np.minimum(u_bar, net.u_max)
    info.update(saturation=mode, u_bound=u_bound.tolist(), a=int(rho.size))
    return NetworkModel(weights, weights[0], rho, sigma, np.full(a1, delta_rho), u_bound, mode,
                        tuple(reasons), info)


@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """What every scheme derives from ``(loop, net)`` before writing its LMIs.

    Attributes:
        model: the :class:`NetworkModel`.
        struct: Theorem 1's sizes for ``loop`` and ``model.weights``.
        weights, rho, sigma: JAX arrays for the LMI functions.
        iqc_info: the IQC blocks' parameters (for ``settings``).
        reasons: the model's and the IQC check's reasons.
    """

    model: NetworkModel
    struct: Theorem1Structure
    weights: tuple
    rho: Any
    sigma: Any
    iqc_info: dict
    reasons: tuple[str, ...]


def setup(loop: Any, net: Any, *, delta_rho: float, delta_sigma: float | None, profile: str,
          saturation: str = "model", sectors: tuple[Any, Any] | None = None) -> Setup:
    """:func:`check_sizes`, :func:`network_model`, the structure and :func:`iqc_check`."""
    check_sizes(loop, net)
    model = network_model(net, delta_rho=delta_rho, delta_sigma=delta_sigma, profile=profile,
                          saturation=saturation, sectors=sectors)
    iqc_info, iqc_reasons = iqc_check(loop)
    return Setup(model, Theorem1Structure.from_loop(loop, model.weights),
                 tuple(jnp.asarray(w) for w in model.weights), jnp.asarray(model.rho),
                 jnp.asarray(model.sigma), iqc_info, model.reasons + iqc_reasons)


def variable_spec(struct: Theorem1Structure, scheme: str) -> VariableSpec:
    """Decision variables with their structure: P, T_i, Xi_i strict PD; gamma, lam >= 0;
    R, N_i free (:func:`~jaxverify.certificates.event_triggered.decision_shapes`)."""
    from jaxverify.certificates.event_triggered import decision_shapes  # (import cycle)

    out = []
    for name, (shape, kind) in decision_shapes(struct, scheme).items():
        if kind == "pd":
            out.append(symmetric(name, shape[0], psd="strict"))
        elif kind == "nonneg":
            out.append(nonneg_vector(name, shape[0]))
        else:
            out.append(full(name, *shape))
    return VariableSpec(tuple(out))


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """An assembled certificate problem, ready for :func:`~jaxverify.certificates.roa.solve_problem`.

    Attributes:
        scheme: ``"time_triggered"``, ``"event_triggered"``, ...
        profile: ``"sound"`` or ``"paper"``.
        spec: the decision variables.
        lmis: every constraint (JAX functions, affine in the variables).
        n: plant state size (``P_1`` is the upper-left ``n x n`` block of ``P``).
        settings: JSON-able settings that rebuild the problem.
        unsound_reasons: why a verified result would not be a proof (empty when sound).
    """

    scheme: str
    profile: str
    spec: VariableSpec
    lmis: tuple[LMI, ...]
    n: int
    settings: Mapping[str, Any]
    unsound_reasons: tuple[str, ...]

    def lmi_names(self) -> list[str]:
        """Names of the constraints, in order."""
        return [lmi.name for lmi in self.lmis]


def base_settings(loop: Any, net: Any, model: NetworkModel, *, scheme: str, profile: str,
                  delta_rho: float, delta_sigma: float | None, objective: str, options: Any,
                  weights_path: Any, iqc_info: Mapping[str, Any]) -> dict:
    """The settings every scheme records (see :class:`Problem`)."""
    return {
        "scheme": scheme, "profile": profile, "n": int(loop.n), "z": int(loop.z),
        "delta_rho": delta_rho, "delta_sigma": delta_sigma,
        "sigma_used_max": float(np.max(model.sigma)), "objective": objective,
        "u_max": net.u_max, "activation": net.activation, "widths": list(net.widths),
        "weights": None if weights_path is None else str(weights_path),
        "phi": loop.plant.nu_bound, "solver": options.solver, "fallback": options.fallback,
        "eps_margin": options.eps, **iqc_info, **model.info,
    }


def check_sizes(loop: Any, net: Any) -> None:
    """The network maps ``x in R^n`` to ``u in R^m`` of the loop."""
    if net.n != loop.n or net.m != loop.plant.m:
        raise ShapeError(f"expected a network R^{loop.n} -> R^{loop.plant.m}, got "
                         f"R^{net.n} -> R^{net.m}")
