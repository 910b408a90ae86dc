"""Falsification by gradient ascent: search the certified ellipsoid for an initial state whose
exact rollout violates a premise or the Lyapunov decrease of Theorem 1 (DESIGN.md item 10).

Parametrisation. With ``P1 = L L^T`` (Cholesky), every ``theta in R^n`` maps to
``x0 = L^{-T} tanh(|theta|) theta / |theta|``, so ``x0^T P1 x0 = tanh(|theta|)^2 < 1``: every
parameter gives a point strictly inside the ellipsoid, the map is smooth (also at 0), and the
boundary is approached as ``|theta|`` grows. ``xi(0) = 0`` and ``alpha(0) = 0`` as in the
theorem.

Scores (maximised; a positive value is a violation):

* ``x1_range``: ``max_k max_i |nu_i(k)| - phi`` (the plant IQC's range, ``|x1| <= phi``);
* ``preactivation``: ``max_k max_j |W_{1,j} x(k)| - p_bar_j`` (the region of the local sectors);
* ``lyapunov_growth``: ``max V(eta(k)) - V(eta(0))`` over the sampling instants ``k > 0``,
  ``V(eta) = eta^T P eta``; the proof gives ``V + alpha`` decreasing from one sampling
  instant to the next and ``alpha >= 0``, ``alpha(0) = 0``, hence ``V(eta(k)) < V(eta(0))``;
* ``lyapunov_level``: ``max V(eta(k)) - 1`` over the same instants (the sublevel set is left).

Sampling instants: ``k = j vartheta`` for the event-triggered and periodic schemes (the check
instants ``theta_{j,q}``; transmissions happen only there), the transmission instants for the
self-triggered scheme.

Discrete trigger decisions. The rollout is the exact simulation, no smoothing (the batched
function behind :func:`jaxverify.simulate.rollout`, one batch per ``vartheta``, so that the
network runs only at the steps where some trajectory transmits): every trigger decision is a comparison whose boolean result selects
values through ``jnp.where``/``lax.cond``, which carries no gradient with respect to the
condition. The gradient is therefore that of the trajectory with the transmission pattern held
fixed, which is the true derivative wherever the pattern is locally constant (almost every
``x0``); the score jumps across the boundaries where the pattern changes, and the gradient does
not see those jumps. Many starts (spread over the ellipsoid and its boundary, over every
``vartheta`` of the certified range) and Adam's momentum cover them. Non-finite scores (diverged
rollouts) are capped at :data:`SCORE_CAP` and NaN gradients zeroed (``optax.zero_nans``). The
best parameter of every start is kept, and each reported counterexample is simulated again with
a plain :func:`~jaxverify.simulate.rollout` (no ``vmap``, no ``grad``) and scored in NumPy
float64; only a confirmed violation is reported.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify._progress import progress_line
from jaxverify.errors import SettingError, ShapeError
from jaxverify.executor import LocalExecutor
from jaxverify.simulate import CONVERGE_TOL, rollout, rollout_many
from jaxverify.validation.sampling import chol_factor, unit_ball
from jaxverify.triggers import DynamicEventTrigger, Periodic, SelfTrigger

SCORES = ("x1_range", "preactivation", "lyapunov_growth", "lyapunov_level")
SCORE_CAP = 1e6  # scores of diverged (non-finite) rollouts
INIT_RADIUS = 0.999  # starts lie at most this far out in the unit ball before tanh^-1
CONFIRM_TOL = {4: 1e-4, 8: 1e-9}  # by float size: a confirmed violation exceeds this


def scheme_kind(trigger) -> str:
    if isinstance(trigger, SelfTrigger):
        return "stc"
    if isinstance(trigger, (Periodic, DynamicEventTrigger)):
        return "periodic" if isinstance(trigger, Periodic) else "etc"
    raise SettingError(f"expected a Periodic, DynamicEventTrigger or SelfTrigger, got "
                       f"{type(trigger).__name__}")


def instants_mask(kind: str, vartheta, transmitted, xp=jnp):
    """Sampling instants ``k = 1 .. steps`` (``(steps,)`` bool) of one trajectory."""
    steps = transmitted.shape[-1]
    k = xp.arange(1, steps + 1)
    if kind == "stc":
        return xp.concatenate([transmitted[1:], xp.zeros((1,), bool)])
    return k % vartheta == 0


def _scores(traj, vartheta, ctx, kind, names, xp=jnp):
    """Every score in ``names`` of one trajectory (``(len(names),)``); ``xp`` = jnp or np."""
    x, eta, u = traj["x"], traj["eta"], traj["u"]
    out = []
    for name in names:
        if name == "x1_range":
            u_all = xp.concatenate([u, u[-1:]], axis=0)
            nu = x @ ctx["C"].T + u_all @ ctx["D"].T
            s = xp.max(xp.abs(nu)) - ctx["phi"]
        elif name == "preactivation":
            s = xp.max(xp.abs(x @ ctx["W1"].T) - ctx["p_bar"])
        else:
            V = xp.einsum("ki,ij,kj->k", eta, ctx["P"], eta)
            inst = instants_mask(kind, vartheta, traj["transmitted"], xp)
            top = xp.max(xp.where(inst, V[1:], -xp.inf))
            s = top - (V[0] if name == "lyapunov_growth" else 1.0)
        s = xp.where(xp.isnan(s) | (s > SCORE_CAP), SCORE_CAP, s)
        out.append(s)
    return xp.stack(out)


def _theta_to_x0(theta, LinvT):
    r = jnp.sqrt(jnp.sum(theta**2) + 1e-30)
    return LinvT @ (jnp.tanh(r) / r * theta)


def _batch_scores(thetas, vts, which, loop, net, trigger, ctx, LinvT, steps, kind, names):
    """Scores of ``thetas`` ``(Vg, G, n)``: group ``g`` runs with ``vartheta = vts[g]``,
    element ``j`` of a group is scored on ``names[which[j]]``. The groups run one after the
    other (``lax.map``), each as one batched rollout whose network is evaluated only at the
    steps where some trajectory of the group transmits (a shared vartheta: 1/vartheta of the
    steps): 6x to 25x faster than ``vmap`` over mixed varthetas (measured on the paper
    network, 2 CPUs)."""
    def group(args):
        th, vt = args
        x0 = jax.vmap(lambda t: _theta_to_x0(t, LinvT))(th)
        trig = trigger if kind == "stc" else dataclasses.replace(trigger, vartheta=vt)
        tr = rollout_many(loop, net, trig, x0, None, CONVERGE_TOL, steps, False)
        traj = {"x": tr.x, "eta": tr.eta, "u": tr.u, "transmitted": tr.transmitted}
        all_scores = jax.vmap(lambda t: _scores(t, vt, ctx, kind, names))(traj)
        return jnp.take_along_axis(all_scores, which[:, None], axis=1)[:, 0]

    return jax.lax.map(group, (thetas, vts))


def _adam(lr):
    """Adam with NaN gradients zeroed. optax is imported here, not with the package: it is
    0.07-0.09 s of the start of every command, most of which never falsify."""
    import optax

    return optax.chain(optax.zero_nans(), optax.adam(lr))


def _opt_step(thetas, opt_state, best, best_thetas, lr, vts, which, loop, net, trigger, ctx,
              LinvT, steps, kind, names):
    opt = _adam(lr)

    def loss(th):
        s = _batch_scores(th, vts, which, loop, net, trigger, ctx, LinvT, steps, kind, names)
        return -jnp.sum(s), s

    (_, s), grads = jax.value_and_grad(loss, has_aux=True)(thetas)
    better = s > best
    best = jnp.where(better, s, best)
    best_thetas = jnp.where(better[..., None], thetas, best_thetas)
    updates, opt_state = opt.update(grads, opt_state, thetas)
    return thetas + updates, opt_state, best, best_thetas  # optax.apply_updates on one array


_opt_step_jit = jax.jit(_opt_step, static_argnames=("steps", "kind", "names"))


class _SearchSpec(NamedTuple):
    """What the search of every vartheta group needs (sent once per :meth:`map`)."""

    loop: object
    net: object
    trigger: object
    ctx: dict
    LinvT: object
    which: object
    learning_rate: float
    steps: int
    kind: str
    names: tuple
    iterations: int
    dtype: object


def _search_group(spec: _SearchSpec, line, item):
    """Adam from the starts of one vartheta group, ``item = (g, vartheta, thetas (G, n))``:
    the best score of every start and its parameter (NumPy). One task of :func:`falsify`'s
    executor: the groups are searched independently (Adam acts element by element), so the
    result is the same whatever runs it. ``line``: the caller's progress line, or None."""
    g, vt, thetas0 = item
    thetas = jnp.asarray(thetas0, spec.dtype)[None]
    vts = jnp.asarray([vt], jnp.int32)
    opt_state = _adam(spec.learning_rate).init(thetas)
    best = jnp.full(thetas.shape[:2], -jnp.inf, spec.dtype)
    best_thetas = thetas
    lr = jnp.asarray(spec.learning_rate, spec.dtype)
    for it in range(spec.iterations + 1):  # the last pass only scores the final parameters
        thetas_new, opt_state, best, best_thetas = _opt_step_jit(
            thetas, opt_state, best, best_thetas, lr, vts, spec.which, spec.loop, spec.net,
            spec.trigger, spec.ctx, spec.LinvT, steps=spec.steps, kind=spec.kind,
            names=spec.names)
        thetas = thetas_new if it < spec.iterations else thetas
        if line is not None and (it % 10 == 0 or it == spec.iterations):
            line.update(f"vartheta group {g + 1}: iteration {it}/{spec.iterations}")
    return np.asarray(best[0]), np.asarray(best_thetas[0])


