"""The robot: load the MJCF model once, name -> index maps, and what the controller senses.

The model file `assets/twmm.xml` is the single source of the robot's physical numbers; everything
else reads them off the loaded model.
"""
from __future__ import annotations

import copy
import functools
import pathlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from twmm_jax import kinematics

MODEL_PATH = pathlib.Path(__file__).parent / "assets" / "twmm.xml"
WHEELS = ("wheel_r", "wheel_l")
ARM = kinematics.ARM_JOINTS  # q1..q6
ACTUATED_ARM = ("q1", "q2", "q3", "q4")
ACTUATORS = WHEELS + ACTUATED_ARM  # the order of ctrl


class ModelError(ValueError):
    """The model file is missing or malformed."""


class Indices(NamedTuple):
    """Addresses into qpos / qvel / ctrl and ids of the named parts (static Python ints)."""

    root_qpos: int  # free joint: 3 position, then 4 quaternion
    root_qvel: int  # free joint: 3 linear (world), then 3 angular (body frame)
    wheel_qpos: tuple[int, int]
    wheel_qvel: tuple[int, int]
    arm_qpos: tuple[int, ...]  # q1..q6
    arm_qvel: tuple[int, ...]
    ctrl: dict  # actuator name -> ctrl index
    base_body: int
    ee_body: int
    cp_body: int  # link 3, which carries the control point
    hand_body: int  # the human's hand at the end-effector (its mass is the human model's)
    cp_site: int
    ee_site: int
    roll_site: int  # joint 6 on link 5's axis (the human model's view of the object's posture)
    top_site: int  # a point of link 5 above its axis
    wheel_geoms: tuple[int, int]


class Robot(NamedTuple):
    """The loaded model: MuJoCo's, MJX's, the kinematic geometry and the index maps."""

    mj_model: mujoco.MjModel
    mjx_model: mjx.Model
    geometry: kinematics.Geometry
    idx: Indices

    @property
    def dt(self) -> float:
        """Simulation timestep, s."""
        return float(self.mj_model.opt.timestep)


class Sensors(NamedTuple):
    """What the real robot measures: encoders and the body's IMU (all in rad, rad/s)."""

    q0: jax.Array  # body pitch (IMU)
    q0_dot: jax.Array  # body pitch rate (IMU gyro)
    phi: jax.Array  # heading (yaw) of the platform
    phi_dot: jax.Array
    wheel: jax.Array  # (2,) [right, left] wheel angles relative to the body (encoders)
    wheel_dot: jax.Array  # (2,)
    q: jax.Array  # (6,) q1..q6 (q5, q6 are the passive encoders)
    q_dot: jax.Array  # (6,)
    roll: jax.Array  # body roll about its own x axis (IMU; Z-Y-X Euler angles), read only by the RTOB's "roll" model


class Truth(NamedTuple):
    """Ground-truth quantities the controller may not use: for the human model and metrics."""

    base_pos: jax.Array  # (3,) axle midpoint in Sigma_W
    base_vel: jax.Array  # (3,)
    cp_pos: jax.Array  # (3,) control point in Sigma_W (joint 5)
    cp_vel: jax.Array  # (3,)
    ee_pos: jax.Array  # (3,) end-effector (handled point) in Sigma_W
    ee_vel: jax.Array  # (3,)
    obj_axis: jax.Array  # (3,) unit: the handled object's long axis (link 5: joint 6 -> handled point), Sigma_W
    obj_up: jax.Array  # (3,) unit: the object's own "up", perpendicular to obj_axis, Sigma_W
    obj_omega: jax.Array  # (3,) the object's (link 5's) angular velocity, Sigma_W, rad/s


