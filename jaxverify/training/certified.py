"""Certified training: alternate one SDP solve and one gradient step on the network weights and
the trigger's ``eps1, eps2`` (issue 12; DESIGN.md, "one JAX definition of each LMI").

Loss at step k::

    L(theta) = w_k * MSE(theta) / MSE_0 + lam * v(theta)      (mse_budget set, the default)
    L(theta) = MSE(theta) + lam * v(theta)                    (mse_budget None)

with ``v`` the certificate term: ``log det P_1`` of the event-triggered certificate (Theorem 1,
sound profile) when one exists at ``theta`` (smaller is a larger ellipse: area
``pi / sqrt(det P_1)``), and ``lam_infeasible * t*`` of phase 1 when none does. With an MSE
budget ``b`` the imitation error is a constraint ``MSE <= B = max(b MSE_0, mse_floor)``
(``MSE_0`` at the start) held by dual ascent on its weight,
``w_{k+1} = max(0, w_k + (MSE_k - B) / MSE_0')`` with ``MSE_0' = B / b``: the certificate grows
along directions that cost little imitation. Adam's momentum carries that weight's pull past the
budget (the MSE falls well below ``B`` for some steps after each time it binds), so
``mse_constraint="projection"`` also holds the budget at every step: each weight step ``dW``
(Adam's, of the same loss) is projected onto the linearised budget, ``dW - c grad MSE`` with the
least ``c >= 0`` such that ``MSE + <grad MSE, dW - c grad MSE> <= B``, then brought back within
``B`` by Newton steps on the MSE where its curvature left it above (``_project_onto_budget``).
The MSE then never exceeds ``B``, ``w`` falls to 0 after the first steps, and the step slides
along the budget once it binds. Near a constrained optimum, though, the loss's gradient is
``g = -c' grad MSE`` for some ``c' >= 0``; Adam's step ``-D^-1 g`` (``D`` its elementwise
``sqrt(v_hat) + eps``) then lies along ``D^-1 grad MSE``, and the Euclidean projection leaves
its part along the budget, which need not lower ``v``: the run drifts along the budget and the
area falls. ``mse_constraint="preconditioned"`` projects in Adam's metric instead,
``dW - c D^-1 grad MSE``: the step is then Adam's step of the Lagrangian ``v + c MSE``, which
vanishes at such a point. The floor matters when the imitation is all but
exact (MSE ~1e-6 on the pendulum's MPC data): one Adam step alone moves the MSE further. The gradient of
``v`` comes from the duals (:mod:`jaxverify.training.sensitivity`). ``log det`` is concave in
``P_1``; as in :mod:`jaxverify.certificates.objectives` each solve minimises the tangent
``trace(W P_1)`` with ``W`` the inverse of the last certified ``P_1`` (majorization-minimization
carried across steps), whose envelope gradient is that of ``log det P_1`` when ``W = P_1^-1``.

An SDP failure (no point from the solve nor from phase 1) is logged, the parameters return to
the last certified ones and the learning rate is halved (``retry_shrink``), at most
``max_retries`` times in a row. With ``patience K`` (opt-in), K steps without a new best
(:func:`score`: the largest ellipse within the MSE budget) backtrack: the parameters and the
tangent's weight return to the best step's, Adam restarts and the learning rate is multiplied by
``retry_shrink``. The best step's solve is then repeated with its own ``P_1`` feasible, so the
run resumes from the best area instead of sliding on from where Adam's momentum took it (at
phi 2 the area peaked and then fell for 60 steps with the MSE pinned at its budget: README,
"Why the projection's area fell"). There is nothing to return to before the first best step,
so no backtrack happens before it. The MSE budget's weight ``w_k`` is not returned: it is the
budget's dual variable, which keeps its ascent across a backtrack. A training-time value is
never a certificate: the caller certifies the final weights from scratch
(:func:`jaxverify.certificates.certify_event_triggered`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxverify.certificates.event_triggered import build_event_triggered
from jaxverify.certificates.objectives import minimise_weighted_trace
from jaxverify.certificates.problem import check_real
from jaxverify.certificates.saturation import B0_START, next_b0
from jaxverify.errors import SettingError, SolverError
from jaxverify.network import Network, network_from_weights
from jaxverify.sdp.solve import SolverOptions
from jaxverify.system_file import load_system
from jaxverify.systems import Loop, pendulum
from jaxverify.training.sensitivity import gradient_function, phase1, sensitivity

TERMS = ("logdet", "trace")
REGION_RADII = ("shared", "per-neuron")
SATURATIONS = ("model", "generalized")
MSE_CONSTRAINTS = ("dual", "projection", "preconditioned")
ADAM_B2, ADAM_EPS = 0.999, 1e-8
"""Adam's second-moment decay and denominator offset (optax's defaults), named because the
``"preconditioned"`` projection uses Adam's metric ``1 / (sqrt(v_hat) + eps)``."""


