"""What every certificate problem shares: the :class:`Problem`, settings checks, the network
model (local sectors, saturation) and the settings every scheme records (DESIGN.md, Math
conventions 1-5).

A certificate is built in two steps: the scheme module (``time_triggered``, ``event_triggered``,
``self_triggered``) assembles a :class:`Problem` (variables, LMIs as JAX functions, settings,
the reasons why the result would not be a proof), and
:func:`jaxverify.certificates.objectives.solve_problem` solves it for an objective and returns a
:class:`~jaxverify.certificates.result.Certificate`. Local validity (region, range and
intersample LMIs, the IQC check) is in :mod:`jaxverify.certificates.validity`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from typing import Any

import jax
import numpy as np

from jaxverify._pytree import array_module, as_array, is_concrete
from jaxverify.bounds import (
    BOUNDS_METHODS,
    Interval,
    NetworkSectors,
    network_sectors,
    network_sectors_jit,
)
from jaxverify.certificates.structure import PROFILES, LoopStructure
from jaxverify.certificates.validity import iqc_check, precision_check
from jaxverify.errors import SettingError, ShapeError, UnsoundSettingError
from jaxverify.network import network_sha256
from jaxverify.sdp.compile import LMI
from jaxverify.sdp.exported import stored_call
from jaxverify.sdp.solve import SolverOptions, require_solvers
from jaxverify.sdp.variables import VariableSpec

OBJECTIVES = ("trace", "logdet")
SATURATION_MODES = ("model", "generalized", "ignore")
"""How the sound profile treats ``net.u_max``: its local sector (one more layer), the
generalized sector condition (:mod:`jaxverify.certificates.saturation`), or not at all (a
reason)."""


def default_options(options: SolverOptions | None) -> SolverOptions:
    """``options``, or ``SolverOptions()`` (the built-in IPM alone, the same for every scheme)
    when None."""
    return SolverOptions() if options is None else options


def check_real(name: str, value: Any, *, lo: float | None = None, hi: float | None = None,
               strict_lo: bool = False) -> float:
    """``float(value)``, finite and in range, else :class:`SettingError` naming ``name``.

    A traced value (under ``jax.grad``: certified training differentiates the LMIs in eps1,
    eps2) is returned as it is, unchecked, as the network model skips its concrete checks: a
    traced problem is never a certificate's."""
    if isinstance(value, jax.core.Tracer):
        return value
    if isinstance(value, (jax.Array, np.ndarray)) and value.shape == () \
            and np.issubdtype(value.dtype, np.floating):
        value = float(value)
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
    return [LMI("xi_ratio", _xi_ratio, False, ">=0", args=c)]


def _xi_ratio(v, c):
    """``Xi_1 - c Xi_2`` (:func:`xi_ratio_lmis`)."""
    return v["Xi1"] - c * v["Xi2"]


def check_radii(value: Any) -> float | np.ndarray:
    """``delta_rho``: one radius for every first-layer neuron (a float > 0), or one per neuron
    (a vector of them, ``p_bar_j``; its length is checked against ``a_1`` by
    :func:`network_model`). Traced values pass unchecked, as in :func:`check_real`."""
    if isinstance(value, jax.core.Tracer):
        return value
    if isinstance(value, (list, tuple)) or (hasattr(value, "shape") and np.ndim(value) == 1):
        try:
            radii = np.asarray(value, np.float64)
        except (TypeError, ValueError):
            raise SettingError(f"expected delta_rho a number or a vector of numbers, got "
                               f"{value!r}") from None
        if radii.ndim != 1 or radii.size < 1 or not np.all(np.isfinite(radii)) \
                or np.any(radii <= 0):
            raise SettingError(f"expected delta_rho a vector of finite radii > 0 (one per "
                               f"first-layer neuron), got {np.asarray(value).tolist()!r}")
        return radii
    return check_real("delta_rho", value, lo=0.0, strict_lo=True)


