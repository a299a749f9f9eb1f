"""Pictures: the paper's Figs. 10-14 from a Trace (matplotlib, Agg backend, PNG files)."""
from __future__ import annotations

import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def save(fig, path: pathlib.Path) -> pathlib.Path:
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
    paths.append(save(fig, out / "fig10_position.png"))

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
    paths.append(save(fig, out / "fig11_velocity_k.png"))

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for tr, name, ls in runs:
        t = np.asarray(tr.t)
        f = np.asarray(tr.f_hum)
        ax.plot(t, f[:, 0], ls, color="C0", label=f"F_x ({name})")
        ax.plot(t, f[:, 1], ls, color="C1", label=f"F_y ({name})")
    ax.set(xlabel="time [s]", ylabel="human force [N]", title="Fig. 12: human force")
    ax.legend(fontsize=8)
    paths.append(save(fig, out / "fig12_human_force.png"))

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for tr, name, ls in runs:
        ax.plot(np.asarray(tr.t), np.degrees(np.asarray(tr.phi)), ls, label=name)
    ax.set(xlabel="time [s]", ylabel="phi [deg]", title="Fig. 13: direction angle of the platform")
    ax.legend(fontsize=8)
    paths.append(save(fig, out / "fig13_direction.png"))

    fig, ax = plt.subplots(figsize=(6, 3.4))
    for tr, name, ls in runs:
        ax.plot(np.asarray(tr.t), np.asarray(tr.manipulability), ls, label=name)
    ax.set(xlabel="time [s]", ylabel="V(q1, q5) [m]", title="Fig. 14: performance index V")
    ax.legend(fontsize=8)
    paths.append(save(fig, out / "fig14_manipulability.png"))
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


def sweep_pareto(df, path, *, x: str = "force_rms", y: str = "balance_rms") -> pathlib.Path:
    """Burden against stability for every row that did not fall, the Pareto front drawn over it."""
    ok = df[df["status"] == "ok"]
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.scatter(ok[x], ok[y], s=6, alpha=0.4, label=f"rows ({len(ok)} ok of {len(df)})")
    if len(ok):
        front = ok.iloc[pareto_front(ok[x].to_numpy(), ok[y].to_numpy())]
        ax.plot(front[x], front[y], "r.-", label=f"Pareto front ({len(front)})")
    ax.set_xlabel("human burden: RMS |F_hum| [N]" if x == "force_rms" else x)
    ax.set_ylabel("RMS balance deviation q0 - q0_cmd [rad]" if y == "balance_rms" else y)
    ax.legend()
    return save(fig, pathlib.Path(path))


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
    return save(fig, pathlib.Path(path))


_CHAIN = ("link1", "link2", "link3", "control_point", "end_effector")  # shoulder ... handled point