@dataclasses.dataclass(frozen=True)
class CertificateSettings:
    """The certificate training aims at and the final one is computed with (event-triggered,
    Theorem 1, sound profile; the paper's Section 5 values by default).

    Attributes:
        delta_rho: first-layer pre-activation radius (``p_bar`` of every neuron), or one per
            neuron (a tuple).
        vartheta_min, vartheta_max: range of check intervals.
        eps1, eps2, mu, g: the dynamic trigger's parameters (initial values for eps1, eps2 when
            they are trained).
        xi_ratio: ``Xi_1 >= xi_ratio Xi_2`` (None: free; the trigger then fires at every check).
        phi: the range ``|x_1| <= phi`` of the pendulum's IQC (a system file gives its own).
        system: the plant: ``"pendulum"`` (:func:`~jaxverify.systems.pendulum` at ``phi``),
            a TOML system file or ``module:function`` (:func:`~jaxverify.load_system`).
        with_sector: stack the pointwise sector IQC on the off-by-one IQC.
        bounds: ``"crown"`` (the sound default) or ``"ibp"``: the pre-activation intervals
            behind the local sectors (:func:`~jaxverify.certificates.problem.network_model`).
        saturation: ``"model"`` (the local sector of ``sat``) or ``"generalized"`` (the
            generalized sector condition, :mod:`jaxverify.certificates.saturation`; training
            carries its linearisation point ``b0`` from step to step, as the convex-concave
            procedure's rounds).
        saturation_b0: ``"generalized"``: the first step's linearisation point (None:
            :data:`~jaxverify.certificates.saturation.B0_START`; the delta_rho search sets the
            one of its largest certificate). Never used by the final certificate.
    """

    delta_rho: float | tuple[float, ...] = 0.1
    vartheta_min: int = 1
    vartheta_max: int = 5
    eps1: float = 0.003
    eps2: float = 0.002
    mu: float = 0.05
    g: float = 500.0
    xi_ratio: float | None = 0.1
    phi: float = 0.73
    with_sector: bool = True
    bounds: str = "crown"
    system: str = "pendulum"
    saturation: str = "model"
    saturation_b0: float | tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.saturation not in SATURATIONS:
            raise SettingError(f"expected saturation in {SATURATIONS}, got {self.saturation!r}")

    def loop(self) -> Loop:
        """The system's loop with its sound IQCs (the pendulum's: off-by-one)."""
        if self.system == "pendulum":
            return pendulum(phi=self.phi, profile="sound", with_sector=self.with_sector)
        return load_system(self.system).loop("sound", self.with_sector)

    def build(self, loop: Loop, net: Network, eps1: Any = None, eps2: Any = None,
              delta_rho: Any = None, saturation_b0: Any = None):
        """The sound event-triggered :class:`~jaxverify.certificates.problem.Problem` (traceable
        in the weights of ``net`` and in ``eps1, eps2, delta_rho, saturation_b0``; None: this
        setting's)."""
        return build_event_triggered(
            loop, net, delta_rho=self.delta_rho if delta_rho is None else delta_rho,
            vartheta_min=self.vartheta_min,
            vartheta_max=self.vartheta_max, eps1=self.eps1 if eps1 is None else eps1,
            eps2=self.eps2 if eps2 is None else eps2, mu=self.mu, g=self.g, profile="sound",
            xi_ratio=self.xi_ratio, bounds=self.bounds, saturation=self.saturation,
            saturation_b0=saturation_b0)


