"""Trigger co-design: transmissions measured by batched rollouts, certified area from a fresh
certificate, and the Pareto front of the two over an outer sweep of the trigger's settings
(issue 12, item 4).

The transmissions do not reach the certificate's gradient (they count discrete events), so the
trade-off is an outer sweep: for each ``(eps scale, xi_ratio)`` the final weights are certified
from scratch (:func:`certify`, with the final certificate's objective, so that the sweep's point
at the trained settings is the final certificate) and the certificate's own trigger is simulated
from states inside and on the boundary of its ellipse, at every check interval of its range.
Each point keeps its certificate (``ParetoPoint.certificate``), for ``jaxverify validate``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence

import jax
import numpy as np

from jaxverify.certificates.event_triggered import certify_event_triggered
from jaxverify.certificates.result import Certificate
from jaxverify.certificates.saturation import ROUNDS as SAT_ROUNDS
from jaxverify.certificates.schemes import loop_from_settings, trigger_from_certificate
from jaxverify.certificates.search import RoASearch, largest_certified_roa
from jaxverify.errors import SettingError
from jaxverify.executor import LocalExecutor
from jaxverify.network import Network
from jaxverify.sdp.solve import SolverOptions
from jaxverify.simulate import rollout_batch
from jaxverify.training.certified import CertificateSettings
from jaxverify.validation.sampling import chol_factor, unit_ball

TRANSMISSION_STEPS = 2000
"""Steps of each rollout that counts transmissions (the issue's "per 2000 steps")."""


def certify(net: Network, cert: CertificateSettings, *, objective: str = "logdet",
            options: SolverOptions | None = None, weights_path=None,
            saturation_rounds: int = SAT_ROUNDS) -> Certificate:
    """The sound event-triggered certificate of ``net`` from scratch (nothing carried over from
    training): Theorem 1 with ``cert``'s settings, float64-checked as every certificate;
    ``weights_path`` is recorded for ``jaxverify validate`` / ``check``. With the generalized
    saturation, ``saturation_rounds`` is the most linearisation points ``b0`` of (gs3), the
    convex-concave procedure's rounds (with ``"logdet"`` one sequence with log det's steps:
    :func:`~jaxverify.certificates.certify_event_triggered`); they start anew at
    ``B0_START`` (then the other ``B0_STARTS`` while none verifies), never at
    ``cert.saturation_b0`` (training's point is not carried over)."""
    with jax.enable_x64(True):
        return certify_event_triggered(
            cert.loop(), net, delta_rho=cert.delta_rho, vartheta_min=cert.vartheta_min,
            vartheta_max=cert.vartheta_max, eps1=cert.eps1, eps2=cert.eps2, mu=cert.mu,
            g=cert.g, profile="sound", objective=objective, options=options,
            xi_ratio=cert.xi_ratio, bounds=cert.bounds, saturation=cert.saturation,
            weights_path=weights_path, saturation_rounds=saturation_rounds)


def search_delta_rho(net: Network, cert: CertificateSettings, *, lo: float = 0.01,
                     hi: float = 2.0, tol: float = 0.01, max_evals: int = 12,
                     options: SolverOptions | None = None) -> tuple[CertificateSettings,
                                                                    RoASearch]:
    """``cert`` with the delta_rho of the largest trace-objective certificate of ``net`` in
    ``[lo, hi]`` (:func:`~jaxverify.certificates.largest_certified_roa`), and the search; ``cert``
    unchanged when no point verifies. Certified training starts there: the area is mostly set
    by delta_rho against the size of ``W_1`` (DESIGN.md, the paper's example), and a gradient
    step moves ``log delta_rho`` by about the learning rate only."""
    search = largest_certified_roa(
        lambda r: certify(net, dataclasses.replace(cert, delta_rho=r), objective="trace",
                          options=options), lo, hi, tol=tol, max_evals=max_evals)
    if search.best is None:
        return cert, search
    b0 = search.best.settings.get("saturation_b0")  # "generalized": where its rounds ended
    return dataclasses.replace(cert, delta_rho=float(search.best.settings["delta_rho"]),
                               saturation_b0=None if b0 is None else (b0[0] if len(b0) == 1
                                                                      else tuple(b0))), search


def transmissions(cert: Certificate, net: Network, *, key, states: int = 64,
                  boundary_fraction: float = 0.5, steps: int = TRANSMISSION_STEPS) -> dict:
    """Mean transmissions of the certificate's trigger over ``steps`` steps, from ``states``
    initial states in its ellipse (``boundary_fraction`` of them on the boundary), at every check
    interval of its range; also as a fraction of the checks (``ceil(steps / vartheta)`` per run).

    Raises:
        SettingError: ``cert`` is not a verified event-triggered certificate.
    """
    if not cert.verified or cert.scheme != "event_triggered":
        raise SettingError(f"expected a verified event-triggered certificate, got "
                           f"{cert.scheme} {cert.status.value}")
    loop = loop_from_settings(cert.settings)
    _, trigger, varthetas = trigger_from_certificate(cert, loop)
    P1 = np.asarray(cert.variables["P"], np.float64)[:loop.n, :loop.n]
    x0s = unit_ball(key, loop.n, states, boundary_fraction) @ chol_factor(P1).T
    with jax.enable_x64(True):
        out = rollout_batch(loop, net, trigger, x0s, steps, varthetas=varthetas)
    sent = np.asarray(out.transmissions, np.float64)  # (V, N)
    checks = np.array([math.ceil(steps / v) for v in varthetas], np.float64)[:, None]
    return {"mean": float(sent.mean()), "fraction_of_checks": float((sent / checks).mean()),
            "per_vartheta": {int(v): float(m) for v, m in zip(varthetas, sent.mean(axis=1))},
            "converged": float(np.asarray(out.converged).mean()), "steps": int(steps),
            "states": int(states)}


@dataclasses.dataclass(frozen=True)
class ParetoPoint:
    """One trigger setting of the sweep: its settings, area and transmissions (None when the
    certificate failed; then ``status`` says why), and the certificate itself
    (:meth:`~jaxverify.certificates.result.Certificate.to_json_dict`; None if it failed)."""

    eps1: float
    eps2: float
    xi_ratio: float | None
    status: str
    area: float | None
    transmissions: float | None
    fraction_of_checks: float | None
    certificate: dict | None = None


def _member_setting(cert: CertificateSettings, scale: float,
                    ratio: float | None) -> CertificateSettings:
    """A sweep member's settings: ``eps1, eps2`` of ``cert`` times ``scale`` (capped at 1)."""
    return dataclasses.replace(cert, eps1=min(1.0, cert.eps1 * scale),
                               eps2=min(1.0, cert.eps2 * scale), xi_ratio=ratio)


def _sweep_member(net: Network, cert: CertificateSettings, options, states: int, key,
                  objective: str, weights_path, saturation_rounds: int,
                  member: tuple[int, float, float | None]) -> ParetoPoint:
    """Member ``(i, eps scale, xi_ratio)`` of :func:`pareto_sweep`, wherever it runs."""
    i, scale, ratio = member
    setting = _member_setting(cert, scale, ratio)
    c = certify(net, setting, objective=objective, options=options, weights_path=weights_path,
                saturation_rounds=saturation_rounds)
    if not c.verified:
        return ParetoPoint(setting.eps1, setting.eps2, ratio, c.status.value, None, None, None)
    t = transmissions(c, net, key=jax.random.fold_in(key, i), states=states)
    return ParetoPoint(setting.eps1, setting.eps2, ratio, c.status.value, c.ellipsoid.area,
                       t["mean"], t["fraction_of_checks"], c.to_json_dict())


def pareto_sweep(net: Network, cert: CertificateSettings, *, eps_scales: Sequence[float],
                 xi_ratios: Sequence[float | None], key, states: int = 64,
                 objective: str = "logdet", options: SolverOptions | None = None,
                 weights_path=None, saturation_rounds: int = SAT_ROUNDS,
                 progress: Callable[[int, int], None] | None = None,
                 on_point: Callable[[ParetoPoint], None] | None = None,
                 executor=None, kept: Sequence[ParetoPoint] = ()) -> list[ParetoPoint]:
    """Every ``(eps scale, xi_ratio)``: ``eps1, eps2`` of ``cert`` times the scale (capped at
    1), certified from scratch for ``objective`` (that of the final certificate,
    :func:`certify`; ``weights_path`` recorded in each; ``saturation_rounds`` as there) and
    simulated (:func:`transmissions`, member ``i``'s states from ``fold_in(key, i)``).
    ``executor``: where the members run (:mod:`jaxverify.executor`; None: here, one after the
    other); the points come back in the sweep's order, the same whatever the executor;
    ``on_point(point)``, then ``progress(done, total)`` after each (``train`` keeps each point
    as it comes, so that an interrupted sweep keeps the finished ones). ``kept``: points an
    interrupted sweep of the same network and settings finished (``train --resume``); a member
    with their ``eps1, eps2, xi_ratio`` is taken from them, not computed again (nor passed to
    ``on_point``)."""
    members = [(i, s, r) for i, (s, r) in enumerate((s, r) for s in eps_scales
                                                    for r in xi_ratios)]
    have = {(p.eps1, p.eps2, p.xi_ratio): p for p in kept}

    def kept_point(member):
        setting = _member_setting(cert, member[1], member[2])
        return have.get((setting.eps1, setting.eps2, setting.xi_ratio))

    task = functools.partial(_sweep_member, net, cert, options, states, key, objective,
                             weights_path, saturation_rounds)
    found = [kept_point(m) for m in members]
    todo = [m for m, point in zip(members, found) if point is None]
    computed = iter((LocalExecutor() if executor is None else executor).map(task, todo)
                    if todo else ())
    rows = []
    for point in found:
        if point is None:
            point = next(computed)
            if on_point is not None:
                on_point(point)
        rows.append(point)
        if progress is not None:
            progress(len(rows), len(members))
    return rows


def pareto_front(points: Sequence[ParetoPoint]) -> list[ParetoPoint]:
    """The points no other point beats in both area (larger) and transmissions (fewer), by
    increasing transmissions."""
    ok = [p for p in points if p.area is not None]
    front = [p for p in ok if not any(
        (q.area >= p.area and q.transmissions <= p.transmissions)
        and (q.area > p.area or q.transmissions < p.transmissions) for q in ok)]
    return sorted(front, key=lambda p: p.transmissions)
