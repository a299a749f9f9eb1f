"""Kinematics of the two-wheels driven mobile manipulator, eqs. (3)-(19) and (25)-(33).

Everything here is a pure JAX function of a `Geometry` (numbers read once off the MJCF model by
`geometry_from_model`) and joint angles. Positions are in the robot frame Sigma_R: origin at the
wheel-axle midpoint, x along the heading, z up, no pitch (the body's pitch q0 is joint 0 of the
chain, eq. 2).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# The kinematic chain, in order: q0 (the body's passive pitch about the axle), then q1..q6.
CHAIN_JOINTS = ("q0", "q1", "q2", "q3", "q4", "q5", "q6")
ARM_JOINTS = CHAIN_JOINTS[1:]
# The bodies whose frames follow each chain joint, and the chain index that sets each frame.
LINK_BODIES = ("link0", "link1", "link2", "link3", "link4", "link5")
LINK_FRAME = (0, 2, 3, 4, 5, 6)  # link1 carries two joints (q1 yaw, q2 pitch)
_Q0_AXIS = (0.0, 1.0, 0.0)  # the body pitches about the axle, +y


class Geometry(NamedTuple):
    """Numbers of the robot read off the MJCF model (never copied); a pytree of arrays."""

    joint_pos: jax.Array  # (7, 3) offset of each chain joint from the previous frame, m
    joint_rot: jax.Array  # (7, 3, 3) rotation of that offset
    joint_axis: jax.Array  # (7, 3) joint axis in its own frame
    cp_offset: jax.Array  # (3,) control point (tip of the 3rd link) in link3's frame, m
    ee_offset: jax.Array  # (3,) end-effector in link5's frame, m
    link_mass: jax.Array  # (6,) masses of links 0..5, kg (Table III)
    link_com: jax.Array  # (6, 3) centre of mass of each link in its frame, m
    link_inertia: jax.Array  # (6, 3, 3) inertia about the COM in the link frame, kg m^2
    wheel_radius: jax.Array  # R, m
    tread: jax.Array  # W, m
    wheel_mass: jax.Array  # mass of one wheel, kg
    wheel_inertia: jax.Array  # one wheel's inertia about its axle, kg m^2
    gravity: jax.Array  # magnitude of gravity, m/s^2


class Pendulum(NamedTuple):
    """The simplified double inverted pendulum of eq. (20), coordinates [theta_r, theta_l, q0, q_G]."""

    mass: jax.Array  # (4, 4) M'
    gravity: jax.Array  # (4,) g'


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a MuJoCo (w, x, y, z) quaternion (numpy, load time only)."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def geometry_from_model(m) -> Geometry:
    """Read the chain, masses and wheel numbers off a loaded `mujoco.MjModel`."""
    import mujoco  # load time only

    def jid(name):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)

    def bid(name):
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)

    pos, rot, axis = [np.zeros(3)], [np.eye(3)], [np.array(_Q0_AXIS)]
    for name in ARM_JOINTS:
        j = jid(name)
        b = m.jnt_bodyid[j]
        if np.any(m.jnt_pos[j] != 0):
            raise ValueError(f"joint {name}: the chain assumes joints at their body's origin")
        first = m.body_jntadr[b] == j
        pos.append(np.array(m.body_pos[b]) if first else np.zeros(3))
        rot.append(_quat_to_mat(np.array(m.body_quat[b])) if first else np.eye(3))
        axis.append(np.array(m.jnt_axis[j]))

    def site_offset(name):
        s = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
        return np.array(m.site_pos[s])

    links = [bid(n) for n in LINK_BODIES]
    inertia = []
    for b in links:
        r = _quat_to_mat(np.array(m.body_iquat[b]))
        inertia.append(r @ np.diag(m.body_inertia[b]) @ r.T)
    wheel = bid("wheel_r")
    wheel_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "wheel_r")
    wheel_axis_dof = m.jnt_dofadr[jid("wheel_r")]
    left = bid("wheel_l")
    f = jnp.asarray
    return Geometry(
        joint_pos=f(np.stack(pos)),
        joint_rot=f(np.stack(rot)),
        joint_axis=f(np.stack(axis)),
        cp_offset=f(site_offset("control_point")),
        ee_offset=f(site_offset("end_effector")),
        link_mass=f(np.array([m.body_mass[b] for b in links])),
        link_com=f(np.stack([m.body_ipos[b] for b in links])),
        link_inertia=f(np.stack(inertia)),
        wheel_radius=f(m.geom_size[wheel_geom][0]),
        tread=f(m.body_pos[left][1] - m.body_pos[wheel][1]),
        wheel_mass=f(m.body_mass[wheel]),
        # the axle inertia seen by the wheel's hinge, armature included
        wheel_inertia=f(m.body_inertia[wheel][1] + m.dof_armature[wheel_axis_dof]),
        gravity=f(np.linalg.norm(m.opt.gravity)),
    )


# the cross-product matrix [a]x_ij = sum_k _SKEW[i, j, k] a_k (minus the Levi-Civita symbol)
_SKEW = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):  # [a]x_ij = -a_k, [a]x_ji = a_k, (i, j, k) cyclic
    _SKEW[_i, _j, _k], _SKEW[_j, _i, _k] = -1.0, 1.0
del _i, _j, _k


def _axis_rotation(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rotation by `angle` about a unit `axis` (Rodrigues)."""
    # a product with a constant tensor, not jnp.array of the axis' entries: the same numbers (each
    # entry is one of +-a_k plus exact zeros) in one fused op, traced in a fraction of the time
    k = (jnp.asarray(_SKEW, angle.dtype) * axis.astype(angle.dtype)).sum(-1)
    return jnp.eye(3, dtype=angle.dtype) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