@dataclasses.dataclass(frozen=True)
class CertifiedSettings:
    """Settings of :func:`certified_training`.

    Attributes:
        steps: outer steps (one SDP solve each, two when phase 1 is needed).
        lam: weight of the certificate term (``log det P_1`` or ``trace P_1``).
        lam_infeasible: weight of phase 1's ``t*`` when no certificate exists.
        mse_budget: hold ``MSE <= max(mse_budget * MSE_0, mse_floor)`` by dual ascent (module
            docstring); None for the fixed loss ``MSE + lam v``.
        mse_floor: the smallest budget (1e-4: an RMS change of 0.01 in u, 1.4 % of the
            pendulum's u_max).
        mse_constraint: how the budget is held: ``"dual"`` (ascent on the MSE's weight) or
            ``"projection"`` (that, and each step projected onto the budget; module
            docstring) or ``"preconditioned"`` (projected in Adam's metric).
        learning_rate: Adam's step size on the weights.
        settings_learning_rate: Adam's step size on ``log eps`` and ``log delta_rho``.
        term: ``"logdet"`` (the area) or ``"trace"``.
        train_eps: also train eps1, eps2 (as ``log eps``).
        train_delta_rho: also train the region radius delta_rho (as ``log delta_rho``): the
            ellipse's bound ``|W_1j x| <= delta_rho`` against the sectors' looseness.
        region_radii: ``"shared"`` (one delta_rho) or ``"per-neuron"`` (one ``p_bar_j`` per
            first-layer neuron, trained each, from the shared start).
        retry_shrink: learning-rate factor after an SDP failure, and after a backtrack.
        max_retries: consecutive failures before giving up.
        patience: backtrack after this many steps without a new best (:func:`score`; 0: never).
            A backtrack returns the parameters and the tangent's weight to the best step's,
            restarts Adam and multiplies the learning rate by ``retry_shrink`` (module
            docstring); none happens before the first best step.
    """

    steps: int = 40
    lam: float = 0.05
    lam_infeasible: float = 10.0
    mse_budget: float | None = 1.5
    mse_floor: float = 1e-4
    mse_constraint: str = "dual"
    learning_rate: float = 3e-3
    settings_learning_rate: float = 0.03
    term: str = "logdet"
    train_eps: bool = True
    train_delta_rho: bool = True
    region_radii: str = "shared"
    retry_shrink: float = 0.5
    max_retries: int = 4
    patience: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.steps, bool) or not isinstance(self.steps, int) or self.steps < 0:
            raise SettingError(f"expected steps an int >= 0, got {self.steps!r}")
        check_real("lam", self.lam, lo=0.0)
        check_real("lam_infeasible", self.lam_infeasible, lo=0.0)
        if self.mse_budget is not None:
            check_real("mse_budget", self.mse_budget, lo=1.0)
        check_real("mse_floor", self.mse_floor, lo=0.0)
        check_real("learning_rate", self.learning_rate, lo=0.0, strict_lo=True)
        check_real("settings_learning_rate", self.settings_learning_rate, lo=0.0)
        check_real("retry_shrink", self.retry_shrink, lo=0.0, hi=1.0, strict_lo=True)
        if self.mse_constraint not in MSE_CONSTRAINTS:
            raise SettingError(f"expected mse_constraint in {MSE_CONSTRAINTS}, got "
                               f"{self.mse_constraint!r}")
        if self.region_radii not in REGION_RADII:
            raise SettingError(f"expected region_radii in {REGION_RADII}, got "
                               f"{self.region_radii!r}")
        if self.term not in TERMS:
            raise SettingError(f"expected term in {TERMS}, got {self.term!r}")
        if isinstance(self.max_retries, bool) or not isinstance(self.max_retries, int) \
                or self.max_retries < 0:
            raise SettingError(f"expected max_retries an int >= 0, got {self.max_retries!r}")
        if isinstance(self.patience, bool) or not isinstance(self.patience, int) \
                or self.patience < 0:
            raise SettingError(f"expected patience an int >= 0 (0: no backtracking), got "
                               f"{self.patience!r}")


