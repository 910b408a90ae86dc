"""The Markdown report of ``jaxverify reproduce`` (``OUT/report.md``): the stage table, the
transmission counts next to the paper's, the RoA tables of both profiles next to what the
paper prints, the validations, and the figures (relative links)."""

from __future__ import annotations

import time
from pathlib import Path

from jaxverify._atomic import atomic_write

PAPER_GRID_CLAIM = ("largest RoA at delta_rho = 0.45, delta_beta = 0.97 (Fig. 6; no areas "
                    "printed)")
PAPER_VARTHETA_CLAIM = "the ellipse shrinks as vartheta grows (Fig. 7; no areas printed)"
COUNT_REASON = (
    "The counts depend on the trigger matrices Xi1, Xi2, which the SDP returns and which the "
    "trace objective leaves free: any solver may return other Xi with the same trace(P1), and "
    "the paper's stored runs do not match its stated Ts = 0.01 (shared/DESIGN.md, The paper's "
    "example). The paper profile's Xi come from our IPM's solution of the paper's SDP; the "
    "sound profile's from the sound SDP with Xi1 >= 0.1 Xi2 (DESIGN item 13; without it the "
    "trace objective drives Xi2 >> Xi1 and the trigger fires at every check). Runs start at "
    "alpha(0) = 0, the alpha update uses the post-reset beta (DESIGN item 8); the paper's "
    "simulations start at alpha(0) = 5e6.")
SOUND_AREA_REASON = (
    "The sound profile certifies a smaller ellipse, or none (the table says which), because it "
    "models the "
    "saturation |u| <= 0.7 as one more sector-bounded layer (DESIGN item 5), imposes (ma1) over "
    "the whole vartheta range and the range |x1| <= 0.73 at the held steps between sampling "
    "instants (items 3, 11), uses the slope bound in the off-by-one IQC (item 2) and the "
    "corrected R_9, R_10 (item 10); its grid adds delta_rho = 0.1, where it certifies. "
    "A delta_sigma below the activation's true sector bound (0.97 < tanh'(0) = 1) is refused "
    "(UnsoundSettingError, item 1).")


def _f(x, spec=".4g") -> str:
    return "-" if x is None else format(x, spec)


def _table(header, rows) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out + [""]


def _result(docs, name):
    doc = docs.get(name)
    return doc["result"] if doc is not None and doc.get("status") == "done" else None


def _missing(docs, name) -> str:
    doc = docs.get(name)
    if doc is None:
        return f"*stage `{name}` not run*"
    return f"**stage `{name}` failed**: `{doc['error']}`"


def _figure(docs, name, caption) -> list[str]:
    res = _result(docs, name)
    if res is None:
        return [_missing(docs, name), ""]
    return [f"![{caption}]({res['figure']})", "", f"*{caption}*", ""]


def _stage_rows(stages, docs, status):
    rows = []
    for s in stages:
        doc = docs.get(s.name)
        how = status.get(s.name, "reused from an earlier run" if doc else "not run")
        state = "-" if doc is None else doc["status"]
        err = "" if doc is None or doc["status"] == "done" else f"`{doc['error']}`"
        rows.append((f"`{s.name}`", s.title, state, how, _f(doc and doc.get("seconds"), ".1f"),
                     err))
    return rows


