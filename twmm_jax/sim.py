"""Closed-loop rollouts: sense -> controller -> human force -> physics step, as one lax.scan.

    rollout = sim.make_rollout(robot, n_steps=9330, decimation=10)            # MJX
    rollout = sim.make_rollout(robot, n_steps=9330, decimation=10, engine="c")  # MuJoCo's C engine
    trace = jax.jit(rollout)(params, scenario)

`make_rollout` closes over what is static (the engine, the horizon, the decimation); the returned
function is pure in (params, scenario) and vmaps over either. Both engines run this one scan body
(the controller, the human, the fall and divergence guards, the trace): only the physics step
differs (twmm_jax/engine.py).
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from twmm_jax import engine as E
from twmm_jax import human
from twmm_jax import robot as rb
from twmm_jax.control import controller as ctl
from twmm_jax.control.params import Params

FALL_PITCH = 1.2  # rad: |q0| past this is a fall (the body's balancing lean is ~0.5 rad)
DECIMATION = 10  # steps between trace rows in every CLI (10 ms at the model's 1 ms step)


class Trace(NamedTuple):
    """Time series of one rollout, one row every `decimation` steps (the state after the step)."""

    t: jax.Array  # s
    q0: jax.Array  # body pitch, rad
    q0_dot: jax.Array  # rad/s
    q0_cmd: jax.Array  # commanded pitch (eq. 38), rad: the balance the controller asks for
    phi: jax.Array  # heading, rad
    phi_dot: jax.Array  # heading rate, rad/s
    k: jax.Array  # switching function (35)
    manipulability: jax.Array  # V (33)
    v_obj: jax.Array  # object speed as the controller estimates it, m/s
    f_hum: jax.Array  # (3,) true human force on the object, Sigma_W, N
    f_hat: jax.Array  # (3,) the RTOB's estimate at the control point, Sigma_R, N
    yaw_torque: jax.Array  # the human's torque holding the object's direction, N m
    obj_pos: jax.Array  # (3,) handled point, Sigma_W, m
    obj_vel: jax.Array  # (3,)
    obj_des: jax.Array  # (2,) desired handled point, Sigma_W, m
    base_pos: jax.Array  # (3,) axle midpoint, Sigma_W, m
    qpos: jax.Array  # (nq,) the whole configuration (for animations and replays)
    ctrl: jax.Array  # (6,) applied torques, N m
    x_err: jax.Array  # (3,) control point's displacement from its rest point, Sigma_R, m
    fallen: jax.Array  # bool: fallen or diverged by now (the state is frozen from then on)
    diverged: jax.Array  # bool: the simulation produced a NaN or inf by now (a subset of fallen)


class _Carry(NamedTuple):
    phys: Any  # the engine's state (mjx.Data or engine.CState)
    ctrl_state: ctl.ControllerState
    obj_vel: jax.Array  # (3,) handled point's velocity after the last step
    obj_acc: jax.Array  # (3,) and its acceleration over the last step
    fallen: jax.Array
    diverged: jax.Array


def to_robot_frame(phi: jax.Array, v: jax.Array) -> jax.Array:
    """A Sigma_W vector in the yaw-aligned Sigma_R."""
    c, s = jnp.cos(phi), jnp.sin(phi)
    return jnp.stack([c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]])


def n_steps_for(robot: rb.Robot, seconds: float, decimation: int = DECIMATION) -> int:
    """Simulation steps covering `seconds`, rounded to a multiple of decimation (at least one row)."""
    if not seconds > 0:
        raise ValueError(f"a horizon must be positive seconds, got {seconds!r}")
    return max(decimation, int(round(seconds / robot.dt)) // decimation * decimation)


def rest_qpos(robot: rb.Robot) -> Any:
    """The start of every rollout: at rest, balanced with the paper's object, heading 0."""
    return rb.rest_qpos(robot, payload_mass=human.OBJECT_WEIGHT / float(robot.geometry.gravity))


class LoopConstants(NamedTuple):
    """What a rollout fixes at its start: the human's reference frame and the object's weight."""

    origin: jax.Array  # (2,) the handled point at rest, Sigma_W: the human's trajectory starts here
    psi0: jax.Array  # the object's yaw at rest
    roll0: jax.Array  # the object's roll at rest
    weight: jax.Array  # (3,) the object's weight on the hand, Sigma_W


class Action(NamedTuple):
    """One step's controller output and the human's wrench, with what the step's trace row needs."""

    torques: jax.Array  # (6,) joint torques
    wrench: jax.Array  # (6,) force and torque on the hand, Sigma_W
    ctrl_state: ctl.ControllerState  # the controller's state after this step
    info: Any  # the controller's step info (q0_cmd, k, V, v_obj, f_hat, x_err)
    sensed: rb.Sensors  # what the controller read before the step
    truth: rb.Truth  # the true state before the step
    f_hum: jax.Array  # (3,) the human's force, Sigma_W
    yaw: jax.Array  # the human's torque holding the object's direction


