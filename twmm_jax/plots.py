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
