"""The stages of ``jaxverify reproduce`` (the paper's Section 5): what each computes, from
which settings, and what it writes (see :mod:`jaxverify.cli.reproduce`, which runs them).

Every stage is a :class:`Stage`: a name, the JSON-able ``settings`` that decide its result
(a rerun reuses a finished stage whose settings match), the stages it ``needs`` (their
certificates) and a ``run(ctx, settings)`` that returns the stage's JSON-able result. Files
that a stage writes (certificates, figures, validation reports) are listed in the result's
``files``, relative to the output directory.
"""

from __future__ import annotations

import dataclasses
import inspect
import itertools
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

TS = 0.01
"""The pendulum's sampling time (Section 5), for the time axis of the figures."""
ETC_X0 = (0.19, 3.5)
STC_X0S = ((0.19, 3.5), (0.43, 3.0), (-0.33, -3.3))
ETC_VARTHETAS = (4, 3, 2, 1)
"""Cases 1-4 of Figs. 4-5."""
SIM_STEPS = 800
PAPER_ETC_COUNTS = {4: 179, 3: 242, 2: 351, 1: 739}
"""Transmissions of 800 samples the paper prints for vartheta = 4, 3, 2, 1 (Section 5, 1))."""
PAPER_STC_COUNTS = {STC_X0S[0]: 222, STC_X0S[1]: 219, STC_X0S[2]: 218}
"""Triggered times of 800 steps the paper prints for its three initial states (Section 5, 2))."""
GRID_DELTA_RHO = (0.25, 0.35, 0.45)
GRID_DELTA_SIGMA = (0.97, 1.0, 1.03)
VARTHETA_MAX = (1, 2, 3, 4, 5)
PAPER_POINT = {"delta_rho": 0.35, "delta_sigma": 1.0}
"""The paper's point of the vartheta study (Fig. 7), also used for its trigger matrices."""
SOUND_DELTA_RHO = 0.1
"""The sound profile's point: it certifies up to delta_rho of about 0.1 on the paper's network
(README, certify table), nothing at the paper's 0.25-0.45."""
XI_RATIO = 0.1
"""``Xi_1 >= 0.1 Xi_2`` for the sound certificates (DESIGN item 13: without it their trigger
fires at every check); the paper profile gets none, as in the paper."""
SOUND_STC_S_MAX = 3
"""The sound self-triggered certificate's s_bar: the largest with a certificate at delta_rho 0.1
(s_bar 5 and 10 are infeasible; README)."""


@dataclasses.dataclass(frozen=True)
class Config:
    """What ``--quick`` and the knobs change. ``samples``, ``steps``, ``roa_grid``, ``falsify``:
    each validation's Monte-Carlo samples, rollout steps, empirical-RoA grid points per axis
    (0: none) and gradient falsifier. ``delta_rho``, ``delta_sigma``: the RoA grid (both
    profiles); ``varthetas``: the vartheta study's ``vartheta_max`` values."""

    quick: bool
    samples: int
    steps: int
    roa_grid: int
    falsify: bool
    delta_rho: tuple = GRID_DELTA_RHO
    delta_sigma: tuple = GRID_DELTA_SIGMA
    varthetas: tuple = VARTHETA_MAX

    def cuts(self) -> list[str]:
        """What this configuration leaves out of the full run, one line each."""
        full = full_config()
        out = []
        if self.samples != full.samples or self.steps != full.steps:
            out.append(f"validation: {self.samples} samples x {self.steps} steps per "
                       f"certificate (full: {full.samples} x {full.steps})")
        if self.roa_grid != full.roa_grid:
            out.append(f"validation: empirical RoA grid {self.roa_grid or 'none'} (full: "
                       f"{full.roa_grid} x {full.roa_grid})")
        if self.falsify != full.falsify:
            out.append("validation: no gradient falsifier (full: 256 starts x 200 iterations)")
        for name in ("delta_rho", "delta_sigma", "varthetas"):
            if getattr(self, name) != getattr(full, name):
                out.append(f"{name}: {list(getattr(self, name))} (full: {list(getattr(full, name))})")
        return out


def full_config() -> Config:
    return Config(quick=False, samples=1_000_000, steps=2000, roa_grid=101, falsify=True)


def quick_config() -> Config:
    return Config(quick=True, samples=2000, steps=2000, roa_grid=0, falsify=False,
                  varthetas=(1, 3, 5))


