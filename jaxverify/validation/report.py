"""Validation of a certified ellipsoid by simulation (DESIGN.md items 8-10).

Theorem 1 claims that every trajectory from ``x0`` in ``E = {x : x^T P1 x <= 1}`` with
``xi(0) = 0`` and ``alpha(0) = 0`` converges, with ``V(eta) = eta^T P eta`` decreasing at the
sampling instants. Its proof rests on premises that hold only locally: ``|x1| <= phi`` (the
plant IQC), ``|W_{1,j} x| <= p_bar_j`` (the local activation sectors), the input inside the
saturation limit when the certificate ignored the saturation, and ``alpha >= 0`` (Remark 1).
This module checks all of them on simulations, separately (the first two live in
:mod:`jaxverify.validation.monte_carlo` and :mod:`jaxverify.validation.empirical_roa`):

* :func:`~jaxverify.validation.monte_carlo.monte_carlo`: many initial states in ``E`` (a fraction exactly on its boundary), every
  ``vartheta`` of the certified range, summary-mode rollouts, chunk by chunk; counts divergence,
  non-convergence within ``steps`` and each premise violation, with the worst examples
  re-simulated in full to find the step;
* :func:`~jaxverify.validation.empirical_roa.empirical_roa`: a grid over a box grown from
  around ``E`` until its boundary no longer converges; the converged set and the valid set
  (converged, every premise kept) give empirical RoA areas and the certificate's conservatism
  ``area(E) / valid area``;
* :func:`~jaxverify.validation.falsify.falsify`: gradient ascent on violation scores from many starts;
* :func:`validate_certificate`: all three for a :class:`~jaxverify.certificates.result.
  Certificate`, with the trigger and bounds built from the certificate;
* :func:`~jaxverify.validation.diagnosis.diagnose_examples`: for a Theorem 1 certificate, the first inequality of its proof
  that fails along each counterexample (:func:`~jaxverify.validation.proof_trace.proof_trace_event_triggered`);
* :func:`figure_data`: its report as the arguments of :func:`jaxverify.plots.plot_validation`.

Runs are counted per ``(vartheta, x0)`` pair; ``states`` counts the initial states that fail
for at least one ``vartheta``. The equilibrium is ``x* = 0`` (bias-free networks).

A Ctrl-C during :func:`validate_certificate` after the first Monte-Carlo chunk raises
:class:`ValidationInterrupted`, which carries the report of what was complete.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from jaxverify.certificates.result import Certificate
from jaxverify.certificates.schemes import need, trigger_from_certificate
from jaxverify.errors import CertificateFormatError
from jaxverify.simulate import CONVERGE_TOL
from jaxverify.validation.diagnosis import diagnose_examples, diagnosis_note, diagnosis_summary
from jaxverify.validation.empirical_roa import ROA_MAX_ROUNDS, EmpiricalRoA, empirical_roa
from jaxverify.validation.falsify import FalsifierReport
from jaxverify.validation.falsify import falsify as run_falsifier
from jaxverify.validation.monte_carlo import (
    MonteCarloInterrupted,
    MonteCarloReport,
    SampleTrajectories,
    monte_carlo,
)

PHASES = ("monte_carlo", "empirical_roa", "falsifier", "diagnosis")
"""The phases of :func:`validate_certificate`, in order (``ValidationReport.interrupted``)."""


@dataclasses.dataclass(frozen=True)
class ValidationReport:
    """Outcome of :func:`validate_certificate`. ``survived`` is False when any run diverged
    or did not converge within ``steps``, left the local-validity region, exceeded the
    unmodelled input limit, had ``alpha < 0``, a grid point inside the ellipsoid did not
    converge, or the falsifier confirmed a violation (``failures`` says which), and when the
    validation was interrupted. Figure data: ``grid_mask``, ``trajectories``.
    ``diagnosis``: :func:`diagnose_examples` when asked for (else None), with
    ``diagnosis_note`` saying why it is empty for a scheme it does not cover.
    ``interrupted``: None, or the phase (:data:`PHASES`) a Ctrl-C stopped; the report then
    holds the phases before it, and with ``"monte_carlo"`` the chunks completed
    (``monte_carlo.samples_completed``)."""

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
    interrupted: str | None = None

    @property
    def survived(self) -> bool:
        return not self.failures and self.interrupted is None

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
            "failures": list(self.failures),
            "interrupted": self.interrupted is not None, "interrupted_phase": self.interrupted,
            "samples": mc.samples, "samples_completed": mc.samples_completed, "steps": mc.steps,
            "runs": mc.runs, "varthetas": None if mc.varthetas is None else list(mc.varthetas),
            "boundary_fraction": self.boundary_fraction, "converge_tol": self.converge_tol,
            "diverge_bound": mc.diverge_bound,
            "converged_fraction": mc.converged_fraction, "diverged": mc.diverged.count,
            "divergence": mc.diverged.to_json_dict(),
            "not_converged": mc.not_converged.count,
            "not_converged_detail": mc.not_converged.to_json_dict(),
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
                         diagnose: bool = False, roa_max_box=None,
                         roa_rounds: int = ROA_MAX_ROUNDS, executor=None) -> ValidationReport:
    """Monte-Carlo, empirical RoA (``grid = 0``: skipped) and falsifier for a certificate;
    with ``diagnose``, also :func:`diagnose_examples` of their counterexamples (``steps``
    steps each; off by default: one NumPy simulation per example).

    The trigger comes from :func:`~jaxverify.certificates.schemes.trigger_from_certificate`, ``P = variables["P"]``,
    ``P1`` its upper-left ``n x n`` block, ``p_bar = settings["delta_rho"]`` (one radius for every
    first-layer neuron, or one each), ``phi = loop.plant.nu_bound``; the input limit ``net.u_max`` is
    checked unless ``settings["saturation"] == "modelled"``. ``xi(0) = 0``, ``alpha(0) = 0``.
    The empirical RoA's valid set checks the same premises (the region at the held states) and
    the applied ``|u| <= settings["u_bound"]`` where recorded; its box grows up to
    ``roa_max_box`` for at most ``roa_rounds`` rounds
    (:func:`~jaxverify.validation.empirical_roa.empirical_roa`'s ``max_box``, ``max_rounds``).
    ``executor``: where the Monte-Carlo chunks, the empirical RoA's chunks and the falsifier's
    vartheta groups run (:mod:`jaxverify.executor`; None: here); the report is the same
    whatever the executor.

    Raises:
        CertificateFormatError: a needed field is missing or does not fit the loop.
        ValidationInterrupted: Ctrl-C after the first Monte-Carlo chunk, with the report of
            what was complete (before it: the plain KeyboardInterrupt).
    """
    t0 = time.perf_counter()
    scheme, trigger, varthetas = trigger_from_certificate(cert, loop)
    P = np.asarray(need(cert.variables, "P", "variables", scheme), np.float64)
    n, z = loop.n, loop.z
    if P.shape != (z, z):
        raise CertificateFormatError(f"expected variables['P'] of shape ({z}, {z}) for this "
                                     f"loop, got {P.shape}")
    if "n" in cert.settings and int(cert.settings["n"]) != n:
        raise CertificateFormatError(f"expected settings['n'] = {n}, got {cert.settings['n']}")
    p_bar = np.asarray(need(cert.settings, "delta_rho", "settings", scheme), np.float64)
    phi = loop.plant.nu_bound
    u_max = None if cert.settings.get("saturation") == "modelled" else net.u_max
    k_mc, k_f = jax.random.split(key)
    P1 = P[:n, :n]
    parts = {"mc": None, "roa": None, "fal": None, "diagnosis": None}
    times = {"monte_carlo_s": 0.0, "empirical_roa_s": 0.0, "falsifier_s": 0.0,
             "diagnosis_s": 0.0}

    def report(interrupted=None):
        mc, roa, fal = parts["mc"], parts["roa"], parts["fal"]
        rep = ValidationReport(scheme, cert.status.value, cert.sound, mc, roa, fal,
                               _failures(mc, roa, fal), {**times,
                                                         "total_s": time.perf_counter() - t0},
                               float(boundary_fraction), float(converge_tol),
                               interrupted=interrupted)
        if parts["diagnosis"] is not None:
            rep = dataclasses.replace(rep, diagnosis=parts["diagnosis"],
                                      diagnosis_note=diagnosis_note(cert))
        return rep

    try:
        parts["mc"] = monte_carlo(
            loop, net, trigger, P1, key=k_mc, samples=samples, steps=steps,
            boundary_fraction=boundary_fraction, varthetas=varthetas, p_bar=p_bar, phi=phi,
            u_max_assumed=u_max, converge_tol=converge_tol, chunk_size=chunk_size,
            progress=progress, n_worst=n_worst, n_trajectories=n_trajectories,
            executor=executor)
    except MonteCarloInterrupted as exc:
        parts["mc"] = exc.report
        times["monte_carlo_s"] = exc.report.seconds
        raise ValidationInterrupted(report("monte_carlo")) from None
    times["monte_carlo_s"] = parts["mc"].seconds
    phase, t_phase = "empirical_roa", time.perf_counter()
    try:
        if grid:
            u_bound = cert.settings.get("u_bound")
            parts["roa"] = empirical_roa(
                loop, net, trigger, P1, grid=grid, steps=steps, varthetas=varthetas,
                converge_tol=converge_tol, chunk_size=chunk_size, progress=progress,
                max_box=roa_max_box, max_rounds=roa_rounds, p_bar=p_bar, phi=phi,
                u_max_assumed=u_max, u_bound=None if u_bound is None else
                np.asarray(u_bound, np.float64), executor=executor)
            times["empirical_roa_s"] = parts["roa"].seconds
        phase, t_phase = "falsifier", time.perf_counter()
        if falsify:
            parts["fal"] = run_falsifier(
                loop, net, trigger, P, P1, key=k_f, starts=falsify_starts,
                iterations=falsify_iterations, learning_rate=learning_rate, p_bar=p_bar,
                phi=phi, steps=min(int(falsify_steps), int(steps)), varthetas=varthetas,
                progress=progress, executor=executor)
            times["falsifier_s"] = time.perf_counter() - t_phase
        phase, t_phase = "diagnosis", time.perf_counter()
        if diagnose:
            parts["diagnosis"] = diagnose_examples(report(), cert, loop, net, steps=int(steps))
            times["diagnosis_s"] = time.perf_counter() - t_phase
    except KeyboardInterrupt:
        raise ValidationInterrupted(report(phase)) from None
    return report()


class ValidationInterrupted(KeyboardInterrupt):
    """Ctrl-C in :func:`validate_certificate` after the first Monte-Carlo chunk: ``report``
    is the :class:`ValidationReport` of what was complete (``interrupted`` names the phase
    stopped; ``survived`` is False)."""

    def __init__(self, report: ValidationReport):
        mc = report.monte_carlo
        super().__init__(f"validation interrupted during {report.interrupted} "
                         f"({mc.samples_completed} of {mc.samples} samples simulated)")
        self.report = report


def _failures(mc: MonteCarloReport, roa: EmpiricalRoA | None,
              fal: FalsifierReport | None) -> tuple:
    """The failed checks of a validation, one line each."""
    failures = [f"{s.count} of {mc.runs} runs: {name}" for name, s in (
        ("diverged", mc.diverged), (f"not converged within {mc.steps} steps", mc.not_converged),
        ("x1_range", mc.x1_range), ("preactivation", mc.preactivation),
        ("input_limit", mc.input_limit), ("alpha_negative", mc.alpha_negative))
        if s.checked and s.count]
    if roa is not None and roa.ellipse_not_converged:
        failures.append(f"{roa.ellipse_not_converged} of {roa.ellipse_points} grid points "
                        f"inside the ellipsoid did not converge")
    if fal is not None:
        failures += [f"falsifier: {name} violated by {fal.best_violation[name]:.3g}"
                     for name in fal.best_violation
                     if any(c.score == name for c in fal.counterexamples)]
    return tuple(failures)


def figure_data(report: ValidationReport, cert: Certificate, net, loop=None) -> dict:
    """Keyword arguments of :func:`jaxverify.plots.plot_validation` (all but ``path``) for a
    report of :func:`validate_certificate` on ``cert`` and ``net``; with ``loop``, the range
    lines are ``|C_Gamma x| = phi`` (``nu_row``) unless ``nu = x1`` (the pendulum's lines).

    ``P1`` is the upper-left ``net.n x net.n`` block of ``variables["P"]`` (as validated); the
    trajectories are the report's sample rollouts (on the boundary of the ellipsoid when the
    boundary samples outnumber them); ``counterexamples`` are the initial states of the
    Monte-Carlo worst examples of every failed check and of the falsifier's confirmed
    counterexamples (distinct rows, ``(k, n)``); the region lines use ``p_bar =
    settings["delta_rho"]`` and need a hidden layer.
    """
    mc, roa, fal = report.monte_carlo, report.empirical_roa, report.falsifier
    n = net.n
    P1 = np.asarray(need(cert.variables, "P", "variables", report.scheme), np.float64)[:n, :n]
    x0s = [w.x0 for s in (mc.diverged, mc.not_converged, mc.x1_range, mc.preactivation,
                          mc.input_limit, mc.alpha_negative) for w in s.worst]
    x0s += [] if fal is None else [c.x0 for c in fal.counterexamples]
    ces = np.unique(np.asarray(x0s, np.float64).reshape(-1, n), axis=0)
    ratio = None if roa is None else roa.certified_to_empirical
    title = (f"{report.scheme}, {cert.profile}: converged fraction {mc.converged_fraction:.4f}, "
             f"certified/valid area {'n/a' if ratio is None else f'{ratio:.3g}'}")
    tr = mc.trajectories
    hidden = len(net.weights) >= 2
    return {"P1": P1, "roa_axes": None if roa is None else roa.axes,
            "roa_mask": None if roa is None else roa.mask,
            "roa_valid_mask": None if roa is None else roa.valid_mask,
            "roa_box": None if roa is None else roa.box,
            "inscribed_P1": None if roa is None or roa.inscribed is None else roa.inscribed.P1,
            "x": None if tr is None else tr.x,
            "transmitted": None if tr is None else tr.transmitted,
            "W1": np.asarray(net.weights[0]) if hidden else None,
            "p_bar": cert.settings.get("delta_rho") if hidden else None,
            "phi": mc.x1_range.bound, "counterexamples": ces, "title": title,
            "nu_row": _nu_row(loop)}


def _nu_row(loop):
    """``C_Gamma`` of a 2-state loop with one ``nu`` other than ``x1``, else None."""
    if loop is None:
        return None
    C = np.asarray(loop.plant.C_Gamma, np.float64)
    if C.shape != (1, 2) or np.array_equal(C, [[1.0, 0.0]]):
        return None
    return C
