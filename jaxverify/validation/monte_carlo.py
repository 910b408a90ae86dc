"""Monte-Carlo validation of a certified ellipsoid (:func:`monte_carlo`), re-exported by
:mod:`jaxverify.validation.report`: initial states sampled in ``E = {x : x^T P1 x <= 1}`` (a fraction on
its boundary), summary-mode rollouts for every ``vartheta``, divergence and each premise of the
proof counted separately, the worst examples re-simulated in full to find the step.
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify.errors import SettingError
from jaxverify.simulate import CONVERGE_TOL, rollout, rollout_batch
from jaxverify.triggers import DynamicEventTrigger, Periodic
from jaxverify.validation.sampling import sample_ellipsoid


@dataclasses.dataclass(frozen=True)
class Example:
    """One failing run: initial state, sampling interval, the measured value, first step."""

    x0: np.ndarray
    vartheta: int | None
    value: float
    step: int | None

    def to_json_dict(self) -> dict:
        value = self.value if math.isfinite(self.value) else None
        return {"x0": np.asarray(self.x0).tolist(), "vartheta": self.vartheta, "value": value,
                "non_finite": not math.isfinite(self.value), "step": self.step}


@dataclasses.dataclass(frozen=True)
class ViolationStat:
    """Count of runs failing one check.

    Attributes:
        checked: False when the check did not apply (then ``count`` is None).
        count, fraction: failing runs and their share of all runs.
        states: initial states failing for at least one ``vartheta``.
        measure: what ``Example.value`` is (e.g. ``"max_k |x1(k)| - phi"``).
        bound: the bound checked (None when not one number).
        worst: the worst failing runs, worst first (re-simulated in full for ``step``).
        per_vartheta: ``{vartheta: count}`` when several were run.
        reason: why not checked.
    """

    checked: bool
    count: int | None
    fraction: float | None
    states: int | None
    measure: str
    bound: float | None = None
    worst: tuple = ()
    per_vartheta: dict | None = None
    reason: str = ""

    def to_json_dict(self) -> dict:
        return {"checked": self.checked, "count": self.count, "fraction": self.fraction,
                "states": self.states, "measure": self.measure, "bound": self.bound,
                "worst": [w.to_json_dict() for w in self.worst],
                "per_vartheta": self.per_vartheta, "reason": self.reason}


@dataclasses.dataclass(frozen=True)
class SampleTrajectories:
    """Full rollouts of a few Monte-Carlo runs (for figures and checks; not in JSON).

    ``index[i]`` is the sample's row in ``MonteCarloReport.x0s`` and ``vartheta_index[i]``
    its row in the ``(V, N)`` flags (0 without varthetas).
    """

    index: np.ndarray
    vartheta_index: np.ndarray
    vartheta: np.ndarray | None
    x0: np.ndarray
    x: np.ndarray
    u_raw: np.ndarray
    transmitted: np.ndarray
    alpha: np.ndarray


@dataclasses.dataclass(frozen=True)
class MonteCarloReport:
    """Outcome of :func:`monte_carlo`; ``flags[name]`` is the per-run boolean array (leading
    ``(V, N)`` axes, or ``(N,)``), ``summary`` the rollout's :class:`~jaxverify.simulate.
    Summary` as NumPy."""

    samples: int
    steps: int
    runs: int
    varthetas: tuple | None
    converged_fraction: float
    diverged: ViolationStat
    x1_range: ViolationStat
    preactivation: ViolationStat
    input_limit: ViolationStat
    alpha_negative: ViolationStat
    transmissions_mean: float
    x0s: np.ndarray = dataclasses.field(repr=False)
    flags: dict = dataclasses.field(repr=False)
    summary: object = dataclasses.field(repr=False)
    trajectories: SampleTrajectories | None = dataclasses.field(repr=False)
    seconds: float = 0.0


def _summaries(loop, net, trigger, x0s, steps, varthetas, **kw):
    """Summary-mode rollouts, one :func:`rollout_batch` call per ``vartheta`` (all with the
    same compilation: vartheta is a leaf of the trigger), stacked to leading ``(V, N)`` axes.

    One call per vartheta, not ``rollout_batch(varthetas=...)``: with one vartheta per call
    the network is evaluated only at that vartheta's check instants; with mixed varthetas in
    one batch (vartheta = 1 among them) it is evaluated at every step. Measured 3.7x faster
    (paper network, float32, varthetas 1..5, 2 CPUs).
    """
    x0s = x0s.astype(jnp.result_type(loop.A))
    if varthetas is not None and not isinstance(trigger, (Periodic, DynamicEventTrigger)):
        raise SettingError(f"varthetas applies to Periodic and DynamicEventTrigger, got "
                           f"{type(trigger).__name__}")
    if varthetas is None:
        return jax.device_get(rollout_batch(loop, net, trigger, x0s, steps, summary=True, **kw))
    parts = [jax.device_get(rollout_batch(loop, net, _trig(trigger, v), x0s, steps,
                                          summary=True, **kw)) for v in varthetas]
    return jax.tree.map(lambda *a: np.stack(a), *parts)


def check_alpha0(trigger) -> None:
    """Validation starts at ``alpha(0) = 0``, the case of Theorem 1's claim (DESIGN item 8)."""
    if isinstance(trigger, DynamicEventTrigger):
        a0 = np.asarray(trigger.alpha0)
        if np.any(a0 != 0):
            raise SettingError(f"expected alpha0 = 0 for validation (Theorem 1's claim), got "
                               f"{a0.tolist()}; use dataclasses.replace(trigger, alpha0=0.0)")


def _round_into(x0s, P1, dtype):
    """``x0s`` rounded to the rollout dtype, each pulled inside ``x^T P1 x <= 1`` if rounding
    pushed it out; returned as float64 (exactly the simulated values)."""
    out = np.asarray(x0s.astype(dtype), np.float64)
    level = np.einsum("ki,ij,kj->k", out, P1, out)
    out_ = level > 1.0
    if np.any(out_):
        shrink = (1.0 - 4 * np.finfo(np.dtype(dtype)).eps) / np.sqrt(level[out_])
        out[out_] = np.asarray((out[out_] * shrink[:, None]).astype(dtype), np.float64)
    return out


def _not_checked(measure, reason):
    return ViolationStat(False, None, None, None, measure, reason=reason)


def _nu_coords(loop):
    """``|nu_r| = c_r |x_{i_r}|``: the state coordinate and scale of each uncertainty input."""
    C, D = np.asarray(loop.plant.C_Gamma), np.asarray(loop.plant.D_Gamma)
    rows = [np.flatnonzero(row) for row in C]
    if np.any(D != 0) or any(r.size != 1 for r in rows):
        raise SettingError("the x1_range check needs nu = c * x_i for each row of C_Gamma and "
                           f"D_Gamma = 0; got C_Gamma {C.tolist()}, D_Gamma {D.tolist()}")
    return np.array([r[0] for r in rows]), np.abs(C[np.arange(len(rows)), [r[0] for r in rows]])


def _trig(trigger, vartheta):
    return trigger if vartheta is None else dataclasses.replace(trigger, vartheta=int(vartheta))


def _first_step(name, tr, net, bound):
    """First step of a violation in a full NumPy trajectory, or None."""
    x = np.asarray(tr.x, np.float64)
    if name == "x1_range":
        idx, scale = bound[1], bound[2]
        bad = np.any(np.abs(x[:, idx]) * scale > bound[0], axis=1)
    elif name == "preactivation":
        W1, b1 = np.asarray(net.weights[0]), np.asarray(net.biases[0])
        bad = np.any(np.abs(x @ W1.T + b1) > bound, axis=1)
    elif name == "input_limit":
        bad = np.asarray(tr.transmitted) & np.any(np.abs(np.asarray(tr.u_raw)) > bound, axis=1)
    elif name == "alpha_negative":
        bad = np.asarray(tr.alpha) < 0
    else:
        return None
    hits = np.flatnonzero(bad)
    return int(hits[0]) if hits.size else None


def monte_carlo(loop, net, trigger, P1, *, key, samples: int, steps: int,
                boundary_fraction: float = 0.2, varthetas=None, p_bar=None, phi=None,
                u_max_assumed=None, converge_tol: float = CONVERGE_TOL,
                chunk_size: int | None = None, progress: bool = False, n_worst: int = 3,
                n_trajectories: int = 8) -> MonteCarloReport:
    """Simulate ``samples`` initial states of the ellipsoid ``x^T P1 x <= 1`` (``xi(0) = 0``,
    ``alpha(0) = 0``) for ``steps`` steps and count failures.

    ``x0s`` in the report are the simulated values: rounded to the loop's dtype and, where
    rounding left the ellipsoid (float32 boundary samples), pulled back inside by a few ulps.

    Args:
        loop, net, trigger: the closed loop (:func:`jaxverify.simulate.rollout_batch`).
        P1: ``(n, n)`` the ellipsoid.
        key: PRNG key of the samples (:func:`sample_ellipsoid`).
        boundary_fraction: share of the samples exactly on the boundary.
        varthetas: integer sampling intervals, every one run for every sample (event-triggered:
            the certified range ``vartheta_min .. vartheta_max``); None: the trigger's own.
        p_bar: first-layer bounds (scalar or ``(a_1,)``); None: not checked.
        phi: ``|nu| <= phi`` (the pendulum's ``|x1|``); None: not checked.
        u_max_assumed: the input limit the certificate assumed not to be reached (when it
            ignored the saturation); None: not checked.
        converge_tol: converged means finite and ``||x(steps)|| <= converge_tol``.
        chunk_size, progress: as in :func:`~jaxverify.simulate.rollout_batch`.
        n_worst: worst examples kept per check; n_trajectories: full rollouts kept for figures.
    """
    t0 = time.perf_counter()
    if p_bar is not None and net.has_bias:
        raise SettingError("the preactivation check assumes a bias-free network (p* = 0)")
    check_alpha0(trigger)
    dtype = jnp.result_type(loop.A)
    x0s = _round_into(sample_ellipsoid(key, P1, samples, boundary_fraction),
                      np.asarray(P1, np.float64), dtype)
    vts = None if varthetas is None else tuple(int(v) for v in np.asarray(varthetas))
    summ = _summaries(loop, net, trigger, x0s, steps, vts, chunk_size=chunk_size,
                      progress=progress, converge_tol=converge_tol)

    def grid(a):  # leading (V, N) axes in every case
        a = np.asarray(a)
        return a[None] if vts is None else a

    cache = {}

    def resim(vi, ni):
        if (vi, ni) not in cache:
            trig = _trig(trigger, None if vts is None else vts[vi])
            cache[(vi, ni)] = jax.device_get(rollout(loop, net, trig, x0s[ni].astype(dtype),
                                                     steps))
        return cache[(vi, ni)]

    def _stat(name, measure, flag, value, bound=None, step_bound=None):
        count = int(flag.sum())
        per_v = None if vts is None else {v: int(c) for v, c in zip(vts, flag.sum(axis=1))}
        worst = []
        if count:
            vi, ni = np.nonzero(flag)
            order = np.argsort(-np.where(np.isfinite(value[vi, ni]), value[vi, ni], np.inf),
                               kind="stable")
            for j in order[:n_worst]:
                step = _first_step(name, resim(int(vi[j]), int(ni[j])), net, step_bound)
                worst.append(Example(x0s[ni[j]].copy(), None if vts is None else vts[vi[j]],
                                     float(value[vi[j], ni[j]]), step))
        return ViolationStat(True, count, count / flag.size, int(flag.any(axis=0).sum()),
                             measure, bound, tuple(worst), per_v)

    fin = grid(summ.finite)
    conv = grid(summ.converged)
    norm_f = np.where(fin, np.linalg.norm(grid(summ.x_final).astype(np.float64), axis=-1),
                      np.inf)
    flags = {"diverged": ~conv}
    diverged = _stat("diverged", "||x(steps)||", ~conv, norm_f)

    if phi is None:
        x1 = _not_checked("max_k |nu(k)| - phi", "no phi given")
    else:
        idx, scale = _nu_coords(loop)
        m = np.max(grid(summ.max_abs_x)[..., idx] * scale, axis=-1)
        flags["x1_range"] = m > phi
        x1 = _stat("x1_range", "max_k |nu(k)| - phi", m > phi, m - phi, float(phi),
                   (float(phi), idx, scale))
    if p_bar is None or len(net.weights) < 2:
        pre = _not_checked("max_k max_j |W1_j x(k)| - p_bar_j",
                           "no p_bar given" if p_bar is None else "no hidden layer")
    else:
        a1 = net.weights[0].shape[0]
        pb = np.broadcast_to(np.asarray(p_bar, np.float64), (a1,))
        exc = np.max(grid(summ.max_abs_preact1) - pb, axis=-1)
        flags["preactivation"] = exc > 0
        pre = _stat("preactivation", "max_k max_j |W1_j x(k)| - p_bar_j", exc > 0, exc,
                    float(pb[0]) if np.all(pb == pb[0]) else None, pb)
    if u_max_assumed is None:
        inp = _not_checked("max |u_raw| - u_max", "no unmodelled input limit")
    else:
        exc = np.max(grid(summ.max_abs_u), axis=-1) - u_max_assumed
        flags["input_limit"] = exc > 0
        inp = _stat("input_limit", "max |u_raw| - u_max", exc > 0, exc, float(u_max_assumed),
                    float(u_max_assumed))
    min_a = grid(summ.min_alpha)
    flags["alpha_negative"] = min_a < 0
    alpha = _stat("alpha_negative", "min_k alpha(k)", min_a < 0, -min_a)
    alpha = dataclasses.replace(alpha, worst=tuple(dataclasses.replace(w, value=-w.value)
                                                    for w in alpha.worst))
    flags = {k: (v if vts is not None else v[0]) for k, v in flags.items()}

    trajs = None
    if n_trajectories:
        n_b = round(boundary_fraction * samples)
        pool = np.arange(samples - n_b, samples) if n_b >= n_trajectories else np.arange(samples)
        picks = pool[np.linspace(0, len(pool) - 1, min(n_trajectories, len(pool))).astype(int)]
        vis = np.arange(len(picks)) % (1 if vts is None else len(vts))
        trs = [resim(int(v), int(i)) for v, i in zip(vis, picks)]
        trajs = SampleTrajectories(
            index=picks, vartheta_index=vis,
            vartheta=None if vts is None else np.asarray(vts)[vis], x0=x0s[picks],
            **{f: np.stack([np.asarray(getattr(t, f)) for t in trs])
               for f in ("x", "u_raw", "transmitted", "alpha")})
    return MonteCarloReport(
        samples=int(samples), steps=int(steps), runs=int(conv.size), varthetas=vts,
        converged_fraction=float(conv.mean()), diverged=diverged, x1_range=x1,
        preactivation=pre, input_limit=inp, alpha_negative=alpha,
        transmissions_mean=float(np.mean(summ.transmissions)), x0s=x0s, flags=flags,
        summary=summ, trajectories=trajs, seconds=time.perf_counter() - t0)