class Stage(NamedTuple):
    name: str
    title: str
    kind: str
    """``certificate``, ``simulate``, ``roa`` or ``validate``."""
    settings: dict
    needs: tuple
    run: Callable[[Any, dict], dict]


def _cert_settings(scheme: str, profile: str, **kw) -> dict:
    from jaxverify.certificates.schemes import DEFAULT_EPS

    eps1, eps2 = DEFAULT_EPS[scheme]
    sound = profile == "sound"
    s = {"scheme": scheme, "profile": profile, "with_sector": sound,
         "delta_rho": SOUND_DELTA_RHO if sound else PAPER_POINT["delta_rho"],
         "delta_sigma": None if sound else PAPER_POINT["delta_sigma"],
         "vartheta_min": 1, "vartheta_max": 5, "eps1": eps1, "eps2": eps2, "mu": 0.05,
         "g": 500.0, "s_max": SOUND_STC_S_MAX if sound else 10,
         "xi_ratio": XI_RATIO if sound and scheme != "periodic" else None}
    s.update(kw)
    return s


def certify(ctx, settings: dict):
    """The certificate of ``settings`` (:data:`~jaxverify.certificates.CERTIFY`), checked in
    float64 inside ``certify_*``; the settings its scheme does not take are dropped."""
    from jaxverify.certificates import CERTIFY
    from jaxverify.system_file import load_system

    fn = CERTIFY[settings["scheme"]]
    accepted = set(inspect.signature(fn).parameters)
    kwargs = {k: v for k, v in settings.items() if k in accepted}
    # the pendulum's system file (equal to systems.pendulum() bit for bit), recorded in the file
    loop = load_system("pendulum").loop(settings["profile"], settings["with_sector"])
    return fn(loop, ctx.net, weights_path=ctx.weights_path, **kwargs)


def cert_record(cert, path: str | None = None) -> dict:
    """What the report needs of a certificate: its summary, soundness and reasons."""
    from jaxverify.certificates import certificate_summary

    rec = {**certificate_summary(cert), "profile": cert.profile, "scheme": cert.scheme,
           "unsound_reasons": list(cert.unsound_reasons), "message": cert.message,
           "delta_rho": cert.settings.get("delta_rho"),
           "delta_sigma": cert.settings.get("delta_sigma"), "path": path}
    if cert.verified:
        rec["P1"] = np.asarray(cert.P1).tolist()
        for name in ("Xi1", "Xi2"):
            if name in cert.variables:
                rec[name] = np.asarray(cert.variables[name]).tolist()
    return rec


def _run_certificate(ctx, s: dict) -> dict:
    from jaxverify.cli._output import write_json_atomic

    cert = certify(ctx, s)
    rel = f"certificates/{ctx.current}.json"
    write_json_atomic(ctx.out / rel, cert.to_json_dict(), indent=1)
    ctx.certs[ctx.current] = cert
    return {**cert_record(cert, rel), "files": [rel]}


def _run_simulation(ctx, s: dict) -> dict:
    import jax.numpy as jnp

    from jaxverify.certificates import loop_from_settings, trigger_from_certificate
    from jaxverify.plots import plot_simulation, save_figure
    from jaxverify.simulate import rollout_batch

    cert, net = ctx.certificate(s["certificate"])
    loop = loop_from_settings(cert.settings)
    scheme, trigger, _ = trigger_from_certificate(cert, loop)  # alpha(0) = 0
    x0s = np.asarray(s["x0"], np.float64)
    vts = s["varthetas"]
    traj = rollout_batch(loop, net, trigger, jnp.asarray(x0s), s["steps"],
                         varthetas=None if vts is None else jnp.asarray(vts), summary=False)
    eta, sent = np.asarray(traj.eta), np.asarray(traj.transmitted)
    if vts is None:
        eta, sent = eta[None], sent[None]
    P1 = np.asarray(cert.P1)
    runs, figure_runs = [], []
    for iv, ix in itertools.product(range(eta.shape[0]), range(eta.shape[1])):
        steps_sent = np.flatnonzero(sent[iv, ix]).tolist()
        x0, x_final = x0s[ix], eta[iv, ix, -1, :loop.n]
        label = f"vartheta={vts[iv]}" if vts is not None else f"x0=({x0[0]:g}, {x0[1]:g})"
        with np.errstate(over="ignore", invalid="ignore"):
            converged = bool(np.all(np.isfinite(x_final)) and np.linalg.norm(x_final) <= 1e-3)
        runs.append({"label": label, "vartheta": None if vts is None else vts[iv],
                     "x0": x0.tolist(), "transmissions": len(steps_sent),
                     "steps": s["steps"], "x_final": x_final.tolist(), "converged": converged,
                     "x0_level": float(x0 @ P1 @ x0)})
        figure_runs.append({"label": label, "eta": eta[iv, ix],
                            "transmission_steps": steps_sent})
    rel = f"figures/{ctx.current}.png"
    fig = plot_simulation(figure_runs, Ts=TS)
    fig.suptitle(f"{scheme}, Xi1, Xi2 of the {cert.profile}-profile certificate "
                 f"({'sound' if cert.sound else 'sound=False'})", fontsize=9)
    save_figure(fig, ctx.out / rel)
    return {"scheme": scheme, "profile": cert.profile, "sound": cert.sound, "runs": runs,
            "s_max": cert.settings.get("s_max") if scheme == "stc" else None,
            "Xi1": np.asarray(cert.variables["Xi1"]).tolist(),
            "Xi2": np.asarray(cert.variables["Xi2"]).tolist(), "figure": rel, "files": [rel]}


