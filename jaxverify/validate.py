"""Validation of a certified ellipsoid by simulation (DESIGN.md items 8-10).

Theorem 1 claims that every trajectory from ``x0`` in ``E = {x : x^T P1 x <= 1}`` with
``xi(0) = 0`` and ``alpha(0) = 0`` converges, with ``V(eta) = eta^T P eta`` decreasing at the
sampling instants. Its proof rests on premises that hold only locally: ``|x1| <= phi`` (the
plant IQC), ``|W_{1,j} x| <= p_bar_j`` (the local activation sectors), the input inside the
saturation limit when the certificate ignored the saturation, and ``alpha >= 0`` (Remark 1).
This module checks all of them on simulations, separately:

* :func:`monte_carlo`: many initial states in ``E`` (a fraction exactly on its boundary), every
  ``vartheta`` of the certified range, summary-mode rollouts; counts divergence and each
  premise violation, with the worst examples re-simulated in full to find the step;
* :func:`empirical_roa`: a grid over a box around ``E``; the converged fraction gives an
  empirical RoA area and the certificate's conservatism ``area(E) / empirical area``;
* :func:`~jaxverify._falsify.falsify`: gradient ascent on violation scores from many starts;
* :func:`validate_certificate`: all three for a :class:`~jaxverify.certificates._result.
  Certificate`, with the trigger and bounds built from the certificate;
* :func:`diagnose_examples`: for a Theorem 1 certificate, the first inequality of its proof
  that fails along each counterexample (:func:`~jaxverify.diagnose.proof_trace_event_triggered`);
* :func:`figure_data`: its report as the arguments of :func:`jaxverify.plots.plot_validation`.

Runs are counted per ``(vartheta, x0)`` pair; ``states`` counts the initial states that fail
for at least one ``vartheta``. The equilibrium is ``x* = 0`` (bias-free networks).
"""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxverify import _falsify as _fz
from jaxverify._falsify import FalsifierReport, chol_factor, falsify, unit_ball
from jaxverify.certificates._result import Certificate, Ellipsoid
from jaxverify._diagnosis_report import (  # noqa: F401  (re-exported)
    DIAGNOSIS_ONLY_THEOREM1, DIAGNOSIS_SCALE_RTOL, MC_KINDS, SCHEMES, DiagnosedExample, _need,
    _scheme_name, diagnose_examples, diagnosis_note, diagnosis_summary,
)
from jaxverify.errors import CertificateFormatError, SettingError, ShapeError
from jaxverify.simulate import CONVERGE_TOL, rollout, rollout_batch
from jaxverify.triggers import DynamicEventTrigger, Periodic, SelfTrigger

__all__ = [
    "DiagnosedExample", "EmpiricalRoA", "Example", "FalsifierReport", "MonteCarloReport",
    "SampleTrajectories", "ValidationReport", "ViolationStat", "diagnose_examples",
    "diagnosis_note", "diagnosis_summary", "empirical_roa", "falsify", "figure_data",
    "monte_carlo", "sample_ellipsoid", "trigger_from_certificate", "validate_certificate",
]

ROA_BOX_SCALE = 1.5  # default grid box: this times the ellipsoid's bounding box


def sample_ellipsoid(key, P1, n_samples: int, boundary_fraction: float = 0.0) -> np.ndarray:
    """``(n_samples, n)`` float64 points of ``{x : x^T P1 x <= 1}``.

    The first ``n_samples - round(boundary_fraction * n_samples)`` are uniform in the
    ellipsoid (``x = L^{-T} y``, ``P1 = L L^T``, ``y`` uniform in the unit ball), the rest lie
    on its boundary, ``x^T P1 x = 1`` up to float64 rounding.
    """
    Ellipsoid(P1)  # checks shape, symmetry and definiteness
    P1 = np.asarray(P1, np.float64)
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) \
            or n_samples < 1:
        raise SettingError(f"expected n_samples an int >= 1, got {n_samples!r}")
    y = unit_ball(key, P1.shape[0], int(n_samples), boundary_fraction)
    x = y @ chol_factor(P1).T
    n_b = round(boundary_fraction * n_samples)
    if n_b:
        edge = x[n_samples - n_b:]
        x[n_samples - n_b:] = edge / np.sqrt(np.einsum("ki,ij,kj->k", edge, P1, edge))[:, None]
    return x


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