class TrainState(NamedTuple):
    """Everything a resumed run needs (a pytree of arrays and numbers; checkpointed by the CLI).

    Attributes:
        step: outer steps done.
        theta: ``{"weights": [W_1, ...], "log_eps": (2,), "log_delta_rho": () or (a_1,)}``
            (float64), and ``"sat_b0": (m,)`` with ``saturation="generalized"``: the
            linearisation point of (gs3), set after every verified step to the solution's ``b``
            (:func:`~jaxverify.certificates.saturation.next_b0`), never by the gradient.
        opt_state: Adam's state.
        lr_scale: the learning rate's factor (halved after each SDP failure).
        p1_weight: ``W`` of the tangent ``trace(W P_1)`` (the last certified ``P_1^-1``).
        certified: the last parameters with a verified training-time certificate (or the
            start's).
        failures: consecutive SDP failures.
        solves: SDP solves so far.
        mse_weight: ``w_k`` of the MSE budget (1 at the start).
        mse_reference: ``MSE_0`` (NaN before the first step).
        best_score: the best step's :func:`score` (-inf before the first).
        best: the parameters certified at the best step (the start's before it).
        best_p1_weight: the tangent's weight after the best step (its ``P_1^-1``).
        since_best: steps since the best one (or since the last backtrack).
    """

    step: int
    theta: dict
    opt_state: Any
    lr_scale: float
    p1_weight: np.ndarray
    certified: dict
    failures: int
    solves: int
    mse_weight: float = 1.0
    mse_reference: float = math.nan
    best_score: float = -math.inf
    best: dict | None = None
    best_p1_weight: np.ndarray | None = None
    since_best: int = 0


def initial_state(net: Network, cert: CertificateSettings,
                  settings: CertifiedSettings) -> TrainState:
    """The state before the first step, from ``net``'s weights and ``cert``'s eps."""
    with jax.enable_x64(True):
        theta = {"weights": [jnp.asarray(w, jnp.float64) for w in net.weights],
                 "log_eps": jnp.log(jnp.asarray([cert.eps1, cert.eps2], jnp.float64)),
                 "log_delta_rho": jnp.log(_radii(cert.delta_rho, net.widths[0],
                                                 settings.region_radii))}
        if cert.saturation == "generalized":
            start = B0_START if cert.saturation_b0 is None else cert.saturation_b0
            theta["sat_b0"] = jnp.broadcast_to(jnp.asarray(start, jnp.float64), (net.m,))
        opt_state = _adam().init(theta)
    n = net.n
    return TrainState(0, theta, opt_state, 1.0, np.eye(n), theta, 0, 0, 1.0, math.nan,
                      -math.inf, theta, np.eye(n), 0)


def _radii(delta_rho, a1: int, region_radii: str) -> jax.Array:
    """The initial radii: a scalar (shared), or ``a1`` of them (per-neuron, from a shared or a
    per-neuron ``delta_rho``)."""
    radii = jnp.asarray(delta_rho, jnp.float64)
    if region_radii == "shared":
        if radii.ndim:
            raise SettingError(f"expected one delta_rho for region_radii 'shared', got "
                               f"{radii.size}; use region_radii 'per-neuron'")
        return radii
    return jnp.broadcast_to(radii, (a1,))


def trained_settings(theta: dict, cert: CertificateSettings,
                     settings: CertifiedSettings) -> CertificateSettings:
    """``cert`` with the trained eps1, eps2 and delta_rho of ``theta`` (those trained)."""
    out = cert
    if settings.train_eps:
        e = np.exp(np.asarray(theta["log_eps"], np.float64))
        out = dataclasses.replace(out, eps1=float(e[0]), eps2=float(e[1]))
    if settings.train_delta_rho:
        radii = np.exp(np.asarray(theta["log_delta_rho"], np.float64))
        out = dataclasses.replace(out, delta_rho=float(radii) if radii.ndim == 0
                                  else tuple(float(r) for r in radii))
    return out


def network_of(theta: dict, like: Network) -> Network:
    """The :class:`Network` of the parameters, with ``like``'s activation and ``u_max``."""
    return network_from_weights([np.asarray(w, np.float64) for w in theta["weights"]],
                                activation=like.activation, u_max=like.u_max)


def mse_budget(reference: float, settings: CertifiedSettings) -> float | None:
    """The MSE the training holds, ``max(mse_budget * MSE_0, mse_floor)`` (None: no budget)."""
    if settings.mse_budget is None:
        return None
    return max(settings.mse_budget * reference, settings.mse_floor)


def mse_scale(reference: float, settings: CertifiedSettings) -> float:
    """``MSE_0' = budget / mse_budget``, the MSE's unit in the loss."""
    return max(mse_budget(reference, settings) / settings.mse_budget, 1e-12)