def check_vartheta(name: str, value: Any) -> int:
    """An integer sampling interval ``>= 1`` (Section 3.1: ``vartheta in N_{>=1}``)."""
    v = check_real(name, value, lo=1.0)
    if v != int(v):
        raise SettingError(f"expected {name} an integer >= 1 (a number of steps), got {value!r}")
    return int(v)


def check_common(*, delta_rho: Any, delta_sigma: Any, profile: str, objective: str,
                 saturation: str, options: Any,
                 scheme: str = "event_triggered") -> tuple[float, float | None]:
    """Checks the settings every scheme has; returns ``(delta_rho, delta_sigma)`` as floats.
    ``saturation="generalized"`` is built for ``scheme="event_triggered"`` only.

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
    if saturation == "generalized" and scheme != "event_triggered":
        raise SettingError(f"expected saturation 'model' or 'ignore' for the {scheme} "
                           f"certificate, got 'generalized' (built for the event-triggered "
                           f"certificate, Theorem 1, only)")
    if saturation == "generalized" and profile != "sound":
        raise SettingError(f"expected saturation='generalized' with profile='sound' (the paper "
                           f"profile ignores the saturation, as the paper's code), got "
                           f"profile={profile!r}")
    dr = check_radii(delta_rho)
    ds = None if delta_sigma is None else check_real("delta_sigma", delta_sigma, lo=0.0,
                                                     strict_lo=True)
    require_solvers(options)
    return dr, ds


@dataclasses.dataclass(frozen=True, eq=False)
class NetworkModel:
    """The network as the LMIs see it: weights, local sectors, region, input bound; NumPy
    float64 arrays, or JAX arrays while the weights or ``delta_rho`` are traced.

    Attributes:
        weights: ``(W_1, ..., W_{l+1})``, plus ``I_m`` when the saturation is modelled as one
            more sector-bounded layer ``m_{l+1} = sat(W_{l+1} m_l)``, ``u = I m_{l+1}``.
        W1: first-layer weights (the region LMIs).
        rho, sigma: local sectors of every modelled neuron (hidden, then saturation).
        p_bar: first-layer pre-activation bounds (``|W_{1,j} x| <= p_bar_j``); JAX only while
            ``delta_rho`` itself is traced.
        u_bound: bound on the applied ``|u_i|`` when the held state is in the region.
        saturation: ``"modelled"``, ``"ignored"`` or ``"none"`` (the network has no u_max).
        reasons: why these choices do not give a proof (empty when sound).
        info: JSON-able facts for ``settings`` (true sigma, the output interval, ...).
    """

    weights: tuple
    W1: Any
    rho: Any
    sigma: Any
    p_bar: Any
    u_bound: Any
    saturation: str
    reasons: tuple[str, ...]
    info: dict


def resolve_bounds(bounds: str | None, profile: str) -> str:
    """The bounds method used: ``bounds``, or by default ``"crown"`` (sound profile: never wider
    than IBP) and ``"ibp"`` (paper profile, as the paper's code).

    Raises:
        SettingError: ``bounds`` unknown, or not ``"ibp"`` with the paper profile.
    """
    if bounds is None:
        return "crown" if profile == "sound" else "ibp"
    if bounds not in BOUNDS_METHODS:
        raise SettingError(f"expected bounds in {BOUNDS_METHODS}, got {bounds!r}")
    if bounds != "ibp" and profile != "sound":
        raise SettingError(f"expected bounds='ibp' with profile={profile!r} (the paper profile "
                           f"reproduces the paper's IBP), got bounds={bounds!r}")
    return bounds


def _facts(x) -> list | None:
    """``x`` as a JSON-able list when concrete, None under a JAX trace."""
    return np.asarray(x, np.float64).tolist() if is_concrete(x) else None


@dataclasses.dataclass(frozen=True)
class _PlainSectors:
    """:func:`~jaxverify.bounds.network_sectors` from the first-layer box, its result as plain
    tuples (``((lower, upper) per layer, rho, sigma, output_rho, output_sigma)``): the outputs
    of a stored export must be (:func:`~jaxverify.sdp.exported.stored_call`)."""

    profile: str
    bounds: str

    def __call__(self, net: Any, box: Interval) -> tuple:
        ns = network_sectors(net, box, start="preactivation", radius_rule=self.profile,
                             bounds=self.bounds)
        return (tuple((b.lower, b.upper) for b in ns.intervals), ns.rho, ns.sigma,
                ns.output_rho, ns.output_sigma)


@functools.lru_cache(maxsize=16)
def _jitted(plain: _PlainSectors):
    return jax.jit(plain)


def network_model(net: Any, *, delta_rho: float, delta_sigma: float | None, profile: str,
                  saturation: str = "model", sectors: tuple[Any, Any] | None = None,
                  bounds: str | None = None) -> NetworkModel:
    """IBP over ``p_1 in [-delta_rho, delta_rho]`` (``p* = 0``), or CROWN over the region
    ``|W_1 x| <= delta_rho`` (``bounds="crown"``, sound profile only), and the local sectors.

    Sound profile: sigma from the activation; a ``delta_sigma`` above it is used (a wider
    sector), one below raises. The saturation, if ``net.u_max`` is set and
    ``saturation="model"``, becomes one more layer with its IBP sector (DESIGN item 5).
    Paper profile: ``sigma = delta_sigma`` (default 1) for every hidden neuron, IBP with the
    paper's radius rule, the saturation ignored; each choice is a reason.

    Under ``jax.grad`` w.r.t. the weights (or ``delta_rho``) everything that depends on them is
    jnp, so the model (and every LMI built from it) is differentiable; the checks and facts that
    need concrete values (``delta_sigma`` against the true sector, the reasons and ``info`` that
    cite numbers) are then skipped, so a traced model is never a certificate's. With concrete
    inputs the one jitted bound computation is followed by NumPy: each eager jnp operation
    would compile a program of its own in a new process (10-15 ms each).

    Args:
        sectors: ``(rho, sigma)`` for every modelled neuron, replacing the computed ones (tests,
            negative controls). Sound iff they contain the computed sectors.

        bounds: ``"ibp"``, ``"crown"`` (:func:`jaxverify.bounds.crown`: never wider than IBP,
            sound profile only) or None: ``"crown"`` for the sound profile, ``"ibp"`` for the
            paper's (:func:`resolve_bounds`).

    Raises:
        SettingError: A network with biases, an unknown ``bounds``, or ``bounds="crown"`` with
            the paper profile. UnsoundSettingError: ``delta_sigma`` too small
            (sound profile). ShapeError: ``sectors`` of the wrong length.
    """
    bounds = resolve_bounds(bounds, profile)
    if net.has_bias:
        raise SettingError("expected a bias-free network (Section 3.2: p* = 0 at x* = 0), "
                           "got non-zero biases")
    a1 = net.widths[0]
    dtype = np.float64  # the LMIs are float64 (callers run this inside jax.enable_x64)
    if np.ndim(delta_rho) == 1 and np.shape(delta_rho) != (a1,):
        raise ShapeError(f"expected delta_rho a number or {a1} radii (one per first-layer "
                         f"neuron), got {np.shape(delta_rho)[0]}")
    xp = array_module(net, delta_rho)
    radii = xp.broadcast_to(xp.asarray(delta_rho, dtype), (a1,))
    box = Interval(-radii, radii)
    if xp is np:  # a stored export where the CLI keeps them (sdp.exported): no trace anew
        plain = _PlainSectors(profile, bounds)
        lowers_uppers, *rest = jax.tree.map(np.asarray, stored_call(_jitted(plain), (net, box),
                                                                    plain))
        ns = NetworkSectors(tuple(Interval(lo, hi) for lo, hi in lowers_uppers), *rest)
    else:
        ns = network_sectors_jit(net, box, start="preactivation", radius_rule=profile,
                                 bounds=bounds)
    rho_h, sigma_true = xp.asarray(ns.rho, dtype), xp.asarray(ns.sigma, dtype)
    out = ns.intervals[-1]
    u_bar = xp.asarray(xp.maximum(xp.abs(out.lower), xp.abs(out.upper)), dtype)
    concrete = xp is np
    reasons: list[str] = []
    info: dict[str, Any] = {
        "sigma_true_max": float(np.max(sigma_true)) if concrete else None,
        "rho_min": float(np.min(rho_h)) if concrete else None, "output_bound": _facts(u_bar)}
    weights = tuple(xp.asarray(w, dtype) for w in net.weights)
    if profile == "sound":
        if delta_sigma is not None and concrete and np.any(delta_sigma < np.asarray(sigma_true)):
            raise UnsoundSettingError(
                f"delta_sigma = {delta_sigma:g} is below the activation's sector bound "
                f"{info['sigma_true_max']:g} on the region (DESIGN.md item 1); expected "
                f"delta_sigma >= {info['sigma_true_max']:g}, or leave delta_sigma unset, or use "
                f"profile='paper'")
        sigma_h = sigma_true if delta_sigma is None else xp.full_like(sigma_true, delta_sigma)
        rho, sigma = rho_h, sigma_h
        if net.u_max is None:
            mode = "none"
        elif saturation in ("model", "generalized"):
            mode = "modelled"
            weights = weights + (xp.eye(net.m, dtype=dtype),)
            # generalized: sat's global sector [0, 1]; (gs1) adds the rest
            out_rho = ns.output_rho if saturation == "model" else xp.zeros(net.m)
            rho = xp.concatenate([rho, xp.asarray(out_rho, dtype)])
            sigma = xp.concatenate([sigma, xp.asarray(ns.output_sigma, dtype)])
        else:
            mode = "ignored"
            reasons.append(f"input saturation u_max={net.u_max:g} not modelled: the LMIs assume "
                           f"u = W_(l+1) m_l (saturation='ignore', DESIGN item 5)")
    else:
        ds = 1.0 if delta_sigma is None else delta_sigma
        sigma_h = xp.full_like(sigma_true, ds)
        note = (f", below the activation's bound {info['sigma_true_max']:g}"
                if concrete and np.any(ds < np.asarray(sigma_true)) else "")
        reasons.append(f"paper profile: sigma = delta_sigma = {ds:g} for every neuron, not "
                       f"computed from the activation{note} (DESIGN item 1)")
        reasons.append("paper profile: IBP with the paper's radius rule |W r| for layers >= 2, "
                       "which may not contain the pre-activations")
        swapped = np.asarray(rho_h > sigma_h) if is_concrete(rho_h) else np.zeros(0, bool)
        if np.any(swapped):
            reasons.append(f"paper profile: rho > sigma at {int(swapped.sum())} neurons; the "
                           f"paper's (dnnqc) then encodes the sector [sigma, rho]")
        rho, sigma = xp.minimum(rho_h, sigma_h), xp.maximum(rho_h, sigma_h)  # same M_DNN
        mode = "none" if net.u_max is None else "ignored"
        if net.u_max is not None:
            reasons.append(f"paper profile: input saturation u_max={net.u_max:g} not modelled "
                           f"(DESIGN item 5)")
    if sectors is not None:
        rho_o, sigma_o = (xp.broadcast_to(xp.asarray(s, dtype), rho.shape) for s in sectors)
        if not (is_concrete(rho) and np.all(np.asarray(rho_o) <= np.asarray(rho))
                and np.all(np.asarray(sigma_o) >= np.asarray(sigma))):
            reasons.append("caller-supplied sectors do not contain the computed local sectors")
        rho, sigma = rho_o, sigma_o
        info["sectors"] = "caller"
    u_bound = u_bar if net.u_max is None else xp.minimum(u_bar, net.u_max)
    info.update(saturation=mode, u_bound=_facts(u_bound), a=int(rho.size), bounds=bounds,
                preactivation_intervals=[[_facts(box.lower), _facts(box.upper)]
                                         for box in ns.intervals],
                rho=_facts(rho), sigma=_facts(sigma))
    p_bar = (radii if isinstance(delta_rho, jax.core.Tracer)  # certified training's gradient
             else np.array(np.broadcast_to(np.asarray(delta_rho, np.float64), (a1,))))
    return NetworkModel(weights, weights[0], rho, sigma, p_bar, u_bound, mode, tuple(reasons),
                        info)


@dataclasses.dataclass(frozen=True, eq=False)
class Setup:
    """What every scheme derives from ``(loop, net)`` before writing its LMIs.

    Attributes:
        model: the :class:`NetworkModel`.
        struct: the scheme's structure of ``loop`` and ``model.weights``.
        weights, rho, sigma: JAX arrays for the LMI functions.
        iqc_info: the IQC blocks' parameters (for ``settings``).
        reasons: the model's and the IQC check's reasons.
    """

    model: NetworkModel
    struct: LoopStructure
    weights: tuple
    rho: Any
    sigma: Any
    iqc_info: dict
    reasons: tuple[str, ...]


def setup(loop: Any, net: Any, structure: type[LoopStructure], *, delta_rho: float,
          delta_sigma: float | None, profile: str, saturation: str = "model",
          sectors: tuple[Any, Any] | None = None, bounds: str | None = None) -> Setup:
    """:func:`check_sizes`, :func:`network_model`, the scheme's ``structure`` (a
    :class:`~jaxverify.certificates.structure.LoopStructure` class), :func:`precision_check`
    and :func:`iqc_check`."""
    check_sizes(loop, net)
    model = network_model(net, delta_rho=delta_rho, delta_sigma=delta_sigma, profile=profile,
                          saturation=saturation, sectors=sectors, bounds=bounds)
    iqc_info, iqc_reasons = iqc_check(loop)
    weights = tuple(as_array(w) for w in model.weights)
    return Setup(model, structure.from_loop(loop, weights), weights, as_array(model.rho),
                 as_array(model.sigma), iqc_info,
                 model.reasons + precision_check(loop) + iqc_reasons)


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """An assembled certificate problem, ready for :func:`~jaxverify.certificates.objectives.solve_problem`.

    Attributes:
        scheme: ``"time_triggered"``, ``"event_triggered"``, ...
        profile: ``"sound"`` or ``"paper"``.
        spec: the decision variables.
        lmis: every constraint (JAX functions, affine in the variables).
        n: plant state size (``P_1`` is the upper-left ``n x n`` block of ``P``).
        settings: JSON-able settings that rebuild the problem.
        unsound_reasons: why a verified result would not be a proof (empty when sound).
        claim: what a verified result claims, in words, with every bound the proof relies on
            (:func:`claim_of`).
    """

    scheme: str
    profile: str
    spec: VariableSpec
    lmis: tuple[LMI, ...]
    n: int
    settings: Mapping[str, Any]
    unsound_reasons: tuple[str, ...]
    claim: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def lmi_names(self) -> list[str]:
        """Names of the constraints, in order."""
        return [lmi.name for lmi in self.lmis]


def base_settings(loop: Any, net: Any, model: NetworkModel, *, scheme: str, profile: str,
                  delta_rho: float, delta_sigma: float | None, objective: str, options: Any,
                  weights_path: Any, iqc_info: Mapping[str, Any]) -> dict:
    """The settings every scheme records (see :class:`Problem`)."""
    return {
        "scheme": scheme, "profile": profile, "n": int(loop.n), "z": int(loop.z),
        "delta_rho": delta_rho.tolist() if isinstance(delta_rho, np.ndarray) else delta_rho,
        "delta_sigma": delta_sigma,
        "sigma_used_max": float(np.max(model.sigma)) if is_concrete(model.sigma) else None,
        "objective": objective,
        "u_max": net.u_max, "activation": net.activation, "widths": list(net.widths),
        "weights": None if weights_path is None else str(weights_path),
        "network_sha256": network_sha256(net),
        "phi": loop.plant.nu_bound,
        "system": None if loop.system is None else loop.system.to_dict(),
        "solver": options.solver, "fallback": options.fallback,
        "eps_margin": options.eps, **iqc_info, **model.info,
    }


def check_sizes(loop: Any, net: Any) -> None:
    """The network maps ``x in R^n`` to ``u in R^m`` of the loop, through a hidden layer."""
    if not net.widths:
        raise ShapeError(f"expected a network with at least one hidden layer (the sector "
                         f"argument of Lemma 1 needs one), got the single layer W1 of shape "
                         f"{tuple(net.weights[0].shape)}")
    if net.n != loop.n or net.m != loop.plant.m:
        raise ShapeError(f"expected a network R^{loop.n} -> R^{loop.plant.m}, got "
                         f"R^{net.n} -> R^{net.m}")


_STATEMENTS = {
    "event_triggered": ("under the dynamic event trigger (ets1) with this certificate's Xi1, Xi2 "
                        "and eps1, eps2, mu, g, for every sequence of check intervals in "
                        "[vartheta_min, vartheta_max]"),
    "self_triggered": ("under the self trigger (sts1) with this certificate's Xi1, Xi2 and eps1, "
                       "eps2, s_max (each inter-transmission interval in [1, s_max])"),
    "time_triggered": "with the state sampled and sent at every step",
}
_SAMPLING_KEYS = {"event_triggered": ("vartheta_min", "vartheta_max", "eps1", "eps2", "mu", "g",
                                      "alpha_update"),
                  "self_triggered": ("s_max", "eps1", "eps2"), "time_triggered": ()}


def claim_of(scheme: str, settings: Mapping[str, Any], reasons: tuple[str, ...]) -> dict:
    """What a verified certificate of ``scheme`` with these settings claims (DESIGN item 14),
    in words, and every bound its proof relies on (from ``settings``, which record them), so
    that a checker can verify the claim from the file alone."""
    initial = {"xi": 0.0, **({"alpha": 0.0} if scheme == "event_triggered" else {})}
    start = "xi(0) = 0, alpha(0) = 0" if scheme == "event_triggered" else "xi(0) = 0"
    statement = (f"Every trajectory of the loop from x(0) = x0 with x0^T P1 x0 <= 1 "
                 f"(P1 = variables.P[:n, :n]) and {start}, {_STATEMENTS[scheme]}, stays in the "
                 f"region the bounds below assume and converges to the origin; V(eta) = "
                 f"eta^T P eta <= 1 at the sampling instants. "
                 + ("The proof is complete (profile " + str(settings.get("profile")) + ")."
                    if not reasons else f"This is NOT a proof: {len(reasons)} unsound choices "
                                        f"(unsound_reasons)."))
    relied = ("phi", "delta_rho", "preactivation_intervals", "rho", "sigma", "output_bound",
              "u_bound", "saturation", "intersample_steps", "omega_bound", "range_bounds", "iqc")
    if settings.get("saturation_mode") == "generalized":  # (gs3) rests on these too
        relied += ("saturation_mode", "saturation_b0", "output_lines")
    return {
        "statement": statement, "set": "x^T P1 x <= 1", "initial_state": initial,
        "sampling": {k: settings.get(k) for k in _SAMPLING_KEYS[scheme]},
        "profile": settings.get("profile"), "sound": not reasons,
        "relies_on": {k: settings.get(k) for k in relied},
    }