def _run_roa(ctx, s: dict) -> dict:
    """A set of certificates over ``points`` (the delta_rho x delta_sigma grid, or the
    vartheta study) and their ellipses with the region lines in one figure."""
    from jaxverify.errors import JaxVerifyError
    from jaxverify.plots import plot_roa, save_figure

    rows, certs, points = [], [], []
    for i, point in enumerate(s["points"], start=1):
        ctx.line.update(f"{ctx.current} {i}/{len(s['points'])} {point}")
        try:
            cert = certify(ctx, {**s["base"], **point})
        except JaxVerifyError as exc:  # a setting refused at this point, e.g. sigma < 1
            rows.append({"point": point, "status": "refused",
                         "error": f"{type(exc).__name__}: {exc}"})
            continue
        rows.append({"point": point, **cert_record(cert)})
        if cert.verified:
            certs.append(cert)
            points.append(point)
    certs, labels = _equal_ellipses_once(certs, points)
    rel = f"figures/{ctx.current}.png"
    fig = plot_roa(certs, None, np.asarray(ctx.net.weights[0]), phi=0.73, labels=labels)
    fig.axes[0].set_title(f"{s['title']}\n({s['base']['profile']} profile"
                          f"{'' if s['base']['profile'] == 'sound' else ', sound=False'})",
                          fontsize=9)
    save_figure(fig, ctx.out / rel)
    return {"rows": rows, "figure": rel, "files": [rel]}


ELLIPSE_RTOL = 1e-3
"""Two certified ellipses are drawn as one when their ``P1`` differ by less than this
(relative, Frobenius norm): e.g. the paper profile's delta_sigma leaves the ellipse unchanged."""


def _equal_ellipses_once(certs: list, points: list[dict]) -> tuple[list, list[str]]:
    """The certificates with one per group of equal ellipses (the first of each), and their
    labels: ``k=v`` of every setting, the values of a group joined by ``/``
    (``delta_rho=0.25, delta_sigma=0.97/1/1.03``)."""
    groups: list[tuple[np.ndarray, object, list[dict]]] = []
    for cert, point in zip(certs, points):
        P1 = cert.ellipsoid.P1
        for P, _, members in groups:
            if np.linalg.norm(P1 - P) <= ELLIPSE_RTOL * np.linalg.norm(P):
                members.append(point)
                break
        else:
            groups.append((P1, cert, [point]))
    labels = [", ".join(f"{k}=" + "/".join(dict.fromkeys(f"{m[k]:g}" for m in members))
                        for k in members[0]) for _, _, members in groups]
    return [cert for _, cert, _ in groups], labels