class ClosedLoop(NamedTuple):
    """A closed-loop step as pure functions around the physics step, so that every driver (the
    lax.scan of `make_rollout`, the host loop of `twmm_jax.c_loop`) runs the same code:

        carry, const = loop.start(params, sc, state0)
        act = loop.act(params, sc, const, carry)                     # sense, control, the human
        carry, row = loop.settle(sc, const, carry, act, phys_next)   # guards and the trace row
    where phys_next is the engine's step of carry.phys under act.torques and act.wrench (active
    while not carry.fallen).
    """

    start: Callable[..., tuple]
    act: Callable[..., Action]
    settle: Callable[..., tuple]


def closed_loop(robot: rb.Robot, eng: E.Engine, *, controller: ctl.Controller | None = None,
                fall_pitch: float = FALL_PITCH, hold_roll: bool = True) -> ClosedLoop:
    """The closed loop's parts on an engine (see ClosedLoop; make_rollout documents the arguments)."""
    controller = controller or ctl.make(robot)
    dt = robot.dt
    gravity = robot.geometry.gravity
    qpos_at_rest = rb.rest_qpos_fn(robot)

    def start(params: Params, sc: human.Scenario, state0: Any = None) -> tuple[_Carry, LoopConstants]:
        phys = eng.rest(qpos_at_rest(sc.object_weight / gravity)) if state0 is None else state0
        s0 = rb.sense(robot, phys)
        t0 = rb.truth(robot, phys)
        psi0, _ = human.object_yaw(t0.cp_pos, t0.ee_pos, t0.cp_vel, t0.ee_vel)
        roll0, _ = human.object_roll(t0.obj_axis, t0.obj_up, t0.obj_omega)
        weight = human.weight_force(sc)
        carry = _Carry(
            phys=phys, ctrl_state=controller.init(params, s0, to_robot_frame(s0.phi, weight)), obj_vel=t0.ee_vel,
            obj_acc=jnp.zeros(3, t0.ee_vel.dtype), fallen=jnp.array(False), diverged=jnp.array(False),
        )
        return carry, LoopConstants(t0.ee_pos[:2], psi0, roll0, weight)

    def act(params: Params, sc: human.Scenario, k: LoopConstants, c: _Carry) -> Action:
        s = rb.sense(robot, c.phys)
        tr = rb.truth(robot, c.phys)
        torques, cstate, info = controller.step(params, c.ctrl_state, s)
        f_hum, f_hand = human.human_force(sc, c.phys.time, k.origin, tr.ee_pos[:2], tr.ee_vel[:2], c.obj_acc[:2], gravity)
        psi, psi_dot = human.object_yaw(tr.cp_pos, tr.ee_pos, tr.cp_vel, tr.ee_vel)
        yaw = human.yaw_torque(sc, k.psi0, psi, psi_dot)
        torque = jnp.stack([0.0 * yaw, 0.0 * yaw, yaw])
        if hold_roll:
            torque = torque + human.roll_torque(k.roll0, *human.object_roll(tr.obj_axis, tr.obj_up, tr.obj_omega)) \
                * tr.obj_axis
        wrench = jnp.concatenate([f_hand + k.weight, torque])
        return Action(torques, wrench, cstate, info, s, tr, f_hum, yaw)

    def settle(sc: human.Scenario, k: LoopConstants, c: _Carry, a: Action, phys_next: Any) -> tuple[_Carry, Trace]:
        s, tr, info, torques, cstate, yaw = a.sensed, a.truth, a.info, a.torques, a.ctrl_state, a.yaw
        s_next = rb.sense(robot, phys_next)
        tr_next = rb.truth(robot, phys_next)
        finite = jnp.isfinite(phys_next.qpos).all() & jnp.isfinite(phys_next.qvel).all()
        fallen = c.fallen | ~(finite & (jnp.abs(s_next.q0) < fall_pitch))
        diverged = c.diverged | (~c.fallen & ~finite)
        # divergence guard: once fallen, the state is frozen (fixed shapes, finite values)
        keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(fallen, b, a), new, old)  # noqa: E731
        # an mjx.Data merges through its own `where`: MJX's Warp data holds the contacts of every
        # world in one pool, which a leaf-by-leaf select would take as batched (for MJX's JAX data,
        # the same select as keep's)
        phys_next = phys_next.where(fallen, c.phys) if isinstance(phys_next, mjx.Data) else keep(phys_next, c.phys)
        cstate = keep(cstate, c.ctrl_state)
        s_next, tr_next = keep((s_next, tr_next), (s, tr))
        obj_vel = jnp.where(fallen, c.obj_vel, tr_next.ee_vel)
        obj_acc = jnp.where(fallen, c.obj_acc, (tr_next.ee_vel - tr.ee_vel) / dt)
        des, _, _ = human.desired(sc, phys_next.time)
        row = Trace(
            t=phys_next.time, q0=s_next.q0, q0_dot=s_next.q0_dot, q0_cmd=info.q0_cmd, phi=s_next.phi,
            phi_dot=s_next.phi_dot, k=info.k, manipulability=info.manipulability, v_obj=info.v_obj,
            f_hum=jnp.where(fallen, 0.0, a.f_hum), f_hat=info.f_hat, yaw_torque=jnp.where(fallen, 0.0, yaw), obj_pos=tr_next.ee_pos, obj_vel=obj_vel,
            obj_des=k.origin + des, base_pos=phys_next.qpos[:3], qpos=phys_next.qpos, ctrl=torques, x_err=info.x_err, fallen=fallen,
            diverged=diverged,
        )
        return _Carry(phys_next, cstate, obj_vel, obj_acc, fallen, diverged), row

    return ClosedLoop(start, act, settle)