@dataclasses.dataclass(frozen=True)
class Counterexample:
    """A confirmed violation: the exact rollout from ``x0`` (inside the ellipsoid) violates
    ``score`` by ``value > 0`` first at step ``step``.

    Attributes:
        score: one of :data:`SCORES`.
        x0: ``(n,)`` initial state; ``level = x0^T P1 x0 <= 1``.
        vartheta: the sampling interval (None for self-triggered).
        value: the score of the exact re-simulation (float64 NumPy evaluation).
        step: the first step where the violation shows.
        level: ``x0^T P1 x0``.
        x: ``(steps + 1, n)`` the re-simulated states; V: ``(steps + 1,)`` ``eta^T P eta``.
    """

    score: str
    x0: np.ndarray
    vartheta: int | None
    value: float
    step: int
    level: float
    x: np.ndarray = dataclasses.field(repr=False)
    V: np.ndarray = dataclasses.field(repr=False)

    def to_json_dict(self) -> dict:
        return {"score": self.score, "x0": self.x0.tolist(), "vartheta": self.vartheta,
                "value": self.value, "step": self.step, "level": self.level}


@dataclasses.dataclass(frozen=True)
class FalsifierReport:
    """Outcome of :func:`falsify`.

    Attributes:
        best_violation: the largest confirmed-by-re-simulation score per score name (negative:
            no violation found).
        best: per score, the re-simulated best start (a :class:`Counterexample` also when
            ``value <= 0``, for plotting).
        counterexamples: confirmed violations (``value > confirm_tol``), at most
            ``max_counterexamples`` per score, worst first.
        violating_starts: per score, how many re-simulated starts confirmed a violation (the
            pool: the best ``resimulate_limit`` flagged starts of every score's search).
        flagged_starts: per score, how many starts the search scored above ``confirm_tol``.
        starts, iterations, steps, varthetas, confirm_tol, seconds: the run's settings.
    """

    best_violation: dict
    best: dict
    counterexamples: tuple
    violating_starts: dict
    flagged_starts: dict
    starts: int
    iterations: int
    steps: int
    varthetas: tuple | None
    confirm_tol: float
    seconds: float

    @property
    def found(self) -> bool:
        return bool(self.counterexamples)

    def to_json_dict(self) -> dict:
        return {
            "best_violation": dict(self.best_violation),
            "counterexamples": [c.to_json_dict() for c in self.counterexamples],
            "violating_starts": dict(self.violating_starts),
            "flagged_starts": dict(self.flagged_starts), "starts": self.starts,
            "iterations": self.iterations, "steps": self.steps,
            "varthetas": None if self.varthetas is None else list(self.varthetas),
            "confirm_tol": self.confirm_tol, "seconds": self.seconds,
        }