@dataclasses.dataclass(frozen=True)
class EmpiricalRoA:
    """Outcome of :func:`empirical_roa`.

    ``mask[i, j, ...]`` is True where the grid point ``(axes[0][i], axes[1][j], ...)``
    converged for every ``vartheta``; ``area`` is ``fraction * box volume`` (``n = 2``: an
    area), ``certified_to_empirical = certified_area / area``; ``ellipse_not_converged``
    counts grid points inside the ellipsoid that did not converge (each contradicts it).
    """

    axes: tuple = dataclasses.field(repr=False)
    box: np.ndarray
    mask: np.ndarray = dataclasses.field(repr=False)
    fraction: float
    area: float
    certified_area: float
    certified_to_empirical: float | None
    ellipse_points: int
    ellipse_not_converged: int
    seconds: float = 0.0

    def to_json_dict(self) -> dict:
        return {"grid": [len(a) for a in self.axes], "box": self.box.tolist(),
                "fraction": self.fraction, "area": self.area,
                "certified_area": self.certified_area,
                "certified_to_empirical": self.certified_to_empirical,
                "ellipse_points": self.ellipse_points,
                "ellipse_not_converged": self.ellipse_not_converged, "seconds": self.seconds}


def empirical_roa(loop, net, trigger, P1, *, grid: int = 201, box=None, steps: int,
                  varthetas=None, converge_tol: float = CONVERGE_TOL,
                  chunk_size: int | None = None, progress: bool = False) -> EmpiricalRoA:
    """Converged fraction on a ``grid^n`` grid over ``box`` (``(n, 2)`` lower/upper bounds;
    default: ``ROA_BOX_SCALE`` times the ellipsoid's bounding box ``|x_i| <= sqrt((P1^-1)_ii)``).

    The empirical RoA is limited to the box and to ``steps``: a slowly converging state counts
    as not converged.
    """
    t0 = time.perf_counter()
    check_alpha0(trigger)
    ell = Ellipsoid(P1)
    n = ell.n
    if box is None:
        half = ROA_BOX_SCALE * np.sqrt(np.diag(np.linalg.inv(ell.P1)))
        box = np.stack([-half, half], axis=1)
    box = np.asarray(box, np.float64)
    if box.shape != (n, 2) or np.any(box[:, 1] <= box[:, 0]):
        raise ShapeError(f"expected box of shape ({n}, 2) with lower < upper, got {box.tolist()}")
    axes = tuple(np.linspace(lo, hi, int(grid)) for lo, hi in box)
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
    vts = None if varthetas is None else tuple(int(v) for v in np.asarray(varthetas))
    summ = _summaries(loop, net, trigger, pts, steps, vts, chunk_size=chunk_size,
                      progress=progress, converge_tol=converge_tol)
    conv = np.asarray(summ.converged)
    conv = conv if varthetas is None else conv.all(axis=0)
    box_vol = float(np.prod(box[:, 1] - box[:, 0]))
    area = float(conv.mean()) * box_vol
    inside = ell.contains(pts)
    return EmpiricalRoA(
        axes=axes, box=box, mask=conv.reshape((int(grid),) * n), fraction=float(conv.mean()),
        area=area, certified_area=ell.volume,
        certified_to_empirical=ell.volume / area if area > 0 else None,
        ellipse_points=int(inside.sum()), ellipse_not_converged=int((inside & ~conv).sum()),
        seconds=time.perf_counter() - t0)


def _integer(value, name):
    v = float(value)
    if not math.isfinite(v) or v != round(v) or v < 1:
        raise CertificateFormatError(f"expected settings[{name!r}] an integer >= 1, got {value!r}")
    return int(v)


