"""Pictures: the paper's Figs. 10-14 from a Trace (matplotlib, Agg backend, PNG files)."""
from __future__ import annotations

import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path: pathlib.Path) -> pathlib.Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def paper_figures(trace, out_dir, *, label: str = "", compare=None, compare_label: str = "") -> list[pathlib.Path]:
    """Figs. 10-14 of the paper (position, velocity with k, human force, direction angle, V).

    trace: a single (unbatched) Trace with numpy-convertible fields; compare: an optional second
    trace drawn dashed beside it (e.g. tuned vs paper gains). Returns the PNG paths.
    """
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = [(trace, label or "simulation", "-")]
    if compare is not None:
        runs.append((compare, compare_label or "compare", "--"))
    paths = []

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for tr, name, ls in runs:
        t = np.asarray(tr.t)
        ax.plot(t, np.asarray(tr.obj_pos)[:, 0], ls, label=f"object x ({name})")
    ax.plot(np.asarray(trace.t), np.asarray(trace.obj_des)[:, 0], ":", color="k", label="desired x_d")
    ax.set(xlabel="time [s]", ylabel="position in W X [m]", title="Fig. 10: position of the object")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out / "fig10_position.png"))

    fig, ax = plt.subplots(figsize=(6, 3.4))
    ax2 = ax.twinx()
    for tr, name, ls in runs:
        t = np.asarray(tr.t)
        ax.plot(t, np.linalg.norm(np.asarray(tr.obj_vel)[:, :2], axis=1), ls, color="C0", label=f"|v| ({name})")
        ax2.plot(t, np.asarray(tr.k), ls, color="C3", label=f"k ({name})")
    ax.set(xlabel="time [s]", ylabel="object speed [m/s]", title="Fig. 11: velocity and switching function k")
    ax2.set_ylabel("k", color="C3")
    ax2.set_ylim(-1.1, 1.1)
    ax.legend(loc="upper left", fontsize=8)
    ax2.legend(loc="upper right", fontsize=8)
    paths.append(_save(fig, out / "fig11_velocity_k.png"))

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for tr, name, ls in runs:
        t = np.asarray(tr.t)
        f = np.asarray(tr.f_hum)
        ax.plot(t, f[:, 0], ls, color="C0", label=f"F_x ({name})")
        ax.plot(t, f[:, 1], ls, color="C1", label=f"F_y ({name})")
    ax.set(xlabel="time [s]", ylabel="human force [N]", title="Fig. 12: human force")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out / "fig12_human_force.png"))

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for tr, name, ls in runs:
        ax.plot(np.asarray(tr.t), np.degrees(np.asarray(tr.phi)), ls, label=name)
    ax.set(xlabel="time [s]", ylabel="phi [deg]", title="Fig. 13: direction angle of the platform")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out / "fig13_direction.png"))

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for tr, name, ls in runs:
        ax.plot(np.asarray(tr.t), np.asarray(tr.manipulability), ls, label=name)
    ax.set(xlabel="time [s]", ylabel="V(q1, q5) [m]", title="Fig. 14: performance index V")
    ax.legend(fontsize=8)
    paths.append(_save(fig, out / "fig14_manipulability.png"))
    return paths


def pareto_front(burden: np.ndarray, stability: np.ndarray) -> np.ndarray:
    """Indices of the points no other point beats on both (both minimised), by burden."""
    order = np.lexsort((stability, burden))
    front, best = [], np.inf
    for i in order:
        if stability[i] < best:
            front.append(i)
            best = stability[i]
    return np.asarray(front, dtype=int)


def sweep_pareto(df, path, *, x: str = "force_rms", y: str = "pitch_max") -> pathlib.Path:
    """Burden against stability for every row that did not fall, the Pareto front drawn over it."""
    ok = df[df["status"] == "ok"]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.scatter(ok[x], ok[y], s=6, alpha=0.4, label=f"rows ({len(ok)} ok of {len(df)})")
    if len(ok):
        front = ok.iloc[pareto_front(ok[x].to_numpy(), ok[y].to_numpy())]
        ax.plot(front[x], front[y], "r.-", label=f"Pareto front ({len(front)})")
    ax.set_xlabel("human burden: RMS |F_hum| [N]" if x == "force_rms" else x)
    ax.set_ylabel("max |q0| [rad]" if y == "pitch_max" else y)
    ax.legend()
    return _save(fig, pathlib.Path(path))


def sweep_sensitivity(df, param: str, metrics, path, *, log: bool = False) -> pathlib.Path:
    """Each metric against one swept parameter; rows that fell drawn as red crosses."""
    metrics = list(metrics)
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.2 * len(metrics), 3.0), squeeze=False)
    ok = df["status"] == "ok"
    for ax, m in zip(axes[0], metrics):
        ax.scatter(df.loc[ok, param], df.loc[ok, m], s=5, alpha=0.4)
        ax.scatter(df.loc[~ok, param], df.loc[~ok, m], s=8, c="r", marker="x", label="fell")
        if log:
            ax.set_xscale("log")
        ax.set_xlabel(param)
        ax.set_ylabel(m)
    if (~ok).any():
        axes[0][0].legend()
    return _save(fig, pathlib.Path(path))
