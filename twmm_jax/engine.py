"""The physics engines a closed-loop rollout can step: MJX and MuJoCo's C engine.

Both are the same three pure functions, so `sim.make_rollout` runs one scan body on either:

    engine = engine.make(robot, "c")
    state = engine.rest(qpos)                         # physics state after forward kinematics (jit-able)
    model = engine.model_for(scenario)                # the model with the scenario's hand mass
    state = engine.step(model, state, ctrl, wrench, active)  # one timestep; wrench (force, torque) on the hand;
                                                      # active=False may skip it (a fallen robot)

- `mjx`: `mjx.step` on an `mjx.Data`. Differentiable (reverse mode needs the model's
  opt.iterations == 1), batched by vmap, the fast engine on a GPU.
- `c`: `mujoco.mj_step` through `jax.pure_callback` on a `CState` that carries everything the
  step reads (time, qpos, qvel, the solver's warm start) and what the controller and the human
  model read after it (site_xpos, cvel, subtree_com, exactly the fields of mjx.Data that
  `robot.sense` and `robot.truth` use). Under vmap the callback gets the whole batch in one call
  and steps it with `mujoco.batch.Batch` on all CPU threads by default (`threads=N`: N; the
  batch is stepped in C with the GIL released, bit for bit what one mj_step per item gives).
  Forward only (a gradient through it is an error), the fast engine on a CPU: a physics step
  costs ~10 us in C against ~1.3 ms for MJX on this project's 2-core CPU.

The C engine's state lives in JAX arrays of the current precision: under float32 it is rounded to
float32 between steps, as MJX's own float32 state is.
"""
from __future__ import annotations

import math
import os
import queue
import threading
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import batch as mujoco_batch
from mujoco import mjx

from twmm_jax import human
from twmm_jax import robot as rb

ENGINES = ("mjx", "c")
_S = mujoco.mjtState
_GET = _S.mjSTATE_TIME | _S.mjSTATE_QPOS | _S.mjSTATE_QVEL | _S.mjSTATE_WARMSTART  # what a step leaves
_SET = _GET | _S.mjSTATE_CTRL  # what a step reads besides the hand's mass and wrench


class Engine(NamedTuple):
    """A physics engine as pure functions (see the module docstring)."""

    name: str
    rest: Callable[..., Any]  # (qpos, qvel=None) -> state after forward kinematics (traceable)
    model_for: Callable[[human.Scenario], Any]  # scenario -> the model it steps (vmappable)
    step: Callable[..., Any]  # (model, state, ctrl (6,), wrench (6,), active=True) -> state
    differentiable: bool


class CState(NamedTuple):
    """The C engine's physics state, with the mjx.Data field names that robot.sense/truth read."""

    time: jax.Array
    qpos: jax.Array  # (nq,)
    qvel: jax.Array  # (nv,)
    qacc_warmstart: jax.Array  # (nv,) the constraint solver's warm start (it matters at iterations=1)
    site_xpos: jax.Array  # (nsite, 3) from the forward pass of the last step, as in mjx.Data
    cvel: jax.Array  # (nbody, 6)
    subtree_com: jax.Array  # (nbody, 3)


def state_of(d: mjx.Data) -> CState:
    """What a closed-loop step reads of an mjx.Data, as a CState: the state the next mjx.step
    starts from (time, qpos, qvel, the solver's warm start) and what robot.sense and robot.truth
    read; a few hundred numbers where the Data holds thousands (twmm_jax.windows keeps one at the
    start of every window of every rollout)."""
    return CState(**{f: getattr(d, f) for f in CState._fields})


def data_at(template: mjx.Data, s: CState) -> mjx.Data:
    """An mjx.Data at the state s (state_of's): template (any Data of the model, such as the rest)
    with s's fields. The next mjx.step computes every other field anew from them, so the closed
    loop goes on from it as from the Data s was taken of (tests/test_windows.py)."""
    return template.replace(**s._asdict())


def make(robot: rb.Robot, name: str = "mjx", *, threads: int | None = None) -> Engine:
    """The engine called `name` ('mjx' or 'c') for a loaded robot; threads: the C engine's threads
    (default: every CPU, default_threads())."""
    if name == "mjx":
        return mjx_engine(robot)
    if name == "c":
        return _c_engine(robot, threads)
    raise ValueError(f"unknown engine {name!r}; known: {', '.join(ENGINES)}")