def run_segments(loop: ClosedLoop, eng: E.Engine, params: Params, sc: human.Scenario, const: LoopConstants,
                 carry: _Carry, n_segments: int, decimation: int, *, checkpoint: bool = False,
                 truncate_every: int | None = None, unroll: int = 1) -> tuple[_Carry, Trace]:
    """The closed loop from `carry` for n_segments segments of `decimation` steps, as one lax.scan:
    (the carry after them, a Trace of one row a segment). make_rollout runs it from the start;
    twmm_jax.windows from the states a forward rollout reached (checkpoint, truncate_every: as
    make_rollout's; unroll: the segment's steps per loop iteration, lax.scan's)."""
    model = eng.model_for(sc)

    def one_step(c: _Carry, _):
        act = loop.act(params, sc, const, c)
        return loop.settle(sc, const, c, act, eng.step(model, c.phys, act.torques, act.wrench, ~c.fallen))

    def segment(c: _Carry):
        c, rows = jax.lax.scan(one_step, c, None, length=decimation, unroll=unroll)
        return c, jax.tree.map(lambda r: r[-1], rows)

    if checkpoint:
        segment = jax.checkpoint(segment)

    def chunk(c: _Carry, index):
        if truncate_every is not None:
            cut = (index % truncate_every == 0) & (index > 0)
            c = jax.tree.map(lambda a: jnp.where(cut, jax.lax.stop_gradient(a), a), c)
        return segment(c)

    return jax.lax.scan(chunk, carry, jnp.arange(n_segments))


def make_rollout(
    robot: rb.Robot, n_steps: int, decimation: int = DECIMATION, *, engine: str | E.Engine = "mjx",
    fall_pitch: float = FALL_PITCH, controller: ctl.Controller | None = None, checkpoint: bool = False,
    truncate_every: int | None = None, hold_roll: bool = True, unroll: int = 1,
) -> Callable[..., Trace]:
    """A pure rollout(params, scenario, state0=None) -> Trace of n_steps simulation steps.

    Args:
      robot: the loaded robot.
      n_steps: horizon in simulation steps (a multiple of `decimation`).
      decimation: keep one row of the trace every this many steps.
      engine: 'mjx' (differentiable), 'c' (MuJoCo's C engine, forward only) or an engine.Engine.
      fall_pitch: |q0| beyond which the robot has fallen, rad.
      controller: the controller (default: the paper's, controller.make(robot)).
      checkpoint: rematerialise each `decimation`-step segment in reverse mode (jax.checkpoint), so
        that memory grows with the number of segments, not with every step.
      truncate_every: if set, stop gradients through the state every this many segments
        (truncated backpropagation for long horizons).
      hold_roll: the human's grip holds the object's roll as well as its direction
        (human.roll_torque); False is the earlier human, which let the object spin about link 5
        (kept to measure the difference: python -m twmm_jax.human_grip).
    """
    if n_steps <= 0 or decimation <= 0 or n_steps % decimation:
        raise ValueError(f"n_steps ({n_steps}) must be a positive multiple of decimation ({decimation})")
    if truncate_every is not None and truncate_every <= 0:
        raise ValueError(f"truncate_every must be a positive number of segments, got {truncate_every}")
    eng = engine if isinstance(engine, E.Engine) else E.make(robot, engine)
    loop = closed_loop(robot, eng, controller=controller, fall_pitch=fall_pitch, hold_roll=hold_roll)

    def rollout(params: Params, sc: human.Scenario, state0: Any = None) -> Trace:
        """Closed-loop rollout from state0 (default: at rest, balanced with the scenario's object)."""
        carry, const = loop.start(params, sc, state0)
        _, trace = run_segments(loop, eng, params, sc, const, carry, n_steps // decimation, decimation,
                                checkpoint=checkpoint, truncate_every=truncate_every, unroll=unroll)
        return trace

    rollout.engine = eng
    return rollout


__all__ = ["Action", "ClosedLoop", "DECIMATION", "FALL_PITCH", "LoopConstants", "Trace", "closed_loop", "make_rollout", "n_steps_for", "rest_qpos", "run_segments", "to_robot_frame"]
