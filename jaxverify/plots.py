"""Matplotlib figures. Every function returns a :class:`matplotlib.figure.Figure` (its artists
can be inspected) and, given ``path``, also writes it there (:func:`save_figure`).

The figures are plain ``Figure`` objects, not pyplot's: no global figure registry, no display,
nothing to close. matplotlib is imported inside each function, so importing jaxverify does not
load it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxverify._atomic import atomic_write
from jaxverify.certificates.result import Certificate, Ellipsoid
from jaxverify.errors import ShapeError


def _figure(figsize):
    from matplotlib.figure import Figure

    return Figure(figsize=figsize)


def _colors() -> list[str]:
    import matplotlib

    return matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]


def save_figure(fig, path) -> Path:
    """Writes ``fig`` to ``path`` (format from the suffix, 130 dpi) atomically: into a
    temporary file in the same directory, synced, then :func:`os.replace`; an error or a
    Ctrl-C while drawing leaves an earlier file at ``path`` whole and no temporary file.
    Returns the path."""
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = path.suffix[1:].lower() or None  # the temporary name has no meaningful suffix
    return atomic_write(path, lambda f: fig.savefig(f, format=fmt, dpi=130))


def _done(fig, path):
    if path is not None:
        save_figure(fig, path)
    return fig


def plot_simulation(runs: list[dict], path=None, Ts: float | None = None,
                    state_names=None):
    """States x1, x2, xi over time and the inter-transmission intervals (as the paper's Figs. 4-5).

    Args:
        runs: one dict per trajectory with ``label``, ``eta`` (steps+1, z) and
            ``transmission_steps`` (the instants k_q).
        path: if given, the image file to write.
        Ts: sampling time; the time axis is in seconds if given, else in steps.
        state_names: the plant states' axis labels (default ``$x_1$``, ``$x_2$``, ...); the
            filter states are ``xi_i``.
    """
    z = np.asarray(runs[0]["eta"]).shape[1]
    n = 2 if state_names is None else len(state_names)
    names = (list(state_names) if state_names is not None else ["$x_1$", "$x_2$"]) + [
        f"$\\xi_{{{i + 1}}}$" for i in range(z - n)]
    rows = z + len(runs)
    fig = _figure((8, 1.8 * rows))
    axes = fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
    scale = Ts if Ts else 1.0
    colors = _colors()
    for r, run in enumerate(runs):
        color = colors[r % len(colors)]
        eta = np.asarray(run["eta"])
        t = np.arange(eta.shape[0]) * scale
        for i in range(z):
            axes[i].plot(t, eta[:, i], label=run["label"], lw=1.2, color=color)
        ax = axes[z + r]
        instants = np.asarray(run["transmission_steps"])
        if instants.size:
            intervals = np.diff(np.append(instants, eta.shape[0] - 1))
            markers, stems, _ = ax.stem(instants * scale, intervals, basefmt=" ")
            stems.set(linewidth=0.6, color=color)
            markers.set(markersize=2.5, color=color)
        ax.set_ylabel("interval\n(steps)")
        ax.set_title(f"inter-transmission intervals, {run['label']} ({instants.size} transmissions)",
                     fontsize=8, loc="left")
        ax.grid(alpha=0.3)
    for i in range(z):
        axes[i].set_ylabel(names[i])
        axes[i].grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s)" if Ts else "step k")
    return _done(fig, path)


def _ellipse_points(P1: np.ndarray, num: int = 400) -> np.ndarray:
    """Points of ``x^T P1 x = 1`` (2-D), shape ``(num, 2)``."""
    vals, vecs = np.linalg.eigh(0.5 * (P1 + P1.T))
    t = np.linspace(0.0, 2.0 * np.pi, num)
    return (vecs @ (np.vstack([np.cos(t), np.sin(t)]) / np.sqrt(vals)[:, None])).T


def _radius_label(bar: np.ndarray) -> str:
    """The region lines' value in a legend: the radius, or ``p_bar_j`` when they differ."""
    return f"{bar[0]:g}" if np.all(bar == bar[0]) else "\\bar p_j"


def _region_lines(ax, W1: np.ndarray, p_bar: np.ndarray, xlim, ylim, **style) -> None:
    """``|W1_j x| = p_bar_j`` for each row j, clipped to the axes box."""
    xs = np.linspace(*xlim, 2)
    ys = np.linspace(*ylim, 2)
    for (w1, w2), p in zip(W1, p_bar):
        for s in (p, -p):
            if abs(w2) >= abs(w1):
                ax.plot(xs, (s - w1 * xs) / w2, **style)
            else:
                ax.plot((s - w2 * ys) / w1, ys, **style)
            style.pop("label", None)


def _range_lines(ax, phi, nu_row, xlim, ylim) -> None:
    """``|nu| = phi`` (dotted): ``|x1| = phi`` by default, ``|c x| = phi`` for ``nu_row`` c."""
    if nu_row is None:
        for s in (phi, -phi):
            ax.axvline(s, color="k", lw=1.0, ls=":", label=f"$|x_1| = {phi:g}$" if s > 0 else None)
        return
    _region_lines(ax, np.reshape(np.asarray(nu_row, np.float64), (1, 2)), [phi], xlim, ylim,
                  color="k", lw=1.0, ls=":", label=f"$|\\nu| = |C x| = {phi:g}$")


def _axis_labels(ax, state_names) -> None:
    names = ("$x_1$ (rad)", "$x_2$ (rad/s)") if state_names is None else tuple(state_names)
    if len(names) != 2:
        raise ShapeError(f"expected two state names for a 2-D plot, got {list(names)}")
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])