def _context(loop, net, P, p_bar, phi, dtype):
    a1 = net.weights[0].shape[0]
    pb = np.zeros(a1) if p_bar is None else np.broadcast_to(np.asarray(p_bar, np.float64), (a1,))
    return {"C": np.asarray(loop.plant.C_Gamma, np.float64),
            "D": np.asarray(loop.plant.D_Gamma, np.float64),
            "phi": np.float64(0.0 if phi is None else phi),
            "W1": np.asarray(net.weights[0], np.float64), "p_bar": pb,
            "P": np.asarray(P, np.float64)}


def resimulate(loop, net, trigger, P1, x0, vartheta, steps, ctx, kind, names):
    """Exact re-simulation of one start, scored in NumPy float64.

    Returns ``(scores, steps_, x0, level, x, V)`` with ``scores[name]`` the value and
    ``steps_[name]`` the first step where the violation shows (the worst step if none), or
    None when ``x0`` does not round into the ellipsoid.
    """
    dtype = jnp.result_type(loop.A)
    x0 = np.asarray(x0, np.float64)
    level = float(x0 @ P1 @ x0)
    if level > 1.0:  # rounding of the tanh map at the boundary
        x0 = x0 / np.sqrt(level) * (1.0 - 8 * np.finfo(np.dtype(dtype)).eps)
    x0 = np.asarray(x0.astype(dtype), np.float64)
    level = float(x0 @ P1 @ x0)
    if level > 1.0:
        return None
    trig = trigger if kind == "stc" else dataclasses.replace(trigger, vartheta=int(vartheta))
    tr = jax.device_get(rollout(loop, net, trig, jnp.asarray(x0, dtype), steps))
    traj = {"x": np.asarray(tr.x, np.float64), "eta": np.asarray(tr.eta, np.float64),
            "u": np.asarray(tr.u, np.float64), "transmitted": np.asarray(tr.transmitted)}
    values = _scores(traj, vartheta, ctx, kind, names, xp=np)
    V = np.einsum("ki,ij,kj->k", traj["eta"], ctx["P"], traj["eta"])
    first = {}
    for name in names:
        if name == "x1_range":
            u_all = np.concatenate([traj["u"], traj["u"][-1:]])
            per_step = np.max(np.abs(traj["x"] @ ctx["C"].T + u_all @ ctx["D"].T), 1) - ctx["phi"]
        elif name == "preactivation":
            per_step = np.max(np.abs(traj["x"] @ ctx["W1"].T) - ctx["p_bar"], axis=1)
        else:
            inst = np.concatenate([[False], instants_mask(kind, vartheta, traj["transmitted"], np)])
            per_step = np.where(inst, V - (V[0] if name == "lyapunov_growth" else 1.0), -np.inf)
        bad = np.flatnonzero(~(per_step <= 0))
        first[name] = int(bad[0]) if bad.size else int(np.argmax(per_step))
    return dict(zip(names, map(float, values))), first, x0, level, traj["x"], V