def _project_onto_budget(old: dict, new: dict, value: float, grads: list, budget: float,
                         mse_grad: Callable[[dict], tuple], metric: list | None = None,
                         restorations: int = 5, halvings: int = 10) -> tuple[dict, dict]:
    """``new`` with its weight step ``dW = new - old`` held within the MSE budget (``value`` and
    ``grads``: the MSE and its gradient at ``old``; ``mse_grad``: theta -> both), and how.

    1. The step is projected onto the linearised budget: ``dW - c M grad MSE`` with the least
       ``c >= 0`` such that ``value + <grad MSE, dW - c M grad MSE> <= budget``; ``M`` is the
       identity, or ``metric`` (per weight, elementwise: Adam's ``1 / (sqrt(v_hat) + eps)``).
    2. The linearisation misses the MSE's curvature: while the MSE is above the budget, a Newton
       step on ``MSE = (1 - 1e-3) budget`` along the gradient there, at most ``restorations``.
    3. If the MSE is still above the budget and ``old`` was within it, the step is halved
       towards ``old`` (``alpha``), at most ``halvings`` times, and dropped (``alpha = 0``)
       after that.
    """
    def moved(weights):
        return {**new, "weights": weights}

    directions = grads if metric is None else [m * g for m, g in zip(metric, grads)]
    norm2 = sum(float(jnp.vdot(g, d)) for g, d in zip(grads, directions))
    predicted = value + sum(float(jnp.vdot(g, n - o))
                            for g, n, o in zip(grads, new["weights"], old["weights"]))
    shift = max(0.0, (predicted - budget) / norm2) if norm2 > 0.0 else 0.0
    trial = moved([w - shift * d for w, d in zip(new["weights"], directions)])
    # mse_projection: c, in the units of M (with Adam's metric, not those of the Euclidean c)
    how = {"mse_projection": shift, "mse_restorations": 0, "mse_step": 1.0}
    while True:  # at most `restorations` Newton steps; `m` is the MSE at `trial` after it
        m, g = mse_grad(trial)
        m = float(m)
        g2 = sum(float(jnp.vdot(gi, gi)) for gi in g["weights"])
        if m <= budget or g2 == 0.0 or how["mse_restorations"] == restorations:
            break
        step = (m - (1.0 - 1e-3) * budget) / g2
        trial = moved([w - step * gi for w, gi in zip(trial["weights"], g["weights"])])
        how["mse_restorations"] += 1
    if value > budget or m <= budget:
        return trial, how
    for k in range(1, halvings + 1):
        how["mse_step"] = alpha = 0.5 ** k
        shorter = moved([o + alpha * (t - o) for o, t in zip(old["weights"], trial["weights"])])
        if float(mse_grad(shorter)[0]) <= budget:
            return shorter, how
    how["mse_step"] = 0.0
    return moved(list(old["weights"])), how


def score(record: dict, reference: float, settings: CertifiedSettings) -> float:
    """How good a step's record is, larger better (-inf: not a candidate): with an MSE budget,
    ``-log det P_1`` of a certified step within :func:`mse_budget` (``reference``: MSE_0), the
    training-time ellipsoid's size in any dimension (the area's order with two states);
    without one, minus its loss."""
    if record.get("phase") != "objective":
        return -math.inf
    if settings.mse_budget is None:
        return -record["loss"]
    within = record["mse"] <= mse_budget(reference, settings)
    return -record["logdet_P1"] if within else -math.inf


def _adam() -> optax.GradientTransformation:
    return optax.scale_by_adam(b2=ADAM_B2, eps=ADAM_EPS)


def _adam_metric(opt_state) -> list:
    """Per weight matrix, Adam's elementwise step scale ``1 / (sqrt(v_hat) + eps)`` after the
    update that made ``opt_state`` (``v_hat``: the bias-corrected second moment)."""
    correction = 1.0 - ADAM_B2 ** float(opt_state.count)
    return [1.0 / (jnp.sqrt(v / correction) + ADAM_EPS) for v in opt_state.nu["weights"]]


def _area(P1: np.ndarray) -> float:
    det = float(np.linalg.det(P1))
    return math.pi / math.sqrt(det) if det > 0 and P1.shape == (2, 2) else math.nan