def load_mj_model(path: str | pathlib.Path = MODEL_PATH) -> mujoco.MjModel:
    """Load an MJCF file; a missing or malformed file raises a one-line ModelError naming it."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ModelError(f"model file not found: {path}")
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except Exception as e:  # mujoco raises ValueError with a multi-line message
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ModelError(f"cannot load model file {path}: {first}") from None


def _indices(m: mujoco.MjModel) -> Indices:
    """Build the name -> index maps of a loaded model."""

    def obj(kind, name):
        i = mujoco.mj_name2id(m, kind, name)
        if i < 0:
            raise ModelError(f"model has no {kind.name[6:].lower()} named {name!r}")
        return int(i)

    J = mujoco.mjtObj.mjOBJ_JOINT
    jq = lambda n: int(m.jnt_qposadr[obj(J, n)])  # noqa: E731
    jv = lambda n: int(m.jnt_dofadr[obj(J, n)])  # noqa: E731
    return Indices(
        root_qpos=jq("root"),
        root_qvel=jv("root"),
        wheel_qpos=tuple(jq(n) for n in WHEELS),
        wheel_qvel=tuple(jv(n) for n in WHEELS),
        arm_qpos=tuple(jq(n) for n in ARM),
        arm_qvel=tuple(jv(n) for n in ARM),
        ctrl={n: obj(mujoco.mjtObj.mjOBJ_ACTUATOR, n) for n in ACTUATORS},
        base_body=obj(mujoco.mjtObj.mjOBJ_BODY, "link0"),
        ee_body=obj(mujoco.mjtObj.mjOBJ_BODY, "link5"),
        cp_body=obj(mujoco.mjtObj.mjOBJ_BODY, "link3"),
        hand_body=obj(mujoco.mjtObj.mjOBJ_BODY, "hand"),
        cp_site=obj(mujoco.mjtObj.mjOBJ_SITE, "control_point"),
        ee_site=obj(mujoco.mjtObj.mjOBJ_SITE, "end_effector"),
        roll_site=obj(mujoco.mjtObj.mjOBJ_SITE, "wrist_roll"),
        top_site=obj(mujoco.mjtObj.mjOBJ_SITE, "object_top"),
        wheel_geoms=tuple(obj(mujoco.mjtObj.mjOBJ_GEOM, n) for n in WHEELS),
    )


def from_mj_model(m: mujoco.MjModel) -> Robot:
    """Wrap a loaded MjModel (possibly edited) as a Robot."""
    idx = _indices(m)
    if tuple(idx.ctrl[n] for n in ACTUATORS) != tuple(range(len(ACTUATORS))):
        raise ModelError(f"actuators must be declared in the order {ACTUATORS}")
    return Robot(mj_model=m, mjx_model=mjx.put_model(m), geometry=kinematics.geometry_from_model(m), idx=idx)


# "modelled": the MJCF as written (torque limits, mu = 1); "ideal": what the paper's model assumes,
# no torque limit on any motor and rolling without slip (friction raised to the MJCF's custom
# number ideal_friction, on elliptic friction cones: pyramidal cones with mu >= 10 make the
# one-iteration Newton solver unstable within 0.2 s here).
VARIANTS = ("modelled", "ideal")


def with_variant(m: mujoco.MjModel, variant: str) -> mujoco.MjModel:
    """A copy of `m` as the named variant (see VARIANTS); an unknown name is a one-line error."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown robot variant {variant!r}; known: {', '.join(VARIANTS)}")
    m = copy.deepcopy(m)
    if variant == "ideal":
        i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_NUMERIC, "ideal_friction")
        if i < 0:
            raise ModelError("model has no custom numeric 'ideal_friction' (the ideal variant's friction)")
        mu = float(m.numeric_data[m.numeric_adr[i]])
        m.actuator_ctrllimited[:] = 0
        m.geom_friction[:, 0] = mu
        m.pair_friction[:, :2] = mu  # the two tangential directions of the floor-wheel pairs
        m.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    return m


@functools.lru_cache(maxsize=4)
def load(path: str | None = None, variant: str = "modelled") -> Robot:
    """Load the robot once per process (cached): MjModel, mjx.Model, geometry and indices.

    variant: 'modelled' (the MJCF as written) or 'ideal' (no torque limits, no slip); VARIANTS.
    """
    return from_mj_model(with_variant(load_mj_model(MODEL_PATH if path is None else path), variant))


def _quat_to_mat(q: jax.Array) -> jax.Array:
    """Rotation matrix of a unit (w, x, y, z) quaternion."""
    w, x, y, z = q
    return jnp.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def pitch_yaw(quat: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Body pitch q0 and heading phi of the free joint's quaternion (Z-Y-X Euler angles)."""
    r = _quat_to_mat(quat)
    q0 = jnp.arctan2(-r[2, 0], jnp.sqrt(r[2, 1] ** 2 + r[2, 2] ** 2))  # cos(q0) > 0: safe sqrt
    phi = jnp.arctan2(r[1, 0], r[0, 0])
    return q0, phi


def yaw_pitch_quat(phi: jax.Array | float, q0: jax.Array | float, roll: float = 0.0) -> np.ndarray:
    """Quaternion of Rz(phi) Ry(q0) Rx(roll), the free joint's orientation for a heading, a pitch and
    a roll (pitch_yaw's and Sensors.roll's Z-Y-X order)."""
    qz = np.array([np.cos(phi / 2), 0.0, 0.0, np.sin(phi / 2)])
    qy = np.array([np.cos(q0 / 2), 0.0, np.sin(q0 / 2), 0.0])
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, qz, qy)
    if roll:
        mujoco.mju_mulQuat(out, out.copy(), np.array([np.cos(roll / 2), np.sin(roll / 2), 0.0, 0.0]))
    return out