# jitted: the controller's step calls it 39 times; its jaxpr is traced once and reused inside a
# trace (compiled into the caller's program as before: benchmarks/NOTES.md, 10)
@jax.jit
def joint_frames(geom: Geometry, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Frames after each chain joint in Sigma_R, eq. (3).

    Args:
      geom: the robot's geometry.
      q: (7,) joint angles [q0, q1, ..., q6], rad.

    Returns:
      rot (7, 3, 3) and pos (7, 3): orientation and origin of the frame after joint i.
    """
    rots, poss = [], []
    r, p = jnp.eye(3, dtype=q.dtype), jnp.zeros(3, dtype=q.dtype)
    for i in range(len(CHAIN_JOINTS)):
        p = p + r @ geom.joint_pos[i]
        r = r @ geom.joint_rot[i] @ _axis_rotation(geom.joint_axis[i], q[i])
        rots.append(r)
        poss.append(p)
    return jnp.stack(rots), jnp.stack(poss)


def control_point(geom: Geometry, q: jax.Array) -> jax.Array:
    """Position of the tip of the 3rd link, R x_3rd = f(q_m), eqs. (1), (3). q: (7,) or (5,)."""
    q = _full(q)
    rot, pos = joint_frames(geom, q)
    return pos[4] + rot[4] @ geom.cp_offset


def end_effector(geom: Geometry, q: jax.Array) -> jax.Array:
    """Position of the end-effector (the handled point) in Sigma_R. q: (7,)."""
    rot, pos = joint_frames(geom, q)
    return pos[6] + rot[6] @ geom.ee_offset


def _full(q: jax.Array) -> jax.Array:
    """Pad q_m = [q0..q4] (eq. 2) with q5 = q6 = 0 (they do not move the control point)."""
    if q.shape[0] == 5:
        return jnp.concatenate([q, jnp.zeros(2, q.dtype)])
    return q


def jacobian_m(geom: Geometry, q: jax.Array) -> jax.Array:
    """J_m of eqs. (4)-(6): column i is z_i x (p_5 - p_i), over q_m = [q0..q4]. Returns (3, 5)."""
    q = _full(q)
    rot, pos = joint_frames(geom, q)
    p5 = pos[4] + rot[4] @ geom.cp_offset
    z = jnp.einsum("iab,ib->ia", rot[:5], geom.joint_axis[:5])
    return jnp.cross(z, p5 - pos[:5]).T


def jacobian_m_dot_qdot(geom: Geometry, q: jax.Array, qd: jax.Array) -> jax.Array:
    """The velocity-product term J_m'(q, q') q' of the control point's acceleration (eq. 7)."""

    q, qd = _full(q), _full(qd)

    def velocity(qq):
        return jacobian_m(geom, qq) @ qd[:5]

    return jax.jvp(velocity, (q,), (qd,))[1]


def weighted_pinv(jac: jax.Array, weight: jax.Array) -> jax.Array:
    """J_W^+ = W^-1 J^T (J W^-1 J^T)^-1, eq. (8); `weight` is the diagonal of W."""
    w_inv_jt = jac.T / weight[:, None]
    return w_inv_jt @ jnp.linalg.inv(jac @ w_inv_jt)


def ik_acceleration(
    jac: jax.Array, jdot_qdot: jax.Array, xdd_ref: jax.Array, qdd_null: jax.Array, weight: jax.Array
) -> jax.Array:
    """Acceleration-level inverse kinematics with a null-space term, eq. (7).

    q''_ref = J_W^+ (x''_ref - J' q') + (I - J_W^+ J) q''_null.
    """
    pinv = weighted_pinv(jac, weight)
    null = jnp.eye(jac.shape[1], dtype=jac.dtype) - pinv @ jac
    return pinv @ (xdd_ref - jdot_qdot) + null @ qdd_null


def platform_velocity(geom: Geometry, wheel_rates: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Translational velocity v_p and yaw rate phi' from [theta_r', theta_l'], eqs. (13), (15)."""
    r, w = geom.wheel_radius, geom.tread
    v = 0.5 * r * (wheel_rates[0] + wheel_rates[1])
    phi_dot = r / w * (wheel_rates[0] - wheel_rates[1])
    return v, phi_dot