def trigger_from_certificate(cert: Certificate, loop):
    """``(scheme, trigger, varthetas)`` of a certificate: ``"etc"`` gives the
    :class:`DynamicEventTrigger` with ``alpha0 = 0`` and every integer vartheta in
    ``[vartheta_min, vartheta_max]``, ``"stc"`` the :class:`SelfTrigger`, ``"periodic"``
    ``Periodic(1)`` (varthetas None for both).

    Raises:
        CertificateFormatError: an unknown scheme, or a needed field missing or malformed.
    """
    name = _scheme_name(cert)
    if name not in SCHEMES:
        raise CertificateFormatError(f"expected a certificate scheme in {sorted(SCHEMES)}, got "
                                     f"{cert.scheme!r}")
    scheme, st, dtype = SCHEMES[name], cert.settings, jnp.result_type(loop.A)
    if scheme == "periodic":
        return scheme, Periodic(1), None
    xi = [np.asarray(_need(cert.variables, v, "variables", scheme), dtype) for v in ("Xi1", "Xi2")]
    keys = ("eps1", "eps2", "mu", "g") if scheme == "etc" else ("eps1", "eps2")
    vals = {k: float(_need(st, k, "settings", scheme)) for k in keys}
    try:
        if scheme == "stc":
            s_max = _integer(_need(st, "s_max", "settings", scheme), "s_max")
            return scheme, SelfTrigger(vals["eps1"], vals["eps2"], s_max, *xi), None
        lo = _integer(_need(st, "vartheta_min", "settings", scheme), "vartheta_min")
        hi = _integer(_need(st, "vartheta_max", "settings", scheme), "vartheta_max")
        if hi < lo:
            raise CertificateFormatError(f"expected vartheta_min <= vartheta_max, got {lo}, {hi}")
        trig = DynamicEventTrigger(lo, vals["eps1"], vals["eps2"], vals["mu"], vals["g"], *xi,
                                   alpha0=0.0, alpha_update=st.get("alpha_update", "reset"))
        return scheme, trig, np.arange(lo, hi + 1)
    except (SettingError, ShapeError) as exc:
        raise CertificateFormatError(f"certificate trigger settings are invalid: {exc}") from exc


@dataclasses.dataclass(frozen=True)
class ValidationReport:
    """Outcome of :func:`validate_certificate`. ``survived`` is False when any run diverged,
    left the local-validity region, exceeded the unmodelled input limit, had ``alpha < 0``,
    a grid point inside the ellipsoid did not converge, or the falsifier confirmed a
    violation; ``failures`` says which. Figure data: ``grid_mask``, ``trajectories``.
    ``diagnosis``: :func:`diagnose_examples` when asked for (else None), with
    ``diagnosis_note`` saying why it is empty for a scheme it does not cover."""

    scheme: str
    certificate_status: str
    certificate_sound: bool
    monte_carlo: MonteCarloReport
    empirical_roa: EmpiricalRoA | None
    falsifier: FalsifierReport | None
    failures: tuple
    timings: dict
    boundary_fraction: float
    converge_tol: float
    diagnosis: tuple | None = None
    diagnosis_note: str = ""

    @property
    def survived(self) -> bool:
        return not self.failures

    @property
    def grid_mask(self):
        return None if self.empirical_roa is None else self.empirical_roa.mask

    @property
    def trajectories(self) -> SampleTrajectories | None:
        return self.monte_carlo.trajectories

    def to_json_dict(self) -> dict:
        mc, roa, fal = self.monte_carlo, self.empirical_roa, self.falsifier
        return {
            "scheme": self.scheme, "certificate_status": self.certificate_status,
            "certificate_sound": self.certificate_sound, "survived": self.survived,
            "failures": list(self.failures), "samples": mc.samples, "steps": mc.steps,
            "runs": mc.runs, "varthetas": None if mc.varthetas is None else list(mc.varthetas),
            "boundary_fraction": self.boundary_fraction, "converge_tol": self.converge_tol,
            "converged_fraction": mc.converged_fraction, "diverged": mc.diverged.count,
            "divergence": mc.diverged.to_json_dict(),
            "premise_violations": {k: getattr(mc, k).to_json_dict()
                                   for k in ("x1_range", "preactivation", "input_limit")},
            "alpha_negative": mc.alpha_negative.count,
            "alpha_negative_detail": mc.alpha_negative.to_json_dict(),
            "transmissions_mean": mc.transmissions_mean,
            "empirical_roa": None if roa is None else roa.to_json_dict(),
            "falsifier": ({"ran": False, "best_violation": None, "counterexamples": []}
                          if fal is None else {"ran": True, **fal.to_json_dict()}),
            "diagnosis": (None if self.diagnosis is None
                          else [d.to_json_dict() for d in self.diagnosis]),
            "diagnosis_summary": (None if self.diagnosis is None
                                  else diagnosis_summary(self.diagnosis)),
            "diagnosis_note": self.diagnosis_note,
            "timings": dict(self.timings),
        }


