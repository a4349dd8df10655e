"""The dance-hold coupling and the robot's Motion Generator (CAST), for one world.

Written against an array module ``xp`` (``jax.numpy`` in the MJX scan, ``numpy`` in the native
loop) so both backends run the same equations.

* ``coupling_wrench``: the leader's hands as a planar spring-damper between their rest pose
  (``human.hand_target``) and the robot's hold point; the wrench is applied to the upper body
  through ``xfrc_applied`` (force at the centre of mass plus ``r x F`` for the hold point).
* ``motion_generator``: the robot follows its own step trajectory (feed-forward reference
  velocity plus a pull back to the reference pose, so yielding never accumulates into drift)
  with admittance to the measured force/moment:
  ``v = v_ref + k_p (p_ref - p) + R(yaw) f_h / c``, ``omega = omega_ref + k_p (yaw_ref - yaw)
  + tau_h / c_rot``, where ``f_h = -f_sensor`` is the push the sensor attributes to the partner
  (MuJoCo's force sensor reports the wrench the base exerts on the upper body, opposite to an
  external push in steady state; it includes the upper body's inertial reaction
  ``m_upper a``, which is ~0 at a step boundary, where the steps' min-jerk accelerations
  vanish). The robot's stiffness about its own plan is ``c k_p`` = 2000 N/m: a steady 50 N
  lead offsets it by 2.5 cm. In series with the leader's arms (``k`` ~1500 N/m) a hand offset
  ``d`` transmits ``k d / (1 + k / (c k_p))`` = 0.57 ``k d`` (settling in ``1 / (k_p + k / c)``
  = 0.11 s), so a lead of ~50 N at the boundary (the paper's novice, Sec. V-C) is a ~6 cm
  shift of his hands.

Why these gains: with ``c`` = 300 N s/m and ``k_p`` = 2/s (600 N/m) the robot gives way to
any lead, transmitting 0.29 ``k d``: leads of 10-40 N arrive as 5-12 N at the boundary, five
to ten times below the paper's 30-60 N. A trajectory-following partner robot holds its
own step firmly and yields a few centimetres; ``k_p`` = 5/s (time constant 0.2 s) and ``c`` =
400 N s/m do that, and the larger ``c`` also lowers the inertial feedback gain below.
"""

from __future__ import annotations

from types import ModuleType

from jaxtyping import Float

from danceestim.shapes import ArrayLike
from danceestim.sim._shapes import Scalar
from danceestim.sim.model import Geometry

__all__ = [
    "ADMITTANCE_LIN",
    "ADMITTANCE_ROT",
    "SENSOR_FILTER_TAU",
    "TRACK_GAIN",
    "coupling_wrench",
    "filter_sensor",
    "hold_point",
    "motion_generator",
]

# The body's geometry (hold offset and height, the upper body's centre of mass, the arms'
# rotational lever) is not repeated here: it comes from the compiled MJCF as a
# ``sim.model.Geometry`` argument. These numbers are the controller's own design.
ADMITTANCE_LIN = 400.0  # N s/m: 40 N of lead gives 0.1 m/s of yielding
ADMITTANCE_ROT = 40.0  # N m s/rad
TRACK_GAIN = 5.0  # 1/s: pull back to the reference pose (time constant 0.2 s); c k_p = 2000 N/m
SENSOR_FILTER_TAU = 0.01  # s: first-order low-pass of the F/T reading fed to the admittance.
# Without it the loop is unstable at 1 kHz: the reading includes the upper body's inertial
# reaction (30 kg x acceleration), fed back one step late with gain kv * m_upper / (c * m) = 3.75.

def filter_sensor(prev: Float[ArrayLike, " D"], reading: Float[ArrayLike, " D"], dt: Scalar) -> Float[ArrayLike, " D"]:
    """One step of the F/T low-pass used by the Motion Generator (not by the recording).

    Args:
        prev: the filtered reading so far (Fx Fy Fz Mx My Mz).
        reading: this step's raw sensor reading.
        dt: physics timestep (s).
    """
    alpha = dt / (SENSOR_FILTER_TAU + dt)
    return prev + alpha * (reading - prev)