def wheel_rates_for(geom: Geometry, v: jax.Array, phi_dot: jax.Array) -> jax.Array:
    """Wheel rates [theta_r', theta_l'] giving v_p and phi', eqs. (10), (11)."""
    r, w = geom.wheel_radius, geom.tread
    return jnp.stack([(v + 0.5 * w * phi_dot) / r, (v - 0.5 * w * phi_dot) / r])


def nonholonomic_residual(xdot: jax.Array, ydot: jax.Array, phi: jax.Array) -> jax.Array:
    """Lateral velocity -x' sin(phi) + y' cos(phi), zero for wheels that do not slip (II-A-3)."""
    return -xdot * jnp.sin(phi) + ydot * jnp.cos(phi)


def link_coms(geom: Geometry, q: jax.Array) -> jax.Array:
    """Centres of mass of links 0..5 in Sigma_R. Returns (6, 3)."""
    rot, pos = joint_frames(geom, q)
    idx = jnp.array(LINK_FRAME)
    return pos[idx] + jnp.einsum("iab,ib->ia", rot[idx], geom.link_com)


def _chain_mask() -> np.ndarray:
    """(6, 7): 1 where chain joint j moves link i (j at or before the joint that sets i's frame)."""
    frame = np.array(LINK_FRAME)
    return (np.arange(len(CHAIN_JOINTS))[None, :] <= frame[:, None]).astype(float)