def sense(robot: Robot, d: mjx.Data) -> Sensors:
    """Read the robot's sensors (encoders, IMU) from MJX (or MuJoCo) data."""
    i = robot.idx
    qpos, qvel = jnp.array(d.qpos), jnp.array(d.qvel)  # copies (see mjx_data)
    quat = qpos[i.root_qpos + 3 : i.root_qpos + 7]
    q0, phi = pitch_yaw(quat)
    omega_body = qvel[i.root_qvel + 3 : i.root_qvel + 6]
    r = _quat_to_mat(quat)
    at = lambda x, idx: jnp.stack([x[k] for k in idx])  # noqa: E731  (static slices, not a gather)
    return Sensors(
        q0=q0,
        q0_dot=omega_body[1],
        phi=phi,
        phi_dot=r[2, 0] * omega_body[0] + r[2, 1] * omega_body[1] + r[2, 2] * omega_body[2],  # z of R w
        wheel=at(qpos, i.wheel_qpos),
        wheel_dot=at(qvel, i.wheel_qvel),
        q=at(qpos, i.arm_qpos),
        q_dot=at(qvel, i.arm_qvel),
        roll=jnp.arctan2(r[2, 1], r[2, 2]),
    )


def truth(robot: Robot, d: mjx.Data) -> Truth:
    """Ground truth for the human model and the metrics: positions and velocities in Sigma_W."""
    i = robot.idx
    qvel = jnp.asarray(d.qvel)
    site_xpos = jnp.asarray(d.site_xpos)
    ee, cp = site_xpos[i.ee_site], site_xpos[i.cp_site]
    # site velocities from their bodies' spatial velocities (rot, lin) about the COM of the tree
    cvel = jnp.asarray(d.cvel)
    com = jnp.asarray(d.subtree_com)[i.base_body]
    velocity = lambda body, p: cvel[body, 3:] + jnp.cross(cvel[body, :3], p - com)  # noqa: E731
    unit = lambda v: v / jnp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])  # noqa: E731
    return Truth(
        base_pos=jnp.asarray(d.qpos)[i.root_qpos : i.root_qpos + 3],
        base_vel=qvel[i.root_qvel : i.root_qvel + 3],
        cp_pos=cp,
        cp_vel=velocity(i.cp_body, cp),
        ee_pos=ee,
        ee_vel=velocity(i.ee_body, ee),
        obj_axis=unit(ee - site_xpos[i.roll_site]),
        obj_up=unit(site_xpos[i.top_site] - ee),
        obj_omega=cvel[i.ee_body, :3],
    )


def chain_angles(s: Sensors) -> jax.Array:
    """The kinematic chain's angles [q0, q1..q6] from the sensors."""
    return jnp.concatenate([s.q0[None], s.q])


def chain_rates(s: Sensors) -> jax.Array:
    """The chain's rates [q0', q1'..q6']."""
    return jnp.concatenate([s.q0_dot[None], s.q_dot])


def _level(q_arm: jax.Array, q0: jax.Array) -> jax.Array:
    """q_arm with q4 set so that the 3rd link is horizontal at body pitch q0 (eq. 24)."""
    return q_arm.at[3].set(-(q0 + q_arm[1] + q_arm[2]))


def balanced_pitch(geom: kinematics.Geometry, q_arm: jax.Array, payload_mass: jax.Array | float = 0.0) -> jax.Array:
    """The body pitch q0 that balances the robot with q4 levelling the 3rd link (q_arm's own q4 is
    replaced): the fixed point of kinematics.balance_pitch and _level, 50 iterations from q0 = 0
    (it contracts fast: q4 moves the COG little). Pure JAX, for jit and vmap."""
    def iterate(_, q0):
        return kinematics.balance_pitch(geom, _level(q_arm, q0), payload_mass)

    return jax.lax.fori_loop(0, 50, iterate, jnp.zeros((), q_arm.dtype))


# compiled once: called eagerly, the 50 iterations dispatch each of balance_pitch's ops one by one
# (about 3.5 s a call on the 2-core CPU, paid by every closed loop built: rest_qpos_fn calls it twice)
_balanced_pitch_jit = jax.jit(balanced_pitch)


def rest_qpos(robot: Robot, *, pitch: float | None = None, phi: float = 0.0, payload_mass: float = 0.0) -> np.ndarray:
    """qpos of the 'rest' keyframe, balanced, with the 3rd link horizontal, heading phi.

    The body's pitch is the balancing one (or `pitch`), and q4 is set so that
    theta_3rd = q0 + q2 + q3 + q4 = 0 (eq. 24); the two are solved together by fixed point.
    payload_mass: a mass (kg) hanging at the end-effector that the balance accounts for.
    """
    m = robot.mj_model
    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "rest")
    qpos = np.array(m.key_qpos[key])
    i = robot.idx
    q_arm = np.array(qpos[list(i.arm_qpos)])
    q0 = pitch if pitch is not None else float(
        _balanced_pitch_jit(robot.geometry, jnp.asarray(q_arm), jnp.asarray(payload_mass, jnp.result_type(float))))
    q_arm[3] = -(q0 + q_arm[1] + q_arm[2])
    qpos[list(i.arm_qpos)] = q_arm
    qpos[i.root_qpos + 3 : i.root_qpos + 7] = yaw_pitch_quat(phi, q0)
    qpos[i.root_qpos + 2] = _settled_height(robot, qpos, payload_mass)
    return qpos