def plot_roa(certificates, path=None, W1=None, phi: float | None = None, labels=None,
             p_bar=None, margin: float = 1.3, nu_row=None, state_names=None):
    """Certified ellipses ``x^T P1 x = 1`` with the region lines, as the paper's Figs. 6-7.

    Args:
        certificates: :class:`~jaxverify.certificates.result.Certificate` objects (or their
            JSON dicts); those without an ellipsoid are skipped. 2-D states only.
        path: if given, the image file to write.
        W1: first-layer weights ``(a_1, 2)``; the dashed lines are ``|W1_j x| = p_bar_j``.
        phi: if given, the lines ``|nu| = phi`` where the plant IQC holds (dotted).
        labels: one legend label per certificate (default: scheme, profile, delta_rho).
        p_bar: region bounds (scalar or ``(a_1,)``); default each certificate's
            ``settings["delta_rho"]`` (one set of lines per distinct value).
        margin: axes extent as a multiple of the largest ellipse's extent.
        nu_row: ``C_Gamma`` ``(1, 2)`` of ``nu = C_Gamma x`` for the ``phi`` lines; None:
            ``nu = x1`` (the pendulum).
        state_names: the two axis labels (default ``$x_1$ (rad)``, ``$x_2$ (rad/s)``).
    """
    certs = [Certificate.from_json_dict(c) if isinstance(c, dict) else c for c in certificates]
    W1 = np.asarray(W1, dtype=np.float64)
    if W1.ndim != 2 or W1.shape[1] != 2:
        raise ShapeError(f"expected W1 of shape (a1, 2) for a 2-D plot, got {W1.shape}")
    fig = _figure((6.4, 5.2))
    ax = fig.subplots()
    colors = _colors()
    extent = np.zeros(2)
    drawn = []
    for i, cert in enumerate(certs):
        if cert.ellipsoid is None:
            continue
        pts = _ellipse_points(cert.ellipsoid.P1)
        extent = np.maximum(extent, np.abs(pts).max(axis=0))
        s = cert.settings
        label = labels[i] if labels is not None else (
            f"{cert.scheme}, {cert.profile}, $\\delta_\\rho$="
            + ("per neuron" if isinstance(s.get("delta_rho"), list) else str(s.get("delta_rho", "?")))
            + (f", $\\vartheta_u$={s['vartheta_max']}" if "vartheta_max" in s else ""))
        color = colors[len(drawn) % len(colors)]
        ax.plot(pts[:, 0], pts[:, 1], color=color, lw=1.6, label=label)
        drawn.append((cert, color))
    if not drawn:
        extent = np.array([phi or 1.0, 5.0])
    if phi is not None and nu_row is None:
        extent[0] = max(extent[0], 1.05 * phi / margin)
    xlim = (-margin * extent[0], margin * extent[0])
    ylim = (-margin * extent[1], margin * extent[1])
    if p_bar is not None:
        bars = [(np.broadcast_to(np.asarray(p_bar, np.float64), (W1.shape[0],)), "0.4")]
    else:
        seen = {}
        for cert, color in drawn:
            value = cert.settings.get("delta_rho")
            if value is not None:
                seen.setdefault(tuple(np.ravel(np.asarray(value, np.float64))), color)
        bars = [(np.broadcast_to(np.asarray(v), (W1.shape[0],)), c) for v, c in seen.items()]
    for k, (bar, color) in enumerate(bars):
        _region_lines(ax, W1, bar, xlim, ylim, color=color, lw=0.6, ls="--", alpha=0.6,
                      label=f"$|W_{{1,j}} x| = {_radius_label(bar)}$")
    if phi is not None:
        _range_lines(ax, phi, nu_row, xlim, ylim)
    ax.plot(0, 0, "ks", ms=4)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    _axis_labels(ax, state_names)
    ax.set_title("certified inner approximations of the RoA", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    return _done(fig, path)


def plot_validation(P1, path=None, *, roa_axes=None, roa_mask=None, roa_valid_mask=None,
                    roa_box=None, x=None, transmitted=None, W1=None, p_bar=None,
                    phi: float | None = None, counterexamples=None, title: str = "",
                    margin: float = 1.3, nu_row=None, state_names=None, inscribed_P1=None):
    """A validated certificate in the ``(x1, x2)`` plane (2-D states only).

    Draws the certified ellipse ``x^T P1 x = 1``, the empirical RoA grid (valid points
    green, the other converged points light green, the others light red), the grid's box
    (dash-dotted), sample trajectories with their transmission instants
    (dots) and initial states (open circles), the region lines ``|W1_j x| = p_bar_j``
    (dashed), the range lines ``|x1| = phi`` (dotted), counterexample initial states (red
    crosses) and the largest centred ellipse inside the valid set (dashed).

    Args:
        P1: ``(2, 2)`` the certified ellipsoid.
        path: if given, the image file to write.
        roa_axes, roa_mask: the grid axes ``(x1 values, x2 values)`` and the ``(len(x1),
            len(x2))`` converged mask of :func:`jaxverify.validation.report.empirical_roa`; None: no grid.
        roa_valid_mask: the valid mask of the same grid (a subset of ``roa_mask``); None:
            converged only.
        roa_box: ``(2, 2)`` the grid's box, drawn as a rectangle; None: not drawn.
        x, transmitted: ``(K, steps + 1, 2)`` trajectories and their ``(K, steps)`` transmission
            flags; None: no trajectories.
        W1, p_bar: first-layer weights ``(a_1, 2)`` and bounds (scalar or ``(a_1,)``); both
            needed for the region lines.
        phi: if given, the lines ``|nu| = phi``: ``|x1| = phi``, or ``|nu_row x| = phi``.
        nu_row, state_names: as for :func:`plot_roa`.
        counterexamples: ``(k, 2)`` initial states of failing runs; None or empty: none.
        title: the axes title.
        margin: axes extent as a multiple of the ellipse's extent (without a grid).
        inscribed_P1: ``(2, 2)`` the largest centred ellipse ``x^T P x = 1`` inside the valid
            set (:mod:`jaxverify.validation.inscribed`); None: not drawn.

    Raises:
        ShapeError: an argument does not fit a 2-D state.
    """
    P1 = np.asarray(P1, np.float64)
    if P1.shape != (2, 2):
        raise ShapeError(f"expected P1 of shape (2, 2) for a 2-D plot, got {P1.shape}")
    if (roa_axes is None) != (roa_mask is None):
        raise ShapeError("expected roa_axes and roa_mask both given or both None")
    if roa_mask is not None:
        roa_axes = [np.asarray(a, np.float64) for a in roa_axes]
        roa_mask = np.asarray(roa_mask, bool)
        if len(roa_axes) != 2 or roa_mask.shape != tuple(len(a) for a in roa_axes):
            raise ShapeError(f"expected a mask of shape (len(x1 axis), len(x2 axis)), got "
                             f"{roa_mask.shape} for axes of {[len(a) for a in roa_axes]}")
        if roa_valid_mask is not None:
            roa_valid_mask = np.asarray(roa_valid_mask, bool)
            if roa_valid_mask.shape != roa_mask.shape:
                raise ShapeError(f"expected a valid mask of the converged mask's shape "
                                 f"{roa_mask.shape}, got {roa_valid_mask.shape}")
    elif roa_valid_mask is not None:
        raise ShapeError("expected roa_valid_mask only with roa_axes and roa_mask")
    if roa_box is not None:
        roa_box = np.asarray(roa_box, np.float64)
        if roa_box.shape != (2, 2):
            raise ShapeError(f"expected roa_box of shape (2, 2), got {roa_box.shape}")
    if x is not None:
        x = np.asarray(x, np.float64)
        sent = np.zeros(x.shape[:2], bool) if transmitted is None else np.asarray(transmitted, bool)
        if x.ndim != 3 or x.shape[2] != 2 or sent.shape[0] != x.shape[0] \
                or sent.shape[1] not in (x.shape[1] - 1, x.shape[1]):
            raise ShapeError(f"expected x of shape (K, steps + 1, 2) and transmitted (K, steps), "
                             f"got {x.shape} and {sent.shape}")
    if W1 is not None and p_bar is not None:
        W1 = np.asarray(W1, np.float64)
        if W1.ndim != 2 or W1.shape[1] != 2:
            raise ShapeError(f"expected W1 of shape (a1, 2) for a 2-D plot, got {W1.shape}")
    if inscribed_P1 is not None:
        inscribed_P1 = np.asarray(inscribed_P1, np.float64)
        if inscribed_P1.shape != (2, 2):
            raise ShapeError(f"expected inscribed_P1 of shape (2, 2), got {inscribed_P1.shape}")
    from matplotlib.patches import Patch

    fig = _figure((6.4, 5.2))
    ax = fig.subplots()
    ell = _ellipse_points(P1)
    if roa_mask is not None:
        pad = [0.03 * (a[-1] - a[0]) for a in roa_axes]  # the box's outline stays visible
        xlim = (roa_axes[0][0] - pad[0], roa_axes[0][-1] + pad[0])
        ylim = (roa_axes[1][0] - pad[1], roa_axes[1][-1] + pad[1])
    else:
        extent = margin * np.abs(ell).max(axis=0)
        xlim, ylim = (-extent[0], extent[0]), (-extent[1], extent[1])
    if phi is not None and nu_row is None and 1.05 * phi > xlim[1]:
        xlim = (min(xlim[0], -1.05 * phi), 1.05 * phi)
    handles = []
    if roa_mask is not None:
        from matplotlib.colors import ListedColormap

        colors = ("#f6cfcb", "#d3ecd0", "#7fc27a")  # not converged, converged, valid
        level = roa_mask.astype(float)
        if roa_valid_mask is not None:
            level = level + (roa_valid_mask & roa_mask)
        ax.pcolormesh(roa_axes[0], roa_axes[1], level.T, shading="nearest",
                      cmap=ListedColormap(colors[:3 if roa_valid_mask is not None else 2]),
                      vmin=0.0, vmax=2.0 if roa_valid_mask is not None else 1.0,
                      rasterized=True)
        if roa_valid_mask is not None:
            handles.append(Patch(color=colors[2], label=f"grid: valid, premises kept "
                                                        f"({roa_valid_mask.mean():.1%})"))
        handles += [Patch(color=colors[1], label=f"grid: converged ({roa_mask.mean():.1%})"),
                    Patch(color=colors[0], label="grid: not converged")]
    if roa_box is not None:
        from matplotlib.patches import Rectangle

        ax.add_patch(Rectangle((roa_box[0, 0], roa_box[1, 0]), roa_box[0, 1] - roa_box[0, 0],
                               roa_box[1, 1] - roa_box[1, 0], fill=False, ec="0.2", lw=1.0,
                               ls="-.", label="grid box"))
    if x is not None:
        for k in range(x.shape[0]):
            line, = ax.plot(x[k, :, 0], x[k, :, 1], lw=0.9, alpha=0.9,
                            label="sample trajectories" if k == 0 else None)
            hits = x[k, :sent.shape[1]][sent[k]]
            ax.plot(hits[:, 0], hits[:, 1], ".", ms=3, color=line.get_color(),
                    label="transmissions" if k == 0 else None)
            ax.plot(x[k, 0, 0], x[k, 0, 1], "o", mfc="none", ms=5, color=line.get_color())
    ax.plot(ell[:, 0], ell[:, 1], color="k", lw=1.8, label="certified $x^T P_1 x = 1$")
    if inscribed_P1 is not None:
        big = _ellipse_points(inscribed_P1)
        ax.plot(big[:, 0], big[:, 1], color="#1f5fa8", lw=1.4, ls="--",
                label=f"largest centred ellipse in the valid set (area "
                      f"{Ellipsoid(inscribed_P1).volume:.3g})")
    if W1 is not None and p_bar is not None:
        bar = np.broadcast_to(np.asarray(p_bar, np.float64), (W1.shape[0],))
        _region_lines(ax, W1, bar, xlim, ylim, color="0.4", lw=0.6, ls="--", alpha=0.6,
                      label=f"$|W_{{1,j}} x| = {_radius_label(bar)}$")
    if phi is not None:
        _range_lines(ax, phi, nu_row, xlim, ylim)
    if counterexamples is not None and np.size(counterexamples):
        ce = np.asarray(counterexamples, np.float64).reshape(-1, 2)
        ax.plot(ce[:, 0], ce[:, 1], "x", color="red", ms=8, mew=2,
                label=f"counterexample $x_0$ ({len(ce)})")
    ax.plot(0, 0, "ks", ms=4)
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    _axis_labels(ax, state_names)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(handles=handles + ax.get_legend_handles_labels()[0], fontsize=7, loc="upper right")
    return _done(fig, path)


def add_ellipse(ax, P1, label: str | None = None, **style):
    """Draws ``x^T P1 x = 1`` on ``ax`` (2-D), e.g. a second certificate over a validation
    figure; returns ``ax``."""
    pts = _ellipse_points(np.asarray(P1, np.float64))
    ax.plot(pts[:, 0], pts[:, 1], label=label, **{"lw": 1.5, "ls": "--", "color": "k", **style})
    if label:
        ax.legend(loc="upper right", fontsize=8)
    return ax


def plot_training(records: list[dict], path=None):
    """Certified training per outer step (``jaxverify train``'s ``log.jsonl``): the loss, the
    training-time certified area (not a certificate: the final one is computed anew) and the
    imitation MSE; steps where phase 1 ran (no certificate) and backtracks (``--patience``) are
    marked."""
    steps = np.array([r["step"] for r in records if "mse" in r])
    get = lambda key: np.array([np.nan if r.get(key) is None else r[key]  # noqa: E731
                                for r in records if "mse" in r], np.float64)
    fig = _figure((8, 6))
    axes = fig.subplots(3, 1, sharex=True)
    for ax, key, label in zip(axes, ("loss", "area", "mse"),
                              ("loss", "area (training time)", "imitation MSE")):
        ax.plot(steps, get(key), marker=".", lw=1.2)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    infeasible = [r["step"] for r in records if r.get("phase") == "phase1"]
    for s in infeasible:
        axes[1].axvline(s, color="tab:red", alpha=0.3, lw=0.8)
    backtracks = [r["step"] for r in records if r.get("backtrack")]
    for s in backtracks:
        axes[1].axvline(s, color="tab:green", alpha=0.6, lw=0.8, ls="--")
    notes = ([f"red: {len(infeasible)} steps without a certificate, phase 1"] if infeasible
             else []) + ([f"green: {len(backtracks)} backtracks to the best step"]
                         if backtracks else [])
    axes[0].set_title("certified training" + (f" ({'; '.join(notes)})" if notes else ""),
                      fontsize=9, loc="left")
    axes[-1].set_xlabel("outer step")
    return _done(fig, path)


def plot_pareto(points, front=(), path=None):
    """Certified area against mean transmissions per 2000 steps for a trigger sweep
    (:func:`jaxverify.training.pareto_sweep`); the Pareto front joined."""
    fig = _figure((6, 4.5))
    ax = fig.subplots()
    ok = [p for p in points if p.area is not None]
    ax.scatter([p.transmissions for p in ok], [p.area for p in ok], color="tab:blue")
    for p in ok:
        ax.annotate(f"eps x{p.eps1 / ok[0].eps1:g}, xi {p.xi_ratio}", (p.transmissions, p.area),
                    fontsize=7, xytext=(3, 3), textcoords="offset points")
    if front:
        ax.plot([p.transmissions for p in front], [p.area for p in front], color="tab:orange",
                label="Pareto front")
        ax.legend(fontsize=8)
    failed = len(points) - len(ok)
    ax.set_title("trigger co-design" + (f" ({failed} settings without a certificate)"
                                        if failed else ""), fontsize=9, loc="left")
    ax.set_xlabel("mean transmissions per 2000 steps")
    ax.set_ylabel("certified area")
    ax.grid(alpha=0.3)
    return _done(fig, path)