def _frames(robot, qpos: np.ndarray) -> dict[str, np.ndarray]:
    """World positions (T, 3) of the axle, the body's top, the arm's joints, the control point and the
    handled point, and the heading (T,), from each row's qpos (mujoco.mj_kinematics)."""
    import mujoco

    m = robot.mj_model
    d = mujoco.MjData(m)
    body = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
    site = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)  # noqa: E731
    ids = {n: (site(n), True) if n in ("control_point", "end_effector") else (body(n), False) for n in _CHAIN}
    out = {n: np.zeros((len(qpos), 3)) for n in ("axle", "top", *_CHAIN)}
    heading = np.zeros(len(qpos))
    base = body("link0")
    for i, q in enumerate(qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        out["axle"][i] = d.xpos[base]
        out["top"][i] = d.xpos[base] + d.xmat[base].reshape(3, 3) @ np.array([0.0, 0.0, float(robot.geometry.joint_pos[1][2])])  # l0: the shoulder on the body
        for n, (j, is_site) in ids.items():
            out[n][i] = d.site_xpos[j] if is_site else d.xpos[j]
        r = d.xmat[base].reshape(3, 3)
        heading[i] = np.arctan2(r[1, 0], r[0, 0])
    out["heading"] = heading
    return out


def animate(trace, robot, path, *, frame_every: float = 0.05, title: str = "") -> pathlib.Path:
    """A GIF of the run: a side view (the body's lean, the arm, the object) and a top view (the
    heading, the arm, the object, the human's desired point, the axle's path), with time, k and
    |F_hum|; one frame every `frame_every` seconds of the trace (drawn with pillow: ~1 ms a frame)."""
    from PIL import Image, ImageDraw

    t = np.asarray(trace.t)
    step = max(1, int(round(frame_every / float(t[1] - t[0])))) if len(t) > 1 else 1
    rows = np.arange(0, len(t), step)
    pos = _frames(robot, np.asarray(trace.qpos)[rows])
    des = np.asarray(trace.obj_des)[rows]
    k = np.asarray(trace.k)[rows]
    f = np.linalg.norm(np.asarray(trace.f_hum)[rows, :2], axis=1)
    fell = np.asarray(trace.fallen)[rows]
    r_wheel, tread = float(robot.geometry.wheel_radius), float(robot.geometry.tread)
    w, h, pad = 300, 300, 18
    pts = np.concatenate([pos[n][:, :2] for n in ("axle", *_CHAIN)] + [des])
    lo, hi = pts.min(0) - 0.3, pts.max(0) + 0.3
    scale_top = (w - 2 * pad) / max(hi[0] - lo[0], hi[1] - lo[1])
    scale_side = (w - 2 * pad) / 1.6  # the side view spans 1.6 m along the heading

    def top_px(p):
        return (w + pad + (p[0] - lo[0]) * scale_top, h - pad - (p[1] - lo[1]) * scale_top)

    def side_px(x, z):
        return (pad + (x + 0.7) * scale_side, h - 2 * pad - z * scale_side)

    frames = []
    for i in range(len(rows)):
        img = Image.new("RGB", (2 * w, h), "white")
        dr = ImageDraw.Draw(img)
        a, hd = pos["axle"][i], pos["heading"][i]
        u = np.array([np.cos(hd), np.sin(hd)])
        lateral = np.array([-u[1], u[0]])
        along = lambda p: side_px((p[:2] - a[:2]) @ u, p[2])  # noqa: E731, B023
        # side view: floor, wheel, body, arm, object
        dr.line([side_px(-0.7, 0), side_px(0.9, 0)], fill=(150, 150, 150), width=1)
        c = side_px(0.0, r_wheel)
        rr = r_wheel * scale_side
        dr.ellipse([c[0] - rr, c[1] - rr, c[0] + rr, c[1] + rr], outline=(50, 50, 50), width=2)
        dr.line([along(a), along(pos["top"][i])], fill=(80, 80, 80), width=6)
        chain = [along(pos[n][i]) for n in ("link1", "link2", "link3", "control_point")]
        dr.line(chain, fill=(31, 119, 180), width=3)
        dr.line([along(pos["control_point"][i]), along(pos["end_effector"][i])], fill=(255, 127, 14), width=5)
        # top view: path, platform, heading, arm, object, desired point
        path_px = [top_px(p) for p in pos["axle"][: i + 1 : 4, :2]]
        if len(path_px) > 1:
            dr.line(path_px, fill=(190, 190, 190), width=1)
        dr.line([top_px(a[:2] + 0.5 * tread * lateral), top_px(a[:2] - 0.5 * tread * lateral)], fill=(50, 50, 50), width=4)
        dr.line([top_px(a[:2]), top_px(a[:2] + 0.25 * u)], fill=(214, 39, 40), width=2)
        dr.line([top_px(pos[n][i][:2]) for n in ("link1", "link2", "link3", "control_point")], fill=(31, 119, 180), width=3)
        dr.line([top_px(pos["control_point"][i][:2]), top_px(pos["end_effector"][i][:2])], fill=(255, 127, 14), width=5)
        x, y = top_px(des[i])
        dr.line([(x - 5, y - 5), (x + 5, y + 5)], fill=(0, 0, 0), width=2)
        dr.line([(x - 5, y + 5), (x + 5, y - 5)], fill=(0, 0, 0), width=2)
        dr.line([(w, 0), (w, h)], fill=(200, 200, 200), width=1)
        state = "  FALLEN" if fell[i] else ""
        dr.text((6, 4), f"{title}   t = {t[rows[i]]:5.2f} s   k = {k[i]:+.2f}   |F_hum| = {f[i]:5.1f} N{state}", fill=(0, 0, 0))
        dr.text((6, h - 14), "side view (along the heading)", fill=(90, 90, 90))
        dr.text((w + 6, h - 14), "top view (W X right, W Y up); x: the human's desired point", fill=(90, 90, 90))
        frames.append(img.convert("P", palette=Image.ADAPTIVE, colors=32))
    path = pathlib.Path(path)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(round(1000 * frame_every)), loop=0,
                   optimize=False)
    return path


def frame_strip(trace, robot, path, times) -> pathlib.Path:
    """Top views of the run at the given times side by side (a still of the animation, for the README's first figure)."""
    t = np.asarray(trace.t)
    rows = [int(np.argmin(np.abs(t - x))) for x in times]
    pos = _frames(robot, np.asarray(trace.qpos)[rows])
    des = np.asarray(trace.obj_des)[rows]
    k = np.asarray(trace.k)[rows]
    f = np.linalg.norm(np.asarray(trace.f_hum)[rows, :2], axis=1)
    tread = float(robot.geometry.tread)
    fig, axes = plt.subplots(1, len(rows), figsize=(2.6 * len(rows), 2.9), squeeze=False)
    pts = np.concatenate([pos[n][:, :2] for n in ("axle", *_CHAIN)] + [des])
    lo, hi = pts.min(0) - 0.3, pts.max(0) + 0.3
    for j, ax in enumerate(axes[0]):
        a, h = pos["axle"][j], pos["heading"][j]
        u = np.array([np.cos(h), np.sin(h)])
        lateral = np.array([-u[1], u[0]])
        ends = np.stack([a[:2] + 0.5 * tread * lateral, a[:2] - 0.5 * tread * lateral])
        ax.plot(*ends.T, "-", color="0.2", lw=3)
        ax.plot(*np.stack([a[:2], a[:2] + 0.25 * u]).T, "-", color="C3", lw=1.5)
        ax.plot(*np.stack([pos[n][j][:2] for n in ("link1", "link2", "link3", "control_point")]).T, "o-", color="C0", ms=3)
        ax.plot(*np.stack([pos["control_point"][j][:2], pos["end_effector"][j][:2]]).T, "-", color="C1", lw=4)
        ax.plot([des[j, 0]], [des[j, 1]], "x", color="k", ms=7)
        ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), aspect="equal", xticks=[], yticks=[])
        ax.set_title(f"t={t[rows[j]]:.1f} s  k={k[j]:+.1f}\n|F|={f[j]:.1f} N", fontsize=8)
    return save(fig, pathlib.Path(path))