def _simulation_section(docs) -> list[str]:
    from jaxverify.cli._reproduce_stages import (
        ETC_VARTHETAS, PAPER_ETC_COUNTS, PAPER_STC_COUNTS, SIM_STEPS, STC_X0S,
    )

    lines = ["## 1. Event- and self-triggered simulations (Figs. 4-5, 8-9)", "",
             f"ETC: x0 = (0.19, 3.5), {SIM_STEPS} steps, vartheta = 4, 3, 2, 1, eps1 0.003, "
             "eps2 0.002, mu 0.05, g 500. STC: eps1 0.8, eps2 0.6, three x0. Transmissions of "
             f"{SIM_STEPS} steps; *level* is x0' P1 x0 (> 1: x0 outside that certificate's "
             "ellipse, where it claims nothing).", ""]
    etc = [(str(vt), PAPER_ETC_COUNTS[vt]) for vt in ETC_VARTHETAS]
    lines += ["### Event-triggered (Theorem 1), transmissions of 800", ""]
    lines += _table(["vartheta", "paper (printed)", "paper-profile Xi (sound=False)",
                     "sound-profile Xi"], _count_rows(docs, "etc", etc))
    stc = [(f"({x0[0]:g}, {x0[1]:g})", PAPER_STC_COUNTS[x0]) for x0 in STC_X0S]
    lines += ["### Self-triggered (Theorem 2), transmissions of 800", ""]
    lines += _table(["x0", "paper (printed)", "paper-profile Xi, s_bar 10 (sound=False)",
                     "sound-profile Xi, s_bar 3"], _count_rows(docs, "stc", stc))
    lines += ["**Why the counts differ.** " + COUNT_REASON, ""]
    stc = _result(docs, "simulate_stc_paper")
    if stc and stc.get("s_max") and all(
            r["transmissions"] == -(-r["steps"] // stc["s_max"]) for r in stc["runs"]):
        lines += [f"With the paper-profile Theorem 2 certificate the self trigger waits "
                  f"s_bar = {stc['s_max']} steps at every check ({stc['runs'][0]['steps']} / "
                  f"{stc['s_max']} transmissions): the trigger term enters (ma2) with the "
                  f"printed sign (DESIGN item 10), and the loop need not converge (section 3).",
                  ""]
    for scheme in ("etc", "stc"):
        for p in ("paper", "sound"):
            name = f"simulate_{scheme}_{p}"
            r = _result(docs, name)
            if r is not None:
                lines.append(f"- `{name}`: Xi1 = {_mat(r['Xi1'])}, Xi2 = {_mat(r['Xi2'])}")
    lines.append("")
    for scheme, what in (("etc", "states x1, x2, xi and inter-event intervals, vartheta = 4, 3, "
                                 "2, 1"), ("stc", "states and self-triggered intervals, three x0")):
        for p in ("paper", "sound"):
            lines += _figure(docs, f"simulate_{scheme}_{p}",
                             f"{scheme.upper()}: {what}, with the {p}-profile certificate's Xi1, "
                             f"Xi2" + (" (sound=False)" if p == "paper" else ""))
    return lines


def _count_rows(docs, scheme, cases) -> list:
    """One row per ``(label, printed count)`` of ``cases``: the paper's count and those of the
    runs with the paper-profile and the sound-profile Xi (in the order of ``cases``)."""
    res = [_result(docs, f"simulate_{scheme}_{p}") for p in ("paper", "sound")]
    return [[label, str(printed), *(_run_cell(r["runs"][i] if r else None) for r in res)]
            for i, (label, printed) in enumerate(cases)]


def _run_cell(r) -> str:
    if r is None:
        return "-"
    norm = sum(v * v for v in r["x_final"]) ** 0.5
    return f"{r['transmissions']} (\\|x({r['steps']})\\| {norm:.2g}, level {r['x0_level']:.3g})"


def _mat(m) -> str:
    return "[" + "; ".join(", ".join(f"{v:.3g}" for v in row) for row in m) + "]"


def _cell(row) -> str:
    if row is None:
        return "-"
    if row.get("status") == "refused":
        return f"refused: {row['error'].split(':')[0]}"
    if not row.get("verified"):
        return row["status"]
    return f"{row['trace_P1']:.4g} / {row['area']:.4g}"


def _roa_section(docs, config) -> list[str]:
    lines = ["## 2. RoA inner approximations (Figs. 6-7)", "",
             "Cells: trace(P1) / area of the certified ellipse {x : x' P1 x <= 1}, or the "
             "status. Theorem 1 (event-triggered), vartheta in [1, 5], eps1 0.003, eps2 0.002; "
             "the sound profile with the sector IQC stacked on the off-by-one IQC and "
             "Xi1 >= 0.1 Xi2 (the settings of its certificate `cert_etc_sound`).",
             ""]
    grids = {p: _result(docs, f"grid_etc_{p}") for p in ("paper", "sound")}
    points = {}
    for p, res in grids.items():
        for row in (res or {}).get("rows", []):
            key = (row["point"]["delta_rho"], row["point"]["delta_sigma"])
            points.setdefault(key, {})[p] = row
    rows = []
    for (r, s), cells in sorted(points.items()):
        rows.append((f"{r:g}", f"{s:g}", "largest" if (r, s) == (0.45, 0.97) else "",
                     _cell(cells.get("paper")),
                     _cell(cells.get("sound"))))
    lines += ["### delta_rho x delta_sigma grid", ""]
    lines += _table(["delta_rho", "delta_sigma", f"paper: {PAPER_GRID_CLAIM}",
                     "paper profile (sound=False)", "sound profile"], rows)
    for p, res in grids.items():
        lines += _largest(p, [r for r in (res or {}).get("rows", []) if r.get("verified")])
    lines += ["", "### vartheta study", ""]
    studies = {p: _result(docs, f"vartheta_etc_{p}") for p in ("paper", "sound")}
    rows = []
    for i, vt in enumerate(config.varthetas):
        row = [str(vt)]
        for p in ("paper", "sound"):
            rs = (studies[p] or {}).get("rows", [])
            row.append(_cell(rs[i]) if i < len(rs) else "-")
        rows.append(row)
    lines += _table(["vartheta_max", "paper profile at (0.35, 1.00) (sound=False)",
                     "sound profile at (0.1, 1.00)"], rows)
    lines += [f"The paper: {PAPER_VARTHETA_CLAIM}."]
    for p in ("paper", "sound"):
        areas = [r["area"] for r in (studies[p] or {}).get("rows", []) if r.get("verified")]
        if len(areas) > 1:
            shrinks = all(b < a for a, b in zip(areas, areas[1:]))
            lines.append(f"- {p} profile: areas {', '.join(f'{a:.4g}' for a in areas)}: "
                         + ("shrinks at every step, as the paper says" if shrinks else
                            f"does not shrink at every step (spread "
                            f"{(max(areas) - min(areas)) / max(areas):.2%})"))
    lines += ["",
              "**Why they differ.** In the paper profile the ellipse is limited by the region "
              "lines |W1_j x| <= delta_rho and |x1| <= 0.73, not by the stability LMI: its area "
              "moves with delta_rho only, not with delta_sigma or vartheta (and (ma1) is imposed "
              "at vartheta_max only). " + SOUND_AREA_REASON, ""]
    lines += _reasons(docs)
    lines += _figure(docs, "grid_etc_paper", "RoA ellipses and region lines |W1_j x| = "
                     "delta_rho over the delta_rho x delta_sigma grid, paper profile (sound=False); "
                     "equal ellipses are drawn once, labelled with every point that gave them")
    lines += _figure(docs, "grid_etc_sound", "The same grid, sound profile (the paper's points "
                     "are infeasible; delta_rho = 0.1 added)")
    vts = ", ".join(str(v) for v in config.varthetas)
    lines += _figure(docs, "vartheta_etc_paper", f"RoA ellipses over vartheta_max = {vts} at "
                     "(0.35, 1.00), paper profile (sound=False)")
    lines += _figure(docs, "vartheta_etc_sound", f"RoA ellipses over vartheta_max = {vts} at "
                     "(0.1, 1.00), sound profile")
    return lines


def _largest(profile, rows) -> list[str]:
    """The largest certified area of a grid, with every point within 0.1 % of it (ties), and
    how much the area moves with delta_sigma at each delta_rho."""
    if not rows:
        return []
    best = max(r["area"] for r in rows)
    ties = [r["point"] for r in rows if r["area"] >= best * (1 - 1e-3)]
    where = "; ".join(f"({p['delta_rho']:g}, {p['delta_sigma']:g})" for p in ties)
    spread = []
    for rho in sorted({r["point"]["delta_rho"] for r in rows}):
        areas = [r["area"] for r in rows if r["point"]["delta_rho"] == rho]
        if len(areas) > 1:
            spread.append(f"{rho:g}: {(max(areas) - min(areas)) / max(areas):.2%}")
    line = f"- {profile} profile: largest area {best:.4g} at (delta_rho, delta_sigma) = {where}"
    if spread:
        line += f"; the area's spread over delta_sigma at each delta_rho: {', '.join(spread)}"
    return [line]


def _reasons(docs) -> list[str]:
    lines = []
    for name in ("cert_etc_paper", "cert_stc_paper", "cert_etc_sound", "cert_stc_sound",
                 "cert_periodic_sound"):
        r = _result(docs, name)
        if r is None:
            lines.append(f"- {_missing(docs, name)}")
            continue
        head = (f"- `{name}`: {r['status']}, sound = {r['sound']}, trace P1 "
                f"{_f(r['trace_P1'])}, area {_f(r['area'])}")
        lines.append(head + (":" if r["unsound_reasons"] else " (no unsound choice)"))
        lines += [f"  - {reason}" for reason in r["unsound_reasons"]]
    return ["Why each paper-profile certificate is `sound=False` (its `reasons`), and what the "
            "others are:", ""] + lines + [""]


def _empirical(roa: dict | None) -> str:
    """The validation's empirical-RoA cell: ``valid area (certified / valid)``, or ``-``."""
    if not roa or roa.get("valid_area") is None:
        return "-"
    ratio = roa.get("certified_to_empirical")
    return f"{roa['valid_area']:.4g} ({'-' if ratio is None else format(ratio, '.3g')})"


def _validation_section(docs) -> list[str]:
    lines = ["## 3. Validation of each certificate", "",
             "Monte-Carlo in the certified ellipse (20 % of the samples on its boundary), every "
             "vartheta of the certified range, xi(0) = 0, alpha(0) = 0 "
             "(`jaxverify.validation.validate_certificate`). *First failing premise*: the first "
             "failed check in the validation's order (diverged, not converged, x1 range, "
             "pre-activation region, input limit, alpha < 0, grid, falsifier). *Empirical "
             "RoA*: the area of the grid's states that converge with every premise kept along "
             "the way (|x1| <= 0.73, first-layer pre-activations in the region, |u| inside the "
             "modelled bound), and the certified area over it (- where the run had no grid).",
             ""]
    rows = []
    for key in ("etc_paper", "etc_sound", "stc_paper", "stc_sound", "periodic_sound"):
        name = f"validate_{key}"
        r = _result(docs, name)
        if r is None:
            rows.append((f"`{name}`", _missing(docs, name), "", "", "", "", "", "", ""))
            continue
        v = r["varthetas"]
        prem = ", ".join(f"{k} {c}" for k, c in r["premise_violations"].items() if c)
        rows.append((f"`{name}`", str(r["certificate_sound"]),
                     f"{r['samples']} x {len(v) if v else 1} = {r['runs']} runs, "
                     f"{r['steps']} steps", "survived" if r["survived"] else "FAILED",
                     r["first_failure"] or "-", prem or "none",
                     f"{r['converged_fraction']:.4f}", _f(r["transmissions_mean"], ".1f"),
                     _empirical(r.get("empirical_roa"))))
    lines += _table(["certificate", "sound", "samples", "verdict", "first failing premise",
                     "premise violations (runs)", "converged fraction",
                     "transmissions per run", "empirical RoA: valid area (certified / valid)"],
                    rows)
    for key in ("etc_paper", "etc_sound", "stc_paper", "stc_sound", "periodic_sound"):
        lines += _figure(docs, f"validate_{key}", f"Validation of {key.replace('_', ', ')}: "
                         "ellipse, sample trajectories, counterexample initial states")
    return lines


def render(stages, config, docs, status, seconds, interrupted=False) -> str:
    lines = ["# jaxverify reproduce: the paper's Section 5", "",
             f"Written {time.strftime('%Y-%m-%d %H:%M:%S')}; "
             f"{'quick' if config.quick else 'full'} run; this invocation {seconds:.0f} s, the "
             f"stages' own times add up to "
             f"{sum(d.get('seconds', 0.0) for d in docs.values()):.0f} s"
             + (" (**interrupted**: the stages not finished are missing)" if interrupted else "")
             + ".", "",
             "**Paper-profile certificates are `sound=False`**: they reproduce the paper's "
             "choices, which do not give a valid proof (shared/DESIGN.md, Math conventions); "
             "their reasons are listed below, and the validation finds them violated. The "
             "sound profile is the default of `jaxverify certify`.", ""]
    cuts = config.cuts()
    if cuts:
        lines += ["What this run cut from the full one:", ""] + [f"- {c}" for c in cuts] + [""]
    lines += ["## Stages", ""]
    lines += _table(["stage", "what", "status", "this run", "seconds", "error"],
                    _stage_rows(stages, docs, status))
    lines += _simulation_section(docs) + _roa_section(docs, config) + _validation_section(docs)
    return "\n".join(lines) + "\n"


def write_report(out: Path, stages, config, docs, status, seconds, interrupted=False) -> Path:
    """Renders the report and writes ``out/report.md`` atomically; returns its path."""
    text = render(stages, config, docs, status, seconds, interrupted)
    return atomic_write(out / "report.md", lambda f: f.write(text), binary=False)
