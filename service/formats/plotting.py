"""Plots (matplotlib, Agg; no pyplot state, so it is safe inside the web service's threads)."""

from __future__ import annotations

import io
import os

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from service.core import quaternion as quat
from service.core.metrics import tilt_heading_deg

COMPONENTS = ("q_w", "q_x", "q_y", "q_z")


def _time_and_truth(t_ns: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Seconds from the first sample, and the (K, 4) ground truth checked against the K instants."""
    t_ns = np.asarray(t_ns)
    gt = np.asarray(gt, dtype=float)
    if gt.shape != (len(t_ns), 4):
        raise ValueError(f"ground truth must be ({len(t_ns)}, 4), got {gt.shape}")
    return (t_ns - t_ns[0]).astype(float) * 1e-9, gt  # ns → s


def plot_quaternions(
    t_ns: np.ndarray,
    gt: np.ndarray,
    estimates: dict[str, np.ndarray],
    path_or_buffer: str | os.PathLike | io.IOBase,
    title: str | None = None,
) -> None:
    """Each quaternion component against time, ground truth and every estimate (like the paper's Fig. 7).

    t_ns: (K,) int64 ns; gt and each estimate: (K, 4) wxyz at those instants. Four stacked panels, time
    in s from the first sample. An estimate is drawn on the ground truth's sign (q and −q are the same
    rotation; without this the curves would jump between hemispheres). Writes a PNG to a path or a
    binary file object.
    """
    t_s, gt = _time_and_truth(t_ns, gt)
    fig = Figure(figsize=(10, 9), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(4, 1, sharex=True)
    cmap = matplotlib.colormaps["tab20" if len(estimates) > 10 else "tab10"]
    for c, ax in enumerate(axes):
        ax.plot(t_s, gt[:, c], color="black", linewidth=1.6, label="ground truth")
        for j, (name, q) in enumerate(estimates.items()):
            q = np.asarray(q, dtype=float)
            if q.shape != gt.shape:
                raise ValueError(f"estimate {name!r} must be {gt.shape}, got {q.shape}")
            sign = np.where(np.sum(q * gt, axis=1) < 0, -1.0, 1.0)
            ax.plot(t_s, sign * q[:, c], linewidth=0.8, label=name, color=cmap(j % cmap.N))
        ax.set_ylabel(COMPONENTS[c])
        ax.grid(True, linewidth=0.3)
    axes[-1].set_xlabel("time [s]")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", fontsize="small", ncol=min(5, len(labels)))
    if title:
        fig.suptitle(title)
    fig.savefig(path_or_buffer, format="png", dpi=110)


ERROR_PANELS = ("θ_D [°]", "tilt [°]", "heading [°]")


def plot_errors(
    t_ns: np.ndarray,
    gt: np.ndarray,
    estimates: dict[str, np.ndarray],
    path_or_buffer: str | os.PathLike | io.IOBase,
    title: str | None = None,
) -> dict[str, np.ndarray]:
    """Each estimate's error against time: θ_D, and its split into tilt and heading
    (`service.core.metrics.tilt_heading_deg`), three stacked panels. Shows where a method loses: a
    heading that drifts alike for every method is the gyro bias, a tilt that differs is the
    accelerometer's use. Writes a PNG; returns {name: (K, 3) [θ_D, tilt, heading] in degrees}.
    """
    t_s, gt = _time_and_truth(t_ns, gt)
    curves: dict[str, np.ndarray] = {}
    for name, q in estimates.items():
        q = np.asarray(q, dtype=float)
        if q.shape != gt.shape:
            raise ValueError(f"estimate {name!r} must be {gt.shape}, got {q.shape}")
        curves[name] = np.stack([quat.distance_deg(q, gt), *tilt_heading_deg(q, gt)], axis=1)
    fig = Figure(figsize=(10, 8), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 1, sharex=True)
    cmap = matplotlib.colormaps["tab20" if len(estimates) > 10 else "tab10"]
    for c, ax in enumerate(axes):
        for j, (name, e) in enumerate(curves.items()):
            ax.plot(t_s, e[:, c], linewidth=0.9, color=cmap(j % cmap.N),
                    label=f"{name} (mean {e[:, 0].mean():.2f}° / {e[:, 1].mean():.2f}° / {e[:, 2].mean():.2f}°)")
        ax.set_ylabel(ERROR_PANELS[c])
        ax.grid(True, linewidth=0.3)
    axes[-1].set_xlabel("time [s]")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", fontsize="small", ncol=min(2, max(1, len(labels))))
    if title:
        fig.suptitle(title + " — mean θ_D / tilt / heading in the legend")
    fig.savefig(path_or_buffer, format="png", dpi=110)
    return curves


def plot_ga_fitness(
    best_fitness: list[float],
    mean_fitness: list[float],
    path_or_buffer: str | os.PathLike | io.IOBase,
    title: str | None = None,
) -> None:
    """Best and mean fitness against the generation (like the paper's Fig. 6), log scale.

    best_fitness, mean_fitness: one value per generation, generation 0 = the initial population.
    Writes a PNG to a path or a binary file object.
    """
    best = np.asarray(best_fitness, dtype=float)
    mean = np.asarray(mean_fitness, dtype=float)
    if best.shape != mean.shape or best.ndim != 1 or not len(best):
        raise ValueError(f"best and mean fitness must be equal-length 1-D lists, got {best.shape}, {mean.shape}")
    gen = np.arange(len(best))
    fig = Figure(figsize=(7, 4), constrained_layout=True)
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.plot(gen, mean, color="tab:blue", linewidth=1.2, label="mean fitness")
    ax.plot(gen, best, color="tab:red", linewidth=1.6, label="best fitness")
    if np.all(best[np.isfinite(best)] > 0) and np.all(mean[np.isfinite(mean)] > 0):
        ax.set_yscale("log")
    ax.set_xlabel("generation")
    ax.set_ylabel("fitness (MSE of quaternions)")
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="upper right", fontsize="small")
    ax.set_title(title or "GA bias calibration")
    fig.savefig(path_or_buffer, format="png", dpi=110)


RPY_PANELS = ("roll [°]", "pitch [°]", "yaw [°]")


def plot_rpy(
    t_ns: np.ndarray,
    quat_wxyz: np.ndarray,
    path_or_buffer: str | os.PathLike | io.IOBase,
    title: str | None = None,
    label: str | None = None,
) -> np.ndarray:
    """An estimate's roll, pitch and yaw in degrees against time (s from the first sample), three stacked
    panels: the plot of an estimate without ground truth (`orinet estimate --plot`, an estimate job's
    `GET /jobs/{id}/plot.png`). The angles are `geometry.quat_to_rpy`'s (`formats.estimates.RPY_CONVENTION`:
    aerospace Z-Y'-X''), as `--format rpy` writes them. t_ns: (K,) int64; quat_wxyz: (K, 4). Writes a PNG
    to a path or a binary file object; returns the (K, 3) angles drawn."""
    from service.core.geometry import quat_to_rpy

    t_ns = np.asarray(t_ns)
    q = np.asarray(quat_wxyz, dtype=float)
    if q.shape != (len(t_ns), 4) or not len(t_ns):
        raise ValueError(f"quaternions must be ({len(t_ns)}, 4) with at least one sample, got {q.shape}")
    t_s = (t_ns - t_ns[0]).astype(float) * 1e-9  # ns → s
    rpy = np.degrees(quat_to_rpy(q))  # rad → deg
    fig = Figure(figsize=(10, 7), constrained_layout=True)
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 1, sharex=True)
    for c, ax in enumerate(axes):
        ax.plot(t_s, rpy[:, c], linewidth=0.9, color="tab:blue", label=label)
        ax.set_ylabel(RPY_PANELS[c])
        ax.grid(True, linewidth=0.3)
    axes[2].set_ylim(-180, 180)  # yaw wraps at ±180°
    axes[-1].set_xlabel("time [s]")
    if label:
        axes[0].legend(loc="upper right", fontsize="small")
    if title:
        fig.suptitle(title)
    fig.savefig(path_or_buffer, format="png", dpi=110)
    return rpy