def hold_point(xp: ModuleType, geom: Geometry, pose: Float[ArrayLike, " 3"]) -> Float[ArrayLike, " 2"]:
    """World position of the hold point of a base pose ``(x, y, yaw)``: ``geom.hold_offset``
    in front of it along its heading."""
    return xp.stack([pose[0] + geom.hold_offset * xp.cos(pose[2]), pose[1] + geom.hold_offset * xp.sin(pose[2])])


def coupling_wrench(
    xp: ModuleType,
    geom: Geometry,
    hand_pose: Float[ArrayLike, " 3"],
    hand_vel: Float[ArrayLike, " 3"],
    base_pose: Float[ArrayLike, " 3"],
    base_vel: Float[ArrayLike, " 3"],
    stiffness: Scalar,
    damping: Scalar,
    upper_com: Float[ArrayLike, " 3"],
) -> Float[ArrayLike, " 6"]:
    """``xfrc_applied`` row of the upper body: (force, torque) at its centre of mass.

    Args:
        xp: the array module (``numpy`` or ``jax.numpy``).
        geom: the model's hold geometry (:func:`sim.model.geometry`).
        hand_pose, hand_vel: rest pose/velocity the hands ask for (a follower pose).
        base_pose, base_vel: robot base ``qpos`` / ``qvel`` (x, y, yaw).
        stiffness, damping: arm spring (N/m) and damper (N s/m); the rotational ones are these
            times ``geom.rot_stiffness_arm``.
        upper_com: world position of the upper body's centre of mass (``xipos``).
    """
    p_h = hold_point(xp, geom, hand_pose)
    p_r = hold_point(xp, geom, base_pose)
    # hold-point velocities: v + omega x r
    r_h = p_h - hand_pose[:2]
    r_r = p_r - base_pose[:2]
    v_h = hand_vel[:2] + hand_vel[2] * xp.stack([-r_h[1], r_h[0]])
    v_r = base_vel[:2] + base_vel[2] * xp.stack([-r_r[1], r_r[0]])
    f = stiffness * (p_h - p_r) + damping * (v_h - v_r)
    rot_k = stiffness * geom.rot_stiffness_arm
    rot_c = damping * geom.rot_stiffness_arm
    tau_z = rot_k * (hand_pose[2] - base_pose[2]) + rot_c * (hand_vel[2] - base_vel[2])
    r = xp.stack([p_r[0] - upper_com[0], p_r[1] - upper_com[1], geom.hold_height - upper_com[2]])
    force = xp.stack([f[0], f[1], 0.0 * f[0]])
    torque = xp.cross(r, force) + xp.stack([0.0 * tau_z, 0.0 * tau_z, tau_z])
    return xp.concatenate([force, torque])


def motion_generator(
    xp: ModuleType,
    ref_pose: Float[ArrayLike, " 3"],
    ref_vel: Float[ArrayLike, " 3"],
    sensor: Float[ArrayLike, " D"],
    base_pose: Float[ArrayLike, " 3"],
) -> Float[ArrayLike, " 3"]:
    """Velocity command (world x, y, yaw rate) from the reference and the filtered F/T reading."""
    c, s = xp.cos(base_pose[2]), xp.sin(base_pose[2])
    fx, fy = -sensor[0], -sensor[1]  # partner's push in the sensor (= base) frame
    tau = -sensor[5]
    err = ref_pose - base_pose
    vx = ref_vel[0] + TRACK_GAIN * err[0] + (c * fx - s * fy) / ADMITTANCE_LIN
    vy = ref_vel[1] + TRACK_GAIN * err[1] + (s * fx + c * fy) / ADMITTANCE_LIN
    wz = ref_vel[2] + TRACK_GAIN * err[2] + tau / ADMITTANCE_ROT
    return xp.stack([vx, vy, wz])