def validate_certificate(cert: Certificate, loop, net, *, key, samples: int = 10_000,
                         steps: int = 2000, boundary_fraction: float = 0.2, grid: int = 201,
                         falsify: bool = True, falsify_starts: int = 256,
                         falsify_iterations: int = 200, falsify_steps: int = 400,
                         learning_rate: float = 0.05, converge_tol: float = CONVERGE_TOL,
                         chunk_size: int | None = None, n_worst: int = 3,
                         n_trajectories: int = 8, progress: bool = False,
                         diagnose: bool = False) -> ValidationReport:
    """Monte-Carlo, empirical RoA (``grid = 0``: skipped) and falsifier for a certificate;
    with ``diagnose``, also :func:`diagnose_examples` of their counterexamples (``steps``
    steps each; off by default: one NumPy simulation per example).

    The trigger comes from :func:`trigger_from_certificate`, ``P = variables["P"]``,
    ``P1`` its upper-left ``n x n`` block, ``p_bar = settings["delta_rho"]`` for every
    first-layer neuron, ``phi = loop.plant.nu_bound``; the input limit ``net.u_max`` is
    checked unless ``settings["saturation"] == "modelled"``. ``xi(0) = 0``, ``alpha(0) = 0``.

    Raises:
        CertificateFormatError: a needed field is missing or does not fit the loop.
    """
    t0 = time.perf_counter()
    scheme, trigger, varthetas = trigger_from_certificate(cert, loop)
    P = np.asarray(_need(cert.variables, "P", "variables", scheme), np.float64)
    n, z = loop.n, loop.z
    if P.shape != (z, z):
        raise CertificateFormatError(f"expected variables['P'] of shape ({z}, {z}) for this "
                                     f"loop, got {P.shape}")
    if "n" in cert.settings and int(cert.settings["n"]) != n:
        raise CertificateFormatError(f"expected settings['n'] = {n}, got {cert.settings['n']}")
    p_bar = float(_need(cert.settings, "delta_rho", "settings", scheme))
    phi = loop.plant.nu_bound
    u_max = None if cert.settings.get("saturation") == "modelled" else net.u_max
    k_mc, k_f = jax.random.split(key)
    P1 = P[:n, :n]
    mc = monte_carlo(loop, net, trigger, P1, key=k_mc, samples=samples, steps=steps,
                     boundary_fraction=boundary_fraction, varthetas=varthetas, p_bar=p_bar,
                     phi=phi, u_max_assumed=u_max, converge_tol=converge_tol,
                     chunk_size=chunk_size, progress=progress, n_worst=n_worst,
                     n_trajectories=n_trajectories)
    roa = None if not grid else empirical_roa(
        loop, net, trigger, P1, grid=grid, steps=steps, varthetas=varthetas,
        converge_tol=converge_tol, chunk_size=chunk_size, progress=progress)
    t_roa = time.perf_counter()
    fal = None if not falsify else _fz.falsify(
        loop, net, trigger, P, P1, key=k_f, starts=falsify_starts,
        iterations=falsify_iterations, learning_rate=learning_rate, p_bar=p_bar, phi=phi,
        steps=min(int(falsify_steps), int(steps)), varthetas=varthetas, progress=progress)
    failures = [f"{s.count} of {mc.runs} runs: {name}" for name, s in (
        ("diverged", mc.diverged), ("x1_range", mc.x1_range),
        ("preactivation", mc.preactivation), ("input_limit", mc.input_limit),
        ("alpha_negative", mc.alpha_negative)) if s.checked and s.count]
    if roa is not None and roa.ellipse_not_converged:
        failures.append(f"{roa.ellipse_not_converged} of {roa.ellipse_points} grid points "
                        f"inside the ellipsoid did not converge")
    if fal is not None:
        failures += [f"falsifier: {name} violated by {fal.best_violation[name]:.3g}"
                     for name in fal.best_violation
                     if any(c.score == name for c in fal.counterexamples)]
    t_fal = time.perf_counter()
    report = ValidationReport(scheme, cert.status.value, cert.sound, mc, roa, fal,
                              tuple(failures), {}, float(boundary_fraction), float(converge_tol))
    if diagnose:
        report = dataclasses.replace(
            report, diagnosis=diagnose_examples(report, cert, loop, net, steps=int(steps)),
            diagnosis_note=diagnosis_note(cert))
    timings = {"monte_carlo_s": mc.seconds, "empirical_roa_s": 0.0 if roa is None else roa.seconds,
               "falsifier_s": 0.0 if fal is None else t_fal - t_roa,
               "diagnosis_s": time.perf_counter() - t_fal if diagnose else 0.0,
               "total_s": time.perf_counter() - t0}
    return dataclasses.replace(report, timings=timings)