def _run_validation(ctx, s: dict) -> dict:
    import jax

    from jaxverify._progress import ProgressLine
    from jaxverify.certificates import loop_from_settings
    from jaxverify.cli._output import write_json_atomic
    from jaxverify.plots import plot_validation, save_figure
    from jaxverify.validation import ValidationInterrupted, figure_data, validate_certificate

    cert, net = ctx.certificate(s["certificate"])
    loop = loop_from_settings(cert.settings)
    rel_json, rel_png = f"validation/{ctx.current}.json", f"figures/{ctx.current}.png"
    try:
        report = validate_certificate(
            cert, loop, net, key=jax.random.key(s["seed"]), samples=s["samples"],
            steps=s["steps"], grid=s["grid"], falsify=s["falsify"],
            chunk_size=min(s["samples"], 20_000),
            progress=lambda name: ProgressLine(f"{ctx.current} {name}"))
    except ValidationInterrupted as exc:  # Ctrl-C: what was complete, beside the stage
        partial = ctx.out / rel_json.replace(".json", ".interrupted.json")
        write_json_atomic(partial, exc.report.to_json_dict())
        raise
    doc = report.to_json_dict()
    write_json_atomic(ctx.out / rel_json, doc)
    save_figure(plot_validation(**figure_data(report, cert, net)), ctx.out / rel_png)
    keep = ("survived", "failures", "samples", "steps", "runs", "varthetas", "converged_fraction",
            "diverged", "not_converged", "alpha_negative", "transmissions_mean", "timings",
            "certificate_sound")
    premises = {k: v["count"] for k, v in doc["premise_violations"].items()}
    return {**{k: doc[k] for k in keep}, "premise_violations": premises,
            "first_failure": doc["failures"][0] if doc["failures"] else None,
            "profile": cert.profile, "scheme": cert.scheme,
            "empirical_roa": None if doc["empirical_roa"] is None else {
                k: doc["empirical_roa"].get(k) for k in ("valid_area", "certified_to_empirical")},
            "falsifier_ran": doc["falsifier"]["ran"], "report": rel_json, "figure": rel_png,
            "files": [rel_json, rel_png]}


def build_stages(config: Config) -> list[Stage]:
    """Every stage of the run, in order (a stage comes after those it needs)."""
    certs = {"etc_paper": _cert_settings("etc", "paper"),
             "etc_sound": _cert_settings("etc", "sound"),
             "stc_paper": _cert_settings("stc", "paper"),
             "stc_sound": _cert_settings("stc", "sound"),
             "periodic_sound": _cert_settings("periodic", "sound")}
    stages = [Stage(f"cert_{k}", f"certificate {k.replace('_', ', ')}", "certificate", s, (),
                    _run_certificate) for k, s in certs.items()]
    for scheme, profile in itertools.product(("etc", "stc"), ("paper", "sound")):
        etc = scheme == "etc"
        sim = {"certificate": f"cert_{scheme}_{profile}", "steps": SIM_STEPS,
               "x0": [list(ETC_X0)] if etc else [list(x) for x in STC_X0S],
               "varthetas": list(ETC_VARTHETAS) if etc else None}
        stages.append(Stage(f"simulate_{scheme}_{profile}",
                            f"{scheme} simulation, {profile}-profile Xi", "simulate", sim,
                            (sim["certificate"],), _run_simulation))
    for profile in ("paper", "sound"):
        base = {k: v for k, v in certs[f"etc_{profile}"].items()
                if k not in ("delta_rho", "delta_sigma")}
        grid = [{"delta_rho": r, "delta_sigma": g}
                for r, g in itertools.product(config.delta_rho, config.delta_sigma)]
        if profile == "sound":  # the paper's points are infeasible there: add its own
            grid.append({"delta_rho": SOUND_DELTA_RHO, "delta_sigma": 1.0})
        stages.append(Stage(f"grid_etc_{profile}", f"RoA grid, {profile} profile", "roa",
                            {"base": base, "points": grid,
                             "title": "RoA ellipses over delta_rho x delta_sigma (Fig. 6)"},
                            (), _run_roa))
        point = (PAPER_POINT if profile == "paper"
                 else {"delta_rho": SOUND_DELTA_RHO, "delta_sigma": 1.0})
        stages.append(Stage(
            f"vartheta_etc_{profile}", f"vartheta study, {profile} profile", "roa",
            {"base": {**base, **point}, "points": [{"vartheta_max": v} for v in config.varthetas],
             "title": "RoA ellipses over vartheta_max at delta_rho = {delta_rho:g}, "
                      "delta_sigma = {delta_sigma:g} (Fig. 7)".format(**point)}, (), _run_roa))
    for key in certs:
        s = {"certificate": f"cert_{key}", "samples": config.samples, "steps": config.steps,
             "grid": config.roa_grid, "falsify": config.falsify, "seed": 0}
        stages.append(Stage(f"validate_{key}", f"validation, {key.replace('_', ', ')}",
                            "validate", s, (s["certificate"],), _run_validation))
    return stages


STAGE_NAMES = tuple(s.name for s in build_stages(quick_config()))
"""Every stage name, in order (``--stages``)."""


def stage_file(out: Path, name: str) -> Path:
    return out / "stages" / f"{name}.json"
