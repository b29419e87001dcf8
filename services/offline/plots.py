"""PNG figures: RMSE over time (like the paper's Fig. 6) and one run's paths (like Fig. 3)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from numpy.typing import NDArray  # noqa: E402

COLORS = {"bayesian": "tab:blue", "basic": "tab:red", "motion": "tab:green", "ukf": "tab:purple"}
OTHER_COLORS = ("tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")  # plugins' controllers, in order


def controller_style(names: list[str]) -> dict[str, tuple[str, str]]:
    """(colour, legend name) per controller: the built-ins' own colours and capitalised names; a plugin's (any other
    name) the next colour none of them uses, and its name as installed."""
    out, others = {}, iter(OTHER_COLORS * (1 + len(names) // len(OTHER_COLORS)))
    for c in names:
        out[c] = (COLORS[c], c.capitalize()) if c in COLORS else (next(others), c)
    return out


def plot_rmse(times: NDArray, rmse: dict[str, NDArray], path: Path, title: str = "", errorbar_every: float = 2.0) -> None:
    """Mean RMSE over runs with +/- one standard deviation as error bars; rmse[c]: (R, T) [m]."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    dt = float(times[1] - times[0]) if len(times) > 1 else 1.0
    every = max(1, int(round(errorbar_every / dt)))
    style = controller_style(list(rmse))
    for i, (c, r) in enumerate(rmse.items()):
        mean, std = r.mean(axis=0), r.std(axis=0)
        color, name = style[c]
        ax.plot(times, mean, label=f"{name} ({r.shape[0]} runs)", color=color, lw=1.6)
        sl = slice((i * every) // max(len(rmse), 1), None, every)  # stagger the bars so they do not overlap
        ax.errorbar(times[sl], mean[sl], yerr=std[sl], fmt="none", ecolor=color, elinewidth=0.8, capsize=2, alpha=0.7)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("RMSE [m]")
    ax.set_xlim(times[0], times[-1])
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend()
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_trajectories(traj: dict[str, NDArray], path: Path, arena: float, title: str = "") -> None:
    """One run's paths per controller; traj[c]: (T, N, 3). Start o, end x."""
    n = len(traj)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.4), dpi=110, squeeze=False)
    for ax, (c, tr) in zip(axes[0], traj.items()):
        for i in range(tr.shape[1]):
            line = ax.plot(tr[:, i, 0], tr[:, i, 1], lw=1.0)[0]
            ax.plot(tr[0, i, 0], tr[0, i, 1], "o", color=line.get_color(), ms=5)
            ax.plot(tr[-1, i, 0], tr[-1, i, 1], "x", color=line.get_color(), ms=7)
        lo = min(0.0, float(np.nanmin(tr[..., :2])))
        hi = max(arena, float(np.nanmax(tr[..., :2])))
        pad = 0.03 * (hi - lo)  # a start or end marker on the edge stays visible
        lo, hi = lo - pad, hi + pad
        ax.set_xlim(lo, hi)
        ax.set_ylim(lo, hi)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(c.capitalize())
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_refilter(variants: dict[str, tuple[NDArray, NDArray, NDArray]], path: Path, title: str = "") -> None:
    """``swarm refilter``: per variant (times (T,) [s], estimate error (T,) [m], RMS u difference (T,) [m/s])."""
    fig, axes = plt.subplots(2, 1, figsize=(7, 6), dpi=110, sharex=True)
    for name, (times, error, du) in variants.items():
        axes[0].plot(times, error, label=name, lw=1.2)
        axes[1].plot(times, du, label=name, lw=1.0)
    axes[0].set_ylabel("estimate error [m]")
    axes[1].set_ylabel("RMS u - recorded u [m/s]")
    axes[1].set_xlabel("time [s]")
    for a in axes:
        a.grid(alpha=0.3)
        a.legend()
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