# payload masses (kg) between which rest_qpos_fn interpolates the settled height (linear: the soft
# contacts' penetration grows with the weight they carry)
_HEIGHT_MASSES = (0.0, 3.0)


def rest_qpos_fn(robot: Robot):
    """rest_qpos as a pure JAX function of the payload mass (kg), for a start balanced with each
    scenario's object under jit and vmap: the same fixed point for the pitch and q4, the same
    quaternion, and the settled height interpolated between two of _settled_height's bisections."""
    m = robot.mj_model
    key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "rest")
    base = np.array(m.key_qpos[key])
    i = robot.idx
    arm = list(i.arm_qpos)
    heights = [float(rest_qpos(robot, payload_mass=p)[i.root_qpos + 2]) for p in _HEIGHT_MASSES]
    slope = (heights[1] - heights[0]) / (_HEIGHT_MASSES[1] - _HEIGHT_MASSES[0])
    geom = robot.geometry

    def qpos_of(payload_mass: jax.Array) -> jax.Array:
        dtype = jnp.result_type(float)
        q_key = jnp.asarray(base[arm], dtype)
        q0 = balanced_pitch(geom, q_key, payload_mass)
        q_arm = _level(q_key, q0)
        quat = jnp.stack([jnp.cos(q0 / 2), 0.0 * q0, jnp.sin(q0 / 2), 0.0 * q0])  # Ry(q0), heading 0
        qpos = jnp.asarray(base, dtype).at[jnp.array(arm)].set(q_arm)
        qpos = qpos.at[i.root_qpos + 3 : i.root_qpos + 7].set(quat)
        return qpos.at[i.root_qpos + 2].set(heights[0] + slope * (payload_mass - _HEIGHT_MASSES[0]))

    return qpos_of


def _settled_height(robot: Robot, qpos: np.ndarray, payload_mass: float) -> float:
    """Axle height at which the floor's soft contacts carry the robot (no vertical acceleration).

    MuJoCo's contacts are soft: at zero penetration they push nothing, and a robot placed there
    starts in free fall. Bisection on mj_forward's vertical acceleration, the arm held against
    gravity and the payload hanging at the end-effector.
    """
    m = robot.mj_model
    i = robot.idx
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    r = float(robot.geometry.wheel_radius)
    lo, hi = r - 0.01, r
    weight = np.array([0.0, 0.0, -payload_mass * float(robot.geometry.gravity)])
    for _ in range(50):
        d.qpos[i.root_qpos + 2] = 0.5 * (lo + hi)
        mujoco.mj_kinematics(m, d)
        d.xfrc_applied[:] = 0.0
        d.xfrc_applied[i.ee_body, :3] = weight
        d.xfrc_applied[i.ee_body, 3:] = np.cross(d.site_xpos[i.ee_site] - d.xipos[i.ee_body], weight)
        mujoco.mj_forward(m, d)
        d.ctrl[2:] = d.qfrc_bias[list(i.arm_qvel[:4])]
        mujoco.mj_forward(m, d)
        if d.qacc[i.root_qvel + 2] > 0:
            lo = d.qpos[i.root_qpos + 2]
        else:
            hi = d.qpos[i.root_qpos + 2]
    return float(0.5 * (lo + hi))


_forward = jax.jit(mjx.forward)


def mjx_data(robot: Robot, qpos: jax.Array, qvel: jax.Array | None = None) -> mjx.Data:
    """mjx.Data at (qpos, qvel) after mjx.forward, jit- and vmap-able.

    Going through mjx.forward also settles the integer dtypes of the contact fields, which
    mjx.put_data and mjx.step otherwise give differently under float64 (a lax.scan carry must not
    change type).
    """
    m = robot.mjx_model
    d = mjx.make_data(m)
    qvel = jnp.zeros(m.nv, d.qvel.dtype) if qvel is None else qvel
    # jnp.array copies: jnp.asarray of a live MjData view can alias its memory on the CPU.
    # jitted: called eagerly, mjx.forward compiles each of its ~1000 primitives on its own (25 s here)
    return _forward(m, d.replace(qpos=jnp.array(qpos, d.qpos.dtype), qvel=jnp.array(qvel, d.qvel.dtype)))