def figure_data(report: ValidationReport, cert: Certificate, net) -> dict:
    """Keyword arguments of :func:`jaxverify.plots.plot_validation` (all but ``path``) for a
    report of :func:`validate_certificate` on ``cert`` and ``net``.

    ``P1`` is the upper-left ``net.n x net.n`` block of ``variables["P"]`` (as validated); the
    trajectories are the report's sample rollouts (on the boundary of the ellipsoid when the
    boundary samples outnumber them); ``counterexamples`` are the initial states of the
    Monte-Carlo worst examples of every failed check and of the falsifier's confirmed
    counterexamples (distinct rows, ``(k, n)``); the region lines use ``p_bar =
    settings["delta_rho"]`` and need a hidden layer.
    """
    mc, roa, fal = report.monte_carlo, report.empirical_roa, report.falsifier
    n = net.n
    P1 = np.asarray(_need(cert.variables, "P", "variables", report.scheme), np.float64)[:n, :n]
    x0s = [w.x0 for s in (mc.diverged, mc.x1_range, mc.preactivation, mc.input_limit,
                          mc.alpha_negative) for w in s.worst]
    x0s += [] if fal is None else [c.x0 for c in fal.counterexamples]
    ces = np.unique(np.asarray(x0s, np.float64).reshape(-1, n), axis=0)
    ratio = None if roa is None else roa.certified_to_empirical
    title = (f"{report.scheme}, {cert.profile}: converged fraction {mc.converged_fraction:.4f}, "
             f"certified/empirical area {'n/a' if ratio is None else f'{ratio:.3g}'}")
    tr = mc.trajectories
    hidden = len(net.weights) >= 2
    return {"P1": P1, "roa_axes": None if roa is None else roa.axes,
            "roa_mask": None if roa is None else roa.mask,
            "x": None if tr is None else tr.x,
            "transmitted": None if tr is None else tr.transmitted,
            "W1": np.asarray(net.weights[0]) if hidden else None,
            "p_bar": cert.settings.get("delta_rho") if hidden else None,
            "phi": mc.x1_range.bound, "counterexamples": ces, "title": title}