def link_com_jacobian(geom: Geometry, q: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Geometric Jacobians of the links' centres of mass over [q0..q6] (eqs. 5, 6 for every link):
    column j of link i is z_j x (com_i - p_j) where joint j moves link i, else 0.

    Returns (coms (6, 3), jac (6, 3, 7), axes (7, 3)): in Sigma_R, the same as jax.jacfwd(link_coms)
    at a fraction of its cost.
    """
    rot, pos = joint_frames(geom, q)
    idx = jnp.array(LINK_FRAME)
    coms = pos[idx] + jnp.einsum("iab,ib->ia", rot[idx], geom.link_com)
    z = jnp.einsum("iab,ib->ia", rot, geom.joint_axis)  # (7, 3) joint axes in Sigma_R
    lever = coms[:, None, :] - pos[None, :, :]  # (6, 7, 3)
    cols = jnp.cross(jnp.broadcast_to(z, lever.shape), lever)  # (6, 7, 3)
    jac = jnp.swapaxes(cols * jnp.asarray(_chain_mask(), q.dtype)[:, :, None], 1, 2)  # (6, 3, 7)
    return coms, jac, z


def manipulator_cog(geom: Geometry, q: jax.Array) -> jax.Array:
    """COG of the manipulator (links 1..5), eq. (17), in Sigma_R.

    The paper puts each mass at its link's tip; here each link's mass sits at its real centre of
    mass read off the model, so that the pendulum model matches the simulated body.
    """
    coms = link_coms(geom, q)[1:]
    m = geom.link_mass[1:]
    return (m[:, None] * coms).sum(0) / m.sum()


def second_pendulum(geom: Geometry, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Length l_G and joint angle q_G of the second pendulum, eqs. (18), (19).

    Eq. (19) writes q_G with acos, which loses the sign and has an infinite derivative at 0;
    atan2 of the same two legs is equal for a forward COG, signed, and smooth.
    """
    xg = manipulator_cog(geom, q)
    l0 = geom.joint_pos[1][2]  # the shoulder's height on the body: l0
    dx = xg[0] - l0 * jnp.sin(q[0])
    dz = xg[2] - l0 * jnp.cos(q[0])
    l_g = jnp.sqrt(dx * dx + dz * dz)  # > 0: the arm's COG is never at the shoulder
    q_g = jnp.arctan2(dx, dz) - q[0]
    return l_g, q_g


def manipulator_inertia(geom: Geometry, q: jax.Array) -> jax.Array:
    """Sagittal (about y) inertia of links 1..5 about their joint COG, kg m^2.

    An addition to the paper's point-mass second pendulum: the arm's own rotational inertia.
    """
    rot, _ = joint_frames(geom, q)
    r = rot[jnp.array(LINK_FRAME[1:])]
    iyy = jnp.einsum("ia,iab,ib->i", r[:, 1, :], geom.link_inertia[1:], r[:, 1, :])
    d = link_coms(geom, q)[1:] - manipulator_cog(geom, q)
    return (iyy + geom.link_mass[1:] * (d[:, 0] ** 2 + d[:, 2] ** 2)).sum()


def pendulum_model(
    geom: Geometry, q0: jax.Array, q_g: jax.Array, l_g: jax.Array, i_g: jax.Array | float = 0.0
) -> Pendulum:
    """M' and g' of the simplified double inverted pendulum, eq. (20).

    Derived from the Lagrangian of two wheels, the body pendulum (link 0: its mass, COM and
    inertia off the model) and the arm as a second pendulum of mass sum(m_i), length l_G and
    inertia i_g about its COG, in the sagittal plane. Wheel angles are absolute (relative to
    gravity), so x = R (theta_r + theta_l) / 2. Evaluated at (q0, q_G); at q0 = q_G = 0 it is the
    paper's linearised model (20). g' keeps the sines, which (20) linearises.
    """
    g = geom.gravity
    r = geom.wheel_radius
    m0, c0 = geom.link_mass[0], geom.link_com[0][2]
    i0 = geom.link_inertia[0][1, 1]
    mg = geom.link_mass[1:].sum()
    l0 = geom.joint_pos[1][2]
    mw, iw = geom.wheel_mass, geom.wheel_inertia
    dtype = jnp.result_type(q0, float)

    # T = 1/2 u^T M' u over u = [theta_r', theta_l', q0', qG'] (a quadratic form: M' in closed form),
    # x' = R (theta_r' + theta_l') / 2, the body's COM and the arm's COG moving with x', q0', qG'
    a1, a2 = q0, q0 + q_g
    c1, s1, c2, s2 = jnp.cos(a1), jnp.sin(a1), jnp.cos(a2), jnp.sin(a2)
    half = 0.5 * r
    e = jnp.stack([half, half, 0.0 * half, 0.0 * half]).astype(dtype)  # x' = e . u
    zero1 = jnp.zeros((), dtype)
    a0 = jnp.stack([e + jnp.stack([zero1, zero1, c0 * c1, zero1]), jnp.stack([zero1, zero1, -c0 * s1, zero1])])
    ag = jnp.stack([e + jnp.stack([zero1, zero1, l0 * c1 + l_g * c2, l_g * c2]),
                    jnp.stack([zero1, zero1, -(l0 * s1 + l_g * s2), -l_g * s2])])
    f = jnp.array([0.0, 0.0, 1.0, 1.0], dtype)
    mass = (2 * mw * jnp.outer(e, e) + iw * jnp.diag(jnp.array([1.0, 1.0, 0.0, 0.0], dtype)) + m0 * a0.T @ a0
            + i0 * jnp.diag(jnp.array([0.0, 0.0, 1.0, 0.0], dtype)) + mg * ag.T @ ag + i_g * jnp.outer(f, f))
    # g' = dU/d[theta_r, theta_l, q0, qG] of U = g (m0 c0 cos a1 + mg (l0 cos a1 + l_G cos a2))
    grav = jnp.stack([zero1, zero1, -g * (m0 * c0 * s1 + mg * (l0 * s1 + l_g * s2)), -g * mg * l_g * s2])
    return Pendulum(mass=mass, gravity=grav)


def balance_pitch(geom: Geometry, q_arm: jax.Array, payload_mass: jax.Array | float = 0.0) -> jax.Array:
    """Body pitch q0 that puts the COM of body, arm and a payload at the end-effector over the axle.

    Rotating the rigid body+arm by q0 about the axle moves its COM's x to X cos q0 + Z sin q0,
    (X, Z) the mass-weighted COM at q0 = 0, so the balance is q0 = atan2(-X, Z) in closed form.
    """
    q = jnp.concatenate([jnp.zeros(1, q_arm.dtype), q_arm])
    moment = (geom.link_mass[:, None] * link_coms(geom, q)).sum(0)
    moment = moment + payload_mass * end_effector(geom, q)
    return jnp.arctan2(-moment[0], moment[2])


def horizontal_arm(geom: Geometry, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """L1 (shoulder yaw axis to joint 5) and L2 (joint 5 to the handled point), horizontal, Fig. 6."""
    rot, pos = joint_frames(geom, q)
    cp = pos[4] + rot[4] @ geom.cp_offset
    ee = pos[6] + rot[6] @ geom.ee_offset
    l1 = planar_norm(cp - pos[1])
    l2 = planar_norm(ee - cp)
    return l1, l2


def planar_norm(v: jax.Array) -> jax.Array:
    """Horizontal length of v, with a safe gradient at zero (MJX math.norm style)."""
    s = v[0] ** 2 + v[1] ** 2
    safe = jnp.where(s > 0, s, 1.0)
    return jnp.where(s > 0, jnp.sqrt(safe), 0.0)


def handled_point_sc(l1: jax.Array, l2: jax.Array, q1: jax.Array, q5: jax.Array) -> tuple[jax.Array, jax.Array]:
    """S and C of eqs. (29)-(32): lateral and forward position of the handled point."""
    s = l1 * jnp.sin(q1) + l2 * jnp.sin(q1 - q5)
    c = l1 * jnp.cos(q1) + l2 * jnp.cos(q1 - q5)
    return s, c


def config_jacobian(geom: Geometry, l1, l2, q1, q5) -> jax.Array:
    """J' of eqs. (25)-(32): end-effector velocity [along, across] the heading per wheel rate."""
    r, w = geom.wheel_radius, geom.tread
    s, c = handled_point_sc(l1, l2, q1, q5)
    return jnp.array(
        [[r / 2 - r / w * s, r / 2 + r / w * s], [r / w * c, -r / w * c]],
    )


# The two readings of eq. (33). The extracted paper prints V = det(J' J'^T) (eq. 33 and Fig. 7's
# caption); Yoshikawa's manipulability is its square root. det(J' J'^T) = (R^2/W)^2 C^2 here, so
# the readings differ by a factor (R^2/W)|C| ~ 0.05 and so does the meaning of K_p^phi (eq. 34).
MANIPULABILITY_READINGS = ("det", "sqrt")


def manipulability(geom: Geometry, l1, l2, q1, q5, reading: str = "det") -> jax.Array:
    """V(q1, q5) of eq. (33) in closed form: 'det' = det(J' J'^T) = (R^2/W)^2 C^2 (as printed), or
    'sqrt' = sqrt(det(J' J'^T)) = (R^2/W) |C| (Yoshikawa's measure)."""
    _, c = handled_point_sc(l1, l2, q1, q5)
    a = geom.wheel_radius**2 / geom.tread
    if reading == "det":
        return (a * c) ** 2
    if reading == "sqrt":
        return a * jnp.abs(c)  # d|C|/dC = sign(C): 0, finite, at C = 0
    raise ValueError(f"unknown manipulability reading {reading!r}; known: {', '.join(MANIPULABILITY_READINGS)}")


def manipulability_grad_q5(geom: Geometry, l1, l2, q1, q5, reading: str = "det") -> jax.Array:
    """dV/dq5 in closed form, used by eq. (34): dC/dq5 = L2 sin(q1 - q5), times 2 (R^2/W)^2 C ('det')
    or (R^2/W) sign(C) ('sqrt')."""
    _, c = handled_point_sc(l1, l2, q1, q5)
    a = geom.wheel_radius**2 / geom.tread
    dc = l2 * jnp.sin(q1 - q5)
    if reading == "det":
        return 2.0 * a**2 * c * dc
    if reading == "sqrt":
        return a * jnp.sign(c) * dc
    raise ValueError(f"unknown manipulability reading {reading!r}; known: {', '.join(MANIPULABILITY_READINGS)}")


def chain_mass_matrix(geom: Geometry, q: jax.Array) -> jax.Array:
    """Inertia (9, 9) of links 0..5 over [x_p, phi, q0..q6]: the axle's travel along the heading,
    the platform's turn about the vertical through the axle, then the chain:
    sum_i m_i Jv_i^T Jv_i + Jw_i^T I_i Jw_i (the wheels excluded).
    """
    rot, _ = joint_frames(geom, q)
    coms, jv_q, z = link_com_jacobian(geom, q)  # (6, 3), (6, 3, 7), (7, 3)
    ex = jnp.array([1.0, 0.0, 0.0], q.dtype)
    ez = jnp.array([0.0, 0.0, 1.0], q.dtype)
    jv_x = jnp.broadcast_to(ex, coms.shape)
    jv_phi = jnp.cross(ez, coms)
    jv = jnp.concatenate([jv_x[:, :, None], jv_phi[:, :, None], jv_q], axis=2)  # (6, 3, 9)
    frame = np.array(LINK_FRAME)
    jw_q = jnp.einsum("ij,ja->iaj", jnp.asarray(_chain_mask(), q.dtype), z)  # (6, 3, 7)
    jw_phi = jnp.broadcast_to(ez, coms.shape)[:, :, None]
    jw = jnp.concatenate([jnp.zeros_like(jw_phi), jw_phi, jw_q], axis=2)  # translation does not turn
    r = rot[frame]
    inertia = jnp.einsum("iab,ibc,idc->iad", r, geom.link_inertia, r)  # in Sigma_R
    return jnp.einsum("i,iaj,iak->jk", geom.link_mass, jv, jv) + jnp.einsum("iaj,iab,ibk->jk", jw, inertia, jw)


def kinetic_q_gradient(geom: Geometry, q: jax.Array, v: jax.Array) -> jax.Array:
    """dT/dq (7,) of T = 1/2 v^T M(q) v (chain_mass_matrix, v over [x_p, phi, q0..q6]) at fixed v,
    in closed form: moving joint k turns everything after it rigidly about z_k, so each link's COM
    moves by z_k x (c_i - p_k), every axis and lever after k by z_k x (.), and its inertia by
    [z_k]x I - I [z_k]x. The same as jax.grad of the kinetic energy, at a fraction of its cost."""
    rot, pos = joint_frames(geom, q)
    coms, jac, z = link_com_jacobian(geom, q)  # (6, 3), (6, 3, 7), (7, 3)
    mask = jnp.asarray(_chain_mask(), q.dtype)  # (6, 7): joint k moves link i
    after = jnp.asarray(np.triu(np.ones((7, 7)), 1), q.dtype)  # after[k, j] = 1 for j > k
    vx, vphi, qd = v[0], v[1], v[2:]
    ez = jnp.array([0.0, 0.0, 1.0], q.dtype)
    frame = np.array(LINK_FRAME)
    inertia = jnp.einsum("iab,ibc,idc->iad", rot[frame], geom.link_inertia, rot[frame])  # (6, 3, 3)
    # velocities of the COMs and the links
    vel = vx * jnp.array([1.0, 0.0, 0.0], q.dtype) + vphi * jnp.cross(ez, coms) + jnp.einsum("iaj,j->ia", jac, qd)
    omega = vphi * ez + jnp.einsum("ij,ja,j->ia", mask, z, qd)  # (6, 3)
    dcom = jnp.swapaxes(jac, 1, 2)  # (6, 7, 3): d c_i / d q_k
    # d vel_i / d q_k: the phi column, columns j <= k (z_j x dc_i), columns j > k (rigidly turned)
    lever = coms[:, None, :] - pos[None, :, :]  # (6, 7, 3): c_i - p_j
    zxl = jnp.cross(jnp.broadcast_to(z, lever.shape), lever)  # z_j x (c_i - p_j)
    turned = jnp.cross(z[None, :, None, :], zxl[:, None, :, :])  # (6, k, j, 3): z_k x (z_j x (c_i - p_j))
    upstream = jnp.cross(z[None, None, :, :], dcom[:, :, None, :])  # (6, k, j, 3): z_j x dc_i(k)
    w_col = mask[:, None, :] * qd[None, None, :]  # (6, 1, j): q_j' where joint j moves link i
    dvel = (vphi * jnp.cross(jnp.broadcast_to(ez, dcom.shape), dcom)
            + jnp.einsum("ikja,ikj->ika", turned, w_col * after[None]) + jnp.einsum("ikja,ikj->ika", upstream, w_col * (1.0 - after[None])))
    # d omega_i / d q_k = sum_{j > k} q_j' z_k x z_j (where j moves link i)
    zxz = jnp.cross(z[:, None, :], z[None, :, :])  # (k, j, 3)
    domega = jnp.einsum("kja,ikj->ika", zxz, w_col * after[None])  # (6, 7, 3)
    i_omega = jnp.einsum("iab,ib->ia", inertia, omega)
    dinertia_term = jnp.einsum("ka,ia->ik", z, jnp.cross(i_omega, omega))  # 1/2 w^T ([z_k]x I - I [z_k]x) w
    per_link = (geom.link_mass[:, None] * jnp.einsum("ia,ika->ik", vel, dvel) + jnp.einsum("ia,ika->ik", i_omega, domega)
                + dinertia_term)
    return jnp.sum(mask * per_link, axis=0)


def gravity_torques(geom: Geometry, q: jax.Array) -> jax.Array:
    """Generalised gravity forces dU/dq (7,) of links 0..5 over [q0..q6] (Sigma_R's z is up):
    g sum_i m_i (z component of link i's COM Jacobian)."""
    _, jac, _ = link_com_jacobian(geom, q)
    return geom.gravity * jnp.einsum("i,ij->j", geom.link_mass, jac[:, 2, :])
