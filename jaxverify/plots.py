"""Matplotlib figures. Every function writes one file and returns its path.

matplotlib is imported inside each function with the Agg backend, so importing jaxverify
never touches a display.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_simulation(runs: list[dict], path, Ts: float | None = None) -> Path:
    """States x1, x2, xi over time and the inter-transmission intervals (as the paper's Figs. 4-5).

    Args:
        runs: one dict per trajectory with ``label``, ``eta`` (steps+1, z) and
            ``transmission_steps`` (the instants k_q).
        path: the image file to write.
        Ts: sampling time; the time axis is in seconds if given, else in steps.
    """
    plt = _pyplot()
    z = np.asarray(runs[0]["eta"]).shape[1]
    names = ["$x_1$", "$x_2$"] + [f"$\\xi_{{{i + 1}}}$" for i in range(z - 2)]
    rows = z + len(runs)
    fig, axes = plt.subplots(rows, 1, figsize=(8, 1.8 * rows), sharex=True)
    scale = Ts if Ts else 1.0
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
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
            plt.setp(stems, linewidth=0.6, color=color)
            plt.setp(markers, markersize=2.5, color=color)
        ax.set_ylabel("interval\n(steps)")
        ax.set_title(f"inter-transmission intervals, {run['label']} ({instants.size} transmissions)",
                     fontsize=8, loc="left")
        ax.grid(alpha=0.3)
    for i in range(z):
        axes[i].set_ylabel(names[i])
        axes[i].grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s)" if Ts else "step k")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