def default_threads() -> int:
    """The C engine's default thread count: every CPU this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def default_name() -> str:
    """'mjx' on an accelerator, 'c' on a CPU (where MuJoCo's C engine is ~100x faster)."""
    return "mjx" if jax.default_backend() in ("gpu", "tpu") else "c"


# --- MJX ----------------------------------------------------------------------------------------


def mjx_engine(robot: rb.Robot, impl: str = "jax", *, naconmax: int | None = None) -> Engine:
    """MJX's engine ('mjx'; make(robot, "mjx")) on one of MJX's implementations: "jax"
    (differentiable) or "warp" (MuJoCo Warp's kernels, forward only; needs warp-lang and an NVIDIA
    GPU, or Warp's CPU kernels: benchmarks/warp_forward.py).

    naconmax (warp): the contacts Warp allocates for every world of a batch together, which must
    hold them all: warp_naconmax(robot, batch). MJX's default (48) holds 24 robots' wheel contacts;
    past it Warp drops contacts ("broadphase overflow") and the robots fall through the floor."""
    if impl == "jax":
        model = robot.mjx_model
        rest = lambda qpos, qvel=None: rb.mjx_data(robot, qpos, qvel)  # noqa: E731
    elif impl == "warp":
        model = mjx.put_model(robot.mj_model, impl="warp")

        def rest(qpos, qvel=None):
            d = mjx.make_data(robot.mj_model, impl="warp", naconmax=naconmax)  # Warp's data is made from the MjModel
            qvel = jnp.zeros(robot.mj_model.nv, d.qvel.dtype) if qvel is None else qvel
            return mjx.forward(model, d.replace(qpos=jnp.asarray(qpos, d.qpos.dtype), qvel=jnp.asarray(qvel, d.qvel.dtype)))
    else:
        raise ValueError(f"unknown MJX implementation {impl!r}; known: jax, warp")
    hand = robot.idx.hand_body

    def model_for(sc: human.Scenario) -> mjx.Model:
        return model.replace(body_mass=model.body_mass.at[hand].set(human.hand_mass(sc)))

    def step(m: mjx.Model, d: mjx.Data, ctrl: jax.Array, wrench: jax.Array, active=True) -> mjx.Data:
        del active  # a vmapped step computes every item anyway
        xfrc = jnp.zeros_like(d.xfrc_applied).at[hand].set(wrench)
        return mjx.step(m, d.replace(ctrl=ctrl, xfrc_applied=xfrc))

    return Engine("mjx" if impl == "jax" else "mjx-warp", rest, model_for, step, impl == "jax")


def warp_naconmax(robot: rb.Robot, batch: int) -> int:
    """A contact pool for `batch` robots on MJX's Warp implementation (mjx_engine's naconmax):
    twice the contacts the robot makes at rest (its two wheels on the floor) for each."""
    d = mujoco.MjData(robot.mj_model)
    d.qpos[:] = np.asarray(rb.rest_qpos(robot))
    mujoco.mj_forward(robot.mj_model, d)
    return 2 * max(int(d.ncon), 1) * batch


# --- MuJoCo C -----------------------------------------------------------------------------------


class _Stepper:
    """Steps a batch of C-engine states with `mujoco.batch.Batch`: MuJoCo's own batch of simulations,
    stepped in C on a pool of `threads` threads (the GIL released for the whole batch).

    Each call loads the packed rows into the Batch's state rows (mjSTATE_INTEGRATION: [time, qpos,
    qvel, warm start, ctrl, ...] and the hand's applied wrench), the hand masses into its
    per-simulation body_mass, steps the items that are active and sane, and copies the state and
    the forward pass's site_xpos, cvel and subtree_com back out: the same numbers, bit for bit, as
    one mj_step per item on one MjData (tests/test_engine.py). Re-entrant: each call takes a free
    Batch of its size and gives it back, so two executions of a rollout (two threads, or XLA
    running two at once) never share one; a Batch is added when every one is in use.
    """

    def __init__(self, robot: rb.Robot, threads: int):
        self.model = robot.mj_model
        self.hand = robot.idx.hand_body
        self.dt = float(self.model.opt.timestep)
        self.threads = max(1, threads)
        m = self.model
        w_in, w_out = self.sizes()
        nset, nget = sum(w_in[:5]), sum(w_out[:4])
        if m.na or mujoco.mj_stateSize(m, _SET) != nset or mujoco.mj_stateSize(m, _GET) != nget:
            raise ValueError("the C engine packs [time, qpos, qvel, warm start, ctrl]: a model with actuator "
                             "activations (na > 0) needs another layout")
        cut = np.cumsum((0,) + w_out)
        self.width_in, self.width_out = sum(w_in), sum(w_out)
        self._layout = (nset, nget, (nset, nset + 6), tuple(zip(cut[4:7], cut[5:8])))
        self._lock = threading.Lock()
        self._free: dict[int, queue.SimpleQueue] = {}

    def _acquire(self, n: int) -> _Batch:
        """A free Batch of n simulations, made if none is free."""
        with self._lock:
            free = self._free.setdefault(n, queue.SimpleQueue())
        try:
            return free.get_nowait()
        except queue.Empty:
            return _Batch(self.model, n, min(self.threads, n), self.hand)

    def _release(self, b: _Batch) -> None:
        self._free[b.n].put(b)

    def sizes(self) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """Widths of the packed input [time, qpos, qvel, warm start, ctrl, hand wrench, hand mass, active]
        and output [time, qpos, qvel, warm start, site_xpos, cvel, subtree_com] rows."""
        m = self.model
        return (1, m.nq, m.nv, m.nv, m.nu, 6, 1, 1), (1, m.nq, m.nv, m.nv, 3 * m.nsite, 6 * m.nbody, 3 * m.nbody)

    def __call__(self, packed: np.ndarray) -> np.ndarray:
        """Packed input rows (any leading shape) in, packed next states out, in the input's dtype.

        One array each way: pure_callback costs ~40 us per array argument on this CPU.
        """
        packed = np.asarray(packed)
        lead = packed.shape[:-1]
        n = math.prod(lead)
        flat = np.ascontiguousarray(packed.reshape(n, -1), dtype=np.float64)
        nset, nget, (force, mass), (site, cvel, com) = self._layout
        go = flat[:, -1] > 0.5  # active
        # a non-finite or huge input would make MuJoCo print a warning and reset the data: such an
        # item comes back non-finite without a step (|x| < 1e9 is False for NaN and inf too); an
        # inactive one comes back as it went in
        sane = (np.abs(flat[:, :-1]) < 1e9).all(axis=1)
        go &= sane
        every = bool(go.all())
        result = np.empty((n, self.width_out))
        b = self._acquire(n)
        try:
            b.state[:, :nset] = flat[:, :nset]  # rows not stepped are not read
            b.xfrc[:, self.hand] = flat[:, force:force + 6]
            b.body_mass[:, self.hand] = flat[:, mass]
            if every:
                b.batch.step()
            elif go.any():
                b.batch.step(np.flatnonzero(go))
            result[:, :nget] = b.state[:, :nget]
            result[:, site[0]:site[1]] = b.site_xpos.reshape(n, -1)
            result[:, cvel[0]:cvel[1]] = b.cvel.reshape(n, -1)
            result[:, com[0]:com[1]] = b.subtree_com.reshape(n, -1)
        finally:
            self._release(b)
        # a bad acceleration reset the simulation (and its time): its state comes back non-finite
        reset = np.abs(result[:, 0] - flat[:, 0] - self.dt) > 0.5 * self.dt
        if not every:
            reset &= go
            idle = ~go
            result[idle, :nget] = flat[idle, :nget]
            result[idle, nget:] = np.nan
            result[~sane, 1:1 + self.model.nq] = np.nan
        if reset.any():
            result[reset, 1:nget - self.model.nv] = np.nan
        return result.reshape(lead + (-1,)).astype(packed.dtype)


class _Batch:
    """A mujoco.batch.Batch of n simulations and the views of it the stepper writes and reads."""

    def __init__(self, model: mujoco.MjModel, n: int, threads: int, hand: int):
        self.n = n
        self.batch = mujoco_batch.Batch(model, n, threads)
        self.state = self.batch.state  # (n, nstate): mjSTATE_INTEGRATION rows, [time, qpos, qvel, warm start, ctrl, ...]
        self.xfrc = self.batch.bind("xfrc_applied")
        self.body_mass = self.batch.expand("body_mass")  # per simulation: each item's hand mass
        self.site_xpos = self.batch.bind("site_xpos")
        self.cvel = self.batch.bind("cvel")
        self.subtree_com = self.batch.bind("subtree_com")
        off, size = self.batch._component(_S.mjSTATE_CTRL)  # the rows' first components are _SET's
        if off + size != mujoco.mj_stateSize(model, _SET) or self.batch._component(_S.mjSTATE_TIME)[0] != 0:
            raise ValueError("mujoco.batch's state rows do not start with [time, qpos, qvel, warm start, ctrl]")


def c_stepper(robot: rb.Robot, threads: int | None = None) -> _Stepper:
    """The C engine's batch stepper alone: packed rows (c_pack's) in, packed next states (c_unpack's)
    out, in numpy, for a loop driven from the host (twmm_jax.c_loop); threads: default_threads()."""
    return _Stepper(robot, threads or default_threads())


def _c_state_arrays(d: mujoco.MjData) -> tuple:
    """A CState's fields of a MjData (copies)."""
    return (np.array(d.time), np.array(d.qpos), np.array(d.qvel), np.array(d.qacc_warmstart), np.array(d.site_xpos),
            np.array(d.cvel), np.array(d.subtree_com))


def c_pack(s: CState, ctrl: jax.Array, wrench: jax.Array, hand_mass: jax.Array, active=True) -> jax.Array:
    """The stepper's input row [time, qpos, qvel, warm start, ctrl, hand wrench, hand mass, active] of a state."""
    dt = s.qpos.dtype
    return jnp.concatenate([s.time[None], s.qpos, s.qvel, s.qacc_warmstart, ctrl.astype(dt), wrench.astype(dt),
                            jnp.asarray(hand_mass, dt)[None], jnp.asarray(active, dt)[None]])


def c_unpack(out: jax.Array, like: CState) -> CState:
    """The CState of a stepper's output row; `like` gives the fields' shapes."""
    widths = [int(np.prod(np.shape(f), dtype=int)) for f in like]
    cuts = np.cumsum([0] + widths)
    return CState(*[out[a:b].reshape(np.shape(f)) for f, a, b in zip(like, cuts[:-1], cuts[1:])])


def _c_engine(robot: rb.Robot, threads: int | None) -> Engine:
    stepper = _Stepper(robot, threads or default_threads())

    m0 = robot.mj_model
    shapes = ((), (m0.nq,), (m0.nv,), (m0.nv,), (m0.nsite, 3), (m0.nbody, 6), (m0.nbody, 3))

    def forward(qpos: np.ndarray, qvel: np.ndarray) -> tuple:
        """mj_forward of each (qpos, qvel) row: a CState's fields, in the inputs' dtype."""
        qpos, qvel = np.asarray(qpos), np.asarray(qvel)
        lead = qpos.shape[:-1]
        d = mujoco.MjData(m0)
        out = [np.empty(lead + s) for s in shapes]
        for idx in np.ndindex(*lead):
            d.qpos[:], d.qvel[:] = qpos[idx], qvel[idx]
            d.time = 0.0
            d.qacc_warmstart[:] = 0.0
            mujoco.mj_forward(m0, d)
            for o, value in zip(out, _c_state_arrays(d)):
                o[idx] = value
        return tuple(o.astype(qpos.dtype) for o in out)

    def rest(qpos, qvel=None) -> CState:
        qpos = jnp.asarray(qpos, jnp.result_type(float))
        qvel = jnp.zeros(m0.nv, qpos.dtype) if qvel is None else jnp.asarray(qvel, qpos.dtype)
        result = tuple(jax.ShapeDtypeStruct(s, qpos.dtype) for s in shapes)
        return CState(*jax.pure_callback(forward, result, qpos, qvel, vmap_method="broadcast_all"))

    n_out = sum(stepper.sizes()[1])

    def step(hand_mass: jax.Array, s: CState, ctrl: jax.Array, wrench: jax.Array, active=True) -> CState:
        packed = c_pack(s, ctrl, wrench, hand_mass, active)
        out = jax.pure_callback(stepper, jax.ShapeDtypeStruct((n_out,), s.qpos.dtype), packed,
                                vmap_method="broadcast_all")
        return c_unpack(out, s)

    return Engine("c", rest, human.hand_mass, step, False)


__all__ = ["CState", "ENGINES", "Engine", "c_pack", "c_stepper", "c_unpack", "data_at", "default_name", "default_threads", "make",
           "mjx_engine", "state_of", "warp_naconmax"]
