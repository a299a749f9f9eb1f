"""Closed-loop rollouts: sense -> controller -> human force -> mjx.step, as one lax.scan.

    rollout = sim.make_rollout(robot, n_steps=12000, decimation=10)
    trace = jax.jit(rollout)(params, scenario)

`make_rollout` closes over what is static (the model, the horizon, the decimation); the returned
function is pure in (params, scenario) and vmaps over either.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from twmm_jax import human
from twmm_jax import robot as rb
from twmm_jax.control import controller as ctl
from twmm_jax.control.params import Params

FALL_PITCH = 1.2  # rad: |q0| past this is a fall (the body's balancing lean is ~0.5 rad)


class Trace(NamedTuple):
    """Time series of one rollout, one row every `decimation` steps (the state after the step)."""

    t: jax.Array  # s
    q0: jax.Array  # body pitch, rad
    q0_dot: jax.Array  # rad/s
    q0_cmd: jax.Array  # commanded pitch (eq. 38), rad
    phi: jax.Array  # heading, rad
    k: jax.Array  # switching function (35)
    manipulability: jax.Array  # V (33)
    v_obj: jax.Array  # object speed as the controller estimates it, m/s
    f_hum: jax.Array  # (3,) true human force on the object, Sigma_W, N
    f_hat: jax.Array  # (3,) the RTOB's estimate at the control point, Sigma_R, N
    obj_pos: jax.Array  # (3,) handled point, Sigma_W, m
    obj_vel: jax.Array  # (3,)
    obj_des: jax.Array  # (2,) desired handled point, Sigma_W, m
    base_pos: jax.Array  # (3,) axle midpoint, Sigma_W, m
    ctrl: jax.Array  # (6,) applied torques, N m
    x_err: jax.Array  # (3,) control point's displacement from its rest point, Sigma_R, m
    fallen: jax.Array  # bool: fallen or diverged by now (the state is frozen from then on)
    diverged: jax.Array  # bool: the simulation produced a NaN or inf by now (a subset of fallen)


class _Carry(NamedTuple):
    d: mjx.Data
    ctrl_state: ctl.ControllerState
    obj_vel: jax.Array  # (3,) handled point's velocity after the last step
    obj_acc: jax.Array  # (3,) and its acceleration over the last step
    fallen: jax.Array
    diverged: jax.Array


def _hand_force(robot: rb.Robot, d: mjx.Data, force: jax.Array) -> jax.Array:
    """xfrc_applied with `force` on the hand body, a point mass at the end-effector (no torque)."""
    return jnp.zeros_like(d.xfrc_applied).at[robot.idx.hand_body, :3].set(force)


def with_hand(robot: rb.Robot, model: mjx.Model, sc: human.Scenario) -> mjx.Model:
    """The model with the hand body's mass set to the scenario's human (vmappable over scenarios)."""
    return model.replace(body_mass=model.body_mass.at[robot.idx.hand_body].set(human.hand_mass(sc)))


def _to_robot_frame(phi: jax.Array, v: jax.Array) -> jax.Array:
    """A Sigma_W vector in the yaw-aligned Sigma_R."""
    c, s = jnp.cos(phi), jnp.sin(phi)
    return jnp.stack([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])


def n_steps_for(robot: rb.Robot, sc: human.Scenario) -> int:
    """Simulation steps covering the scenario."""
    return int(round(human.duration(sc) / robot.dt))


def make_rollout(
    robot: rb.Robot, n_steps: int, decimation: int = 10, *, fall_pitch: float = FALL_PITCH,
    controller: ctl.Controller | None = None, checkpoint: bool = False, truncate_every: int | None = None,
) -> Callable[[Params, human.Scenario], Trace]:
    """A pure rollout(params, scenario) -> Trace of n_steps simulation steps.

    Args:
      robot: the loaded robot (its mjx.Model is closed over; batch Model fields with vmap elsewhere).
      n_steps: horizon in simulation steps (a multiple of `decimation`).
      decimation: keep one row of the trace every this many steps.
      fall_pitch: |q0| beyond which the robot has fallen, rad.
      controller: the controller (default: the paper's, controller.make(robot)).
      checkpoint: rematerialise each `decimation`-step segment in reverse mode (jax.checkpoint), so
        that memory grows with the number of segments, not with every step.
      truncate_every: if set, stop gradients through the state every this many segments
        (truncated backpropagation for long horizons).
    """
    if n_steps <= 0 or decimation <= 0 or n_steps % decimation:
        raise ValueError(f"n_steps ({n_steps}) must be a positive multiple of decimation ({decimation})")
    if truncate_every is not None and truncate_every <= 0:
        raise ValueError(f"truncate_every must be a positive number of segments, got {truncate_every}")
    controller = controller or ctl.make(robot)
    model = robot.mjx_model
    dt = robot.dt
    d_rest = rb.mjx_data(robot, rb.rest_qpos(robot, payload_mass=human.OBJECT_WEIGHT / float(robot.geometry.gravity)))

    def rollout(params: Params, sc: human.Scenario, d0: mjx.Data | None = None) -> Trace:
        """Closed-loop rollout from d0 (default: at rest, balanced with the paper's object)."""
        d = d_rest if d0 is None else d0
        m = with_hand(robot, model, sc)
        gravity = robot.geometry.gravity
        s0 = rb.sense(robot, d)
        t0 = rb.truth(robot, d)
        origin = t0.ee_pos[:2]
        carry = _Carry(
            d=d, ctrl_state=controller.init(params, s0, _to_robot_frame(s0.phi, human.weight_force(sc))), obj_vel=t0.ee_vel, obj_acc=jnp.zeros(3, t0.ee_vel.dtype),
            fallen=jnp.array(False), diverged=jnp.array(False),
        )

        def one_step(c: _Carry, _):
            d = c.d
            s = rb.sense(robot, d)
            tr = rb.truth(robot, d)
            torques, cstate, info = controller.step(params, c.ctrl_state, s)
            f_hum, f_hand = human.human_force(sc, d.time, origin, tr.ee_pos[:2], tr.ee_vel[:2], c.obj_acc[:2], gravity)
            xfrc = _hand_force(robot, d, f_hand + human.weight_force(sc))
            d_next = mjx.step(m, d.replace(ctrl=torques, xfrc_applied=xfrc))
            s_next = rb.sense(robot, d_next)
            tr_next = rb.truth(robot, d_next)
            finite = jnp.isfinite(d_next.qpos).all() & jnp.isfinite(d_next.qvel).all()
            fallen = c.fallen | ~(finite & (jnp.abs(s_next.q0) < fall_pitch))
            diverged = c.diverged | (~c.fallen & ~finite)
            # divergence guard: once fallen, the state is frozen (fixed shapes, finite values)
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(fallen, b, a), new, old)  # noqa: E731
            d_next = keep(d_next, d)
            cstate = keep(cstate, c.ctrl_state)
            s_next, tr_next = keep((s_next, tr_next), (s, tr))
            obj_vel = jnp.where(fallen, c.obj_vel, tr_next.ee_vel)
            obj_acc = jnp.where(fallen, c.obj_acc, (tr_next.ee_vel - tr.ee_vel) / dt)
            des, _, _ = human.desired(sc, d_next.time)
            row = Trace(
                t=d_next.time, q0=s_next.q0, q0_dot=s_next.q0_dot, q0_cmd=info.q0_cmd, phi=s_next.phi, k=info.k,
                manipulability=info.manipulability, v_obj=info.v_obj, f_hum=jnp.where(fallen, 0.0, f_hum),
                f_hat=info.f_hat, obj_pos=tr_next.ee_pos, obj_vel=obj_vel, obj_des=origin + des,
                base_pos=d_next.qpos[:3], ctrl=torques, x_err=info.x_err, fallen=fallen, diverged=diverged,
            )
            return _Carry(d_next, cstate, obj_vel, obj_acc, fallen, diverged), row

        def segment(c: _Carry):
            c, rows = jax.lax.scan(one_step, c, None, length=decimation)
            return c, jax.tree.map(lambda r: r[-1], rows)

        if checkpoint:
            segment = jax.checkpoint(segment)

        def chunk(c: _Carry, index):
            if truncate_every is not None:
                cut = (index % truncate_every == 0) & (index > 0)
                c = jax.tree.map(lambda a: jnp.where(cut, jax.lax.stop_gradient(a), a), c)
            return segment(c)

        _, trace = jax.lax.scan(chunk, carry, jnp.arange(n_steps // decimation))
        return trace

    return rollout