def certified_training(
    net: Network, mse: Callable[[list], jax.Array], cert: CertificateSettings,
    settings: CertifiedSettings, *, options: SolverOptions | None = None,
    state: TrainState | None = None,
    on_step: Callable[[TrainState, dict], None] | None = None,
) -> TrainState:
    """Runs ``settings.steps - state.step`` outer steps (module docstring).

    Args:
        net: the start network (activation, ``u_max`` and the initial weights).
        mse: ``weights -> imitation MSE``, differentiable with ``jax.grad`` (float64 inputs).
        cert: the certificate's settings.
        settings: the training's settings.
        options: solver options (default ``SolverOptions()``).
        state: a state to resume from (:func:`initial_state` when None).
        on_step: called after every step with the new state and the step's record (JSON-able:
            mse, term, status, area, eps, times); the CLI logs and checkpoints there.

    Returns:
        The final state; the best weights are the caller's choice (the records).

    Raises:
        SolverError: ``max_retries`` consecutive SDP failures.
    """
    options = SolverOptions() if options is None else options
    loop = cert.loop()
    state = initial_state(net, cert, settings) if state is None else state
    optimizer = _adam()

    def build(theta):
        eps = jnp.exp(theta["log_eps"]) if settings.train_eps else (None, None)
        rho = jnp.exp(theta["log_delta_rho"]) if settings.train_delta_rho else None
        trial = network_from_weights(theta["weights"], activation=net.activation,
                                     u_max=net.u_max)
        return cert.build(loop, trial, eps[0], eps[1], rho, theta.get("sat_b0"))

    grad_objective = gradient_function(build)
    grad_phase1 = gradient_function(build, phase="phase1")
    with jax.enable_x64(True):
        mse_grad = jax.jit(jax.value_and_grad(lambda th: mse(th["weights"])))
        while state.step < settings.steps:
            state, record = _step(state, build, grad_objective, grad_phase1, mse_grad,
                                  optimizer, cert, settings, options)
            if on_step is not None:
                on_step(state, record)
    return state