def falsify(loop, net, trigger, P, P1, *, key, starts: int = 256, iterations: int = 200,
            learning_rate: float = 0.05, p_bar=None, phi=None, steps: int = 400,
            varthetas=None, scores=None, max_counterexamples: int = 5,
            confirm_tol: float | None = None, resimulate_limit: int = 32,
            progress=False, executor=None) -> FalsifierReport:
    """Maximise each violation score by Adam from many starts at once (see the module
    docstring for the parametrisation, the scores and the treatment of trigger decisions).

    Args:
        loop, net, trigger: the closed loop; ``trigger.alpha0`` must be 0 (Theorem 1).
        P: ``(z, z)`` Lyapunov matrix, ``V(eta) = eta^T P eta``; P1: ``(n, n)`` ellipsoid.
        key: PRNG key for the starts.
        starts: starts per score, split evenly over ``varthetas`` (rounded up).
        iterations, learning_rate: Adam's.
        p_bar: ``(a_1,)`` or scalar first-layer bounds (None: no ``preactivation`` score).
        phi: the bound on ``|nu|`` (None: no ``x1_range`` score).
        steps: rollout length of the search.
        varthetas: sampling intervals to search over (event-triggered/periodic; None: the
            trigger's own).
        scores: subset of :data:`SCORES` (default: every applicable one).
        max_counterexamples: confirmed violations kept per score.
        resimulate_limit: flagged starts re-simulated per score (best first).
        confirm_tol: a re-simulated score above it is a violation (default 1e-4 in float32,
            1e-9 in float64 rollouts).
        progress: a progress line on stderr every few iterations.
        executor: where the search of each vartheta group runs (:mod:`jaxverify.executor`;
            None: here, one group after the other); the re-simulations run here. The report
            is the same whatever the executor.
    """
    t0 = time.perf_counter()
    kind = scheme_kind(trigger)
    if kind == "etc" and np.any(np.asarray(trigger.alpha0) != 0):
        raise SettingError(f"expected alpha0 = 0 (Theorem 1's claim), got "
                           f"{np.asarray(trigger.alpha0).tolist()}")
    n = loop.n
    P = np.asarray(P, np.float64)
    if P.shape != (loop.z, loop.z):
        raise ShapeError(f"expected P of shape ({loop.z}, {loop.z}), got {P.shape}")
    P1 = np.asarray(P1, np.float64)
    LinvT = chol_factor(P1)
    if scores is None:
        scores = [s for s in SCORES if not (s == "x1_range" and phi is None)
                  and not (s == "preactivation" and (p_bar is None or len(net.weights) < 2))]
    names = tuple(scores)
    if not names or any(s not in SCORES for s in names):
        raise SettingError(f"expected scores a non-empty subset of {SCORES}, got {scores}")
    if kind == "stc":
        vts_list = None
    else:
        vts_list = tuple(int(v) for v in (np.atleast_1d(np.asarray(trigger.vartheta))
                                           if varthetas is None else np.asarray(varthetas)))
    dtype = jnp.result_type(loop.A)
    tol = CONFIRM_TOL[np.dtype(dtype).itemsize] if confirm_tol is None else float(confirm_tol)
    ctx_np = _context(loop, net, P, p_bar, phi, dtype)
    ctx = {k: jnp.asarray(v, dtype) for k, v in ctx_np.items()}

    S = len(names)
    Vg = 1 if vts_list is None else len(vts_list)
    per = -(-int(starts) // Vg)  # starts per score and vartheta
    G = S * per
    y = unit_ball(key, n, Vg * G, 0.5) * INIT_RADIUS
    r = np.linalg.norm(y, axis=1, keepdims=True)
    thetas = (np.arctanh(r) * y / np.where(r > 0, r, 1.0)).reshape(Vg, G, n).astype(dtype)
    which_np = np.repeat(np.arange(S), per)
    vts = np.ones(1, np.int32) if vts_list is None else np.asarray(vts_list, np.int32)
    LinvT_j = jnp.asarray(LinvT, dtype)
    spec = _SearchSpec(loop, net, trigger, ctx, LinvT_j, jnp.asarray(which_np, jnp.int32),
                       float(learning_rate), int(steps), kind, names, int(iterations), dtype)
    ex = LocalExecutor() if executor is None else executor
    line = progress_line(progress, "falsify")
    here = ex.name == "local"  # a task's own progress line only where it runs here
    task = functools.partial(_search_group, spec, line if here else None)
    groups = [(g, int(vts[g]), thetas[g]) for g in range(Vg)]
    found_best, found_thetas = [], []
    results = ex.map(task, groups, on_start=None if here else (
        lambda g: line.update(f"vartheta group {g + 1}/{Vg} submitted")))
    try:
        for g, (b, th) in enumerate(results):
            found_best.append(b)
            found_thetas.append(th)
            if progress:
                line.update(f"vartheta group {g + 1}/{Vg} done, best " + ", ".join(
                    f"{nm} {float(np.max(np.stack(found_best)[:, which_np == s])):.3g}"
                    for s, nm in enumerate(names)))
    finally:
        results.close()  # stopped early (Ctrl-C): the groups still running elsewhere are cancelled
        line.close()
    best = np.stack(found_best)
    best_thetas = jnp.asarray(np.stack(found_thetas), dtype)

    flat = np.asarray(best).reshape(-1)
    x0s = np.asarray(jax.vmap(lambda th: _theta_to_x0(th, LinvT_j))(
        best_thetas.reshape(-1, n)), np.float64)
    score_of = np.tile(which_np, Vg)
    vt_of = np.repeat(vts, G)
    best = [flat[score_of == s] for s in range(S)]  # per score, over its starts
    elems = [np.flatnonzero(score_of == s) for s in range(S)]
    # Re-simulate the best flagged starts of every search (at least its best start), and score
    # each on every score: a trajectory found by one search may violate another score more.
    pool = []
    for s in range(S):
        order = np.argsort(-np.where(np.isfinite(best[s]), best[s], -np.inf), kind="stable")
        pool += [int(elems[s][i]) for i in ([i for i in order if best[s][i] > tol]
                                            [:resimulate_limit] or order[:1])]
    results = []
    for e in pool:
        vt = None if kind == "stc" else int(vt_of[e])
        res = resimulate(loop, net, trigger, P1, x0s[e], vt, steps, ctx_np, kind, names)
        if res is not None:
            results.append((vt, res))
    flagged = {name: int(np.sum(best[s] > tol)) for s, name in enumerate(names)}
    best_violation, best_ce, found, violating = {}, {}, [], {}
    for name in names:
        ces = sorted((Counterexample(name, x0, vt, values[name], first[name], level, xs, V)
                      for vt, (values, first, x0, level, xs, V) in results),
                     key=lambda c: -c.value)
        best_ce[name] = ces[0] if ces else None
        best_violation[name] = ces[0].value if ces else None
        confirmed = [c for c in ces if c.value > tol]
        violating[name] = len(confirmed)
        found.extend(confirmed[:max_counterexamples])
    return FalsifierReport(
        best_violation=best_violation, best=best_ce, counterexamples=tuple(found),
        violating_starts=violating, flagged_starts=flagged, starts=Vg * per,
        iterations=int(iterations),
        steps=int(steps), varthetas=vts_list, confirm_tol=tol,
        seconds=time.perf_counter() - t0,
    )