def _step(state: TrainState, build, grad_objective, grad_phase1, mse_grad, optimizer,
          cert: CertificateSettings, settings: CertifiedSettings,
          options: SolverOptions) -> tuple[TrainState, dict]:
    t0 = time.perf_counter()
    theta = state.theta
    concrete = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), theta)
    problem = build(concrete)
    weight = state.p1_weight / np.trace(state.p1_weight) * problem.n  # trace(W P_1) ~ n
    result = minimise_weighted_trace(problem, options, weight if settings.term == "logdet"
                                     else None)
    solves = state.solves + 1 + len(result.solver.get("backoff", [])[1:])
    record = {"step": state.step + 1, "status": result.status.value}
    t1 = time.perf_counter()
    sens, scale, b0_next = None, settings.lam, None
    if result.verified and result.duals:
        sens = sensitivity(result, grad_objective, concrete, "objective")
        P1 = np.asarray(result.variables["P"], np.float64)[:problem.n, :problem.n]
        record.update(phase="objective", area=_area(P1), trace_P1=float(np.trace(P1)),
                      logdet_P1=float(np.linalg.slogdet(P1)[1]))
        term = record["logdet_P1"] if settings.term == "logdet" else record["trace_P1"]
        # the tangent's value is trace(W P1); its gradient is that of log det P1 at W = P1^-1
        inv = np.linalg.inv(P1)
        next_weight, certified = 0.5 * (inv + inv.T), theta
        if "sat_b0" in theta:  # the next round of the convex-concave procedure
            b0_next = jnp.asarray(next_b0(result.variables, problem.settings,
                                          float(problem.settings["u_max"])))
            record["sat_b0"] = np.asarray(b0_next).tolist()
    else:
        relaxed = phase1(problem, options)
        solves += 1
        if relaxed.verified and relaxed.duals:
            sens = sensitivity(relaxed, grad_phase1, concrete, "phase1")
            term, scale = sens.value, settings.lam_infeasible
            record.update(phase="phase1", t_phase1=sens.value, area=None)
        next_weight, certified = state.p1_weight, state.certified
    t2 = time.perf_counter()  # t1 .. t2: the dual gradient (and phase 1 when needed)
    if sens is None:  # no point at all: back to the last certified parameters, smaller steps
        failures = state.failures + 1
        record.update(phase="failed", area=None, message=result.message, best=False,
                      lr_scale=state.lr_scale * settings.retry_shrink)
        if failures > settings.max_retries:
            raise SolverError(f"the SDP failed {failures} times in a row during certified "
                              f"training (last: {result.message}); the last certified "
                              f"parameters are in the checkpoint")
        new = state._replace(theta=state.certified, lr_scale=state.lr_scale
                             * settings.retry_shrink, failures=failures, solves=solves)
        record.update(step_s=time.perf_counter() - t0)
        return new, record
    mse_value, mse_grads = mse_grad(theta)
    mse_value = float(mse_value)
    reference = mse_value if math.isnan(float(state.mse_reference)) else float(state.mse_reference)
    weight = float(state.mse_weight)
    project = settings.mse_budget is not None and settings.mse_constraint != "dual"
    if settings.mse_budget is None:
        factor, next_mse_weight = 1.0, weight
    else:
        scale_mse = mse_scale(reference, settings)  # MSE_0': the budget is b * MSE_0'
        factor = weight / scale_mse
        next_mse_weight = max(0.0, weight + mse_value / scale_mse - settings.mse_budget)
    grads = jax.tree_util.tree_map(lambda a, b: factor * a + scale * jnp.asarray(b), mse_grads,
                                   sens.grad)
    for key, trained in (("log_eps", settings.train_eps),
                         ("log_delta_rho", settings.train_delta_rho), ("sat_b0", False)):
        if not trained and key in theta:
            grads = {**grads, key: jnp.zeros_like(theta[key])}
    updates, opt_state = optimizer.update(grads, state.opt_state, theta)
    rates = {"weights": [settings.learning_rate] * len(theta["weights"]),
             "log_eps": settings.settings_learning_rate,
             "log_delta_rho": settings.settings_learning_rate,
             **({"sat_b0": 0.0} if "sat_b0" in theta else {})}
    theta = jax.tree_util.tree_map(lambda p, u, r: p - r * state.lr_scale * u, theta, updates,
                                   rates)
    if project:
        metric = _adam_metric(opt_state) if settings.mse_constraint == "preconditioned" \
            else None
        theta, how = _project_onto_budget(state.theta, theta, mse_value, mse_grads["weights"],
                                          mse_budget(reference, settings), mse_grad, metric)
        record.update(how)
    if b0_next is not None:
        theta = {**theta, "sat_b0": b0_next}
    at = trained_settings(state.theta, cert, settings)
    record.update(mse=mse_value, mse_weight=weight, term=float(term),
                  loss=factor * mse_value + scale * term,
                  eps1=at.eps1, eps2=at.eps2, delta_rho=at.delta_rho, exact_duals=sens.exact, dual_residual=sens.dual_residual,
                  solve_s=t1 - t0, sensitivity_s=t2 - t1, step_s=time.perf_counter() - t0,
                  solves=solves, lr_scale=state.lr_scale)
    new = TrainState(state.step + 1, theta, opt_state, state.lr_scale, next_weight, certified,
                     0, solves, next_mse_weight, reference, state.best_score, state.best,
                     state.best_p1_weight, state.since_best + 1)
    value = score(record, reference, settings)
    record["best"] = value > state.best_score
    if record["best"]:
        new = new._replace(best_score=value, best=state.theta, best_p1_weight=next_weight,
                           since_best=0)
    elif settings.patience and new.since_best >= settings.patience \
            and state.best_score > -math.inf:  # nothing to go back to before a best step
        new = _backtrack(new, optimizer, settings)
        record.update(backtrack=True, next_lr_scale=new.lr_scale)
    return new, record


def _backtrack(state: TrainState, optimizer, settings: CertifiedSettings) -> TrainState:
    """``state`` returned to its best step's parameters and tangent weight (where that step's
    ``P_1`` is feasible again, with ``sat_b0`` its linearisation point, so that the next solve
    certifies at least its area, to the solver's accuracy), with Adam
    restarted (its moments carry the push that led away) and the learning rate times
    ``retry_shrink``."""
    return state._replace(theta=state.best, certified=state.best,
                          p1_weight=state.best_p1_weight,
                          opt_state=optimizer.init(state.best),
                          lr_scale=state.lr_scale * settings.retry_shrink, since_best=0)
