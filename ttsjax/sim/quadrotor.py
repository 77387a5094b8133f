"""The UAV: a real-scale quadrotor's MJCF, its cascaded controller and the mixer.

The airframe is modelled on the 3DR Iris as PX4's Gazebo SITL describes it (1.5 kg, motor constant
5.84e-6 N/(rad/s)^2, moment constant 0.06 m, 1100 rad/s top rotor speed), with the four rotors put
symmetrically in an X at 45 degrees. The controller is a cascade, all of it traced JAX, single episode:

    position error --k_pos, capped at max_speed--> velocity command
    velocity error --k_vel, tilt-limited--> desired acceleration (+ gravity) -> thrust vector
    thrust vector + desired yaw -> desired attitude R_d
    attitude error (geometric, Lee et al. 2010) -> body torques -> mixer -> 4 rotor thrusts, clipped.

Frames: world z up; body x forward, y left, z up. Free-joint `qpos = (x, y, z, qw, qx, qy, qz)`,
`qvel = (v_world (3,), omega_body (3,))`, MuJoCo's convention. Units: metres, seconds, radians, newtons.
Flight of one decision (`make_flight`) lives in `ttsjax.sim.flight`.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

GRAVITY = 9.81
DEFAULT_MAX_SPEED = 2.0  # m/s; the TravelUAV baseline flies 1 m/s: pass max_speed=1.0 to match it


@dataclasses.dataclass(frozen=True)
class QuadParams:
    """Static physical parameters of the quadrotor (host side; they shape the MJCF and the mixer).

    Attributes:
      mass: 1.5 kg, all of it in one rigid body (3DR Iris).
      inertia: (Ixx, Iyy, Izz) = (0.029125, 0.029125, 0.055225) kg m^2 about the centre of mass (Iris SITL).
      arm_length: 0.255 m, centre to rotor axis; rotors at (+-a, +-a, 0) with a = arm_length / sqrt(2).
      thrust_constant: k_f = 5.84e-6 N/(rad/s)^2, rotor thrust f = k_f * w^2 (documentation: the
        actuators take thrust in newtons directly, motor dynamics are not modelled).
      max_rotor_speed: 1100 rad/s, so max thrust per rotor k_f * 1100^2 = 7.07 N (thrust/weight 1.92).
      torque_constant: k_m = 0.06 m, yaw reaction torque = k_m * f per rotor (Iris `momentConstant`).
      body_radius: 0.3 m, radius of the collision sphere about the centre of mass.
      timestep: 0.01 s physics step; the controller runs at every physics step (100 Hz).
    Rotor order and spin (seen from above): 0 front-left CCW, 1 rear-left CW, 2 rear-right CCW,
    3 front-right CW. A CCW rotor's reaction torque on the body is -z, so its yaw gear is -k_m.
    """

    mass: float = 1.5
    inertia: tuple[float, float, float] = (0.029125, 0.029125, 0.055225)
    arm_length: float = 0.255
    thrust_constant: float = 5.84e-6
    max_rotor_speed: float = 1100.0
    torque_constant: float = 0.06
    body_radius: float = 0.3
    timestep: float = 0.01

    @property
    def max_thrust(self) -> float:
        """Max thrust of one rotor, N."""
        return self.thrust_constant * self.max_rotor_speed**2

    @property
    def rotor_positions(self) -> np.ndarray:
        """(4, 3) rotor centres in the body frame, metres."""
        a = self.arm_length / np.sqrt(2.0)
        return np.array([[a, a, 0.0], [-a, a, 0.0], [-a, -a, 0.0], [a, -a, 0.0]])

    @property
    def rotor_yaw_sign(self) -> np.ndarray:
        """(4,) sign of each rotor's yaw reaction torque per newton of thrust (-1 for CCW rotors)."""
        return np.array([-1.0, 1.0, -1.0, 1.0])

    def wrench_matrix(self) -> np.ndarray:
        """(4, 4) map from rotor thrusts (N) to (total thrust N, body torque x, y, z N m)."""
        p = self.rotor_positions
        return np.stack([np.ones(4), p[:, 1], -p[:, 0], self.torque_constant * self.rotor_yaw_sign])


DEFAULT_PARAMS = QuadParams()


def uav_body_xml(params: QuadParams = DEFAULT_PARAMS, pos=(0.0, 0.0, 1.0)) -> str:
    """The `<body name="uav">` element: a free joint, explicit inertia, the collision sphere
    (`params.body_radius`, contype/conaffinity 1) and one site per rotor. Embed it in a scene with
    `scene.scene_to_mjcf(scene, uav_xml=uav_body_xml(p))`; the rotors need `uav_actuator_xml(p)` too."""
    ixx, iyy, izz = params.inertia
    sites = "\n".join(
        f'      <site name="rotor{i}" pos="{x:.6g} {y:.6g} {z:.6g}" size="0.12 0.005" type="cylinder" '
        f'rgba="0.2 0.2 0.2 0.6" group="3"/>'
        for i, (x, y, z) in enumerate(params.rotor_positions))
    return f"""    <!-- quadrotor: mass {params.mass} kg, inertia {ixx} {iyy} {izz} kg m^2,
         arm {params.arm_length} m, k_f {params.thrust_constant} N/(rad/s)^2,
         max {params.max_thrust:.3f} N per rotor, k_m {params.torque_constant} m (yaw torque per N of thrust),
         collision sphere r = {params.body_radius} m -->
    <body name="uav" pos="{pos[0]:.6g} {pos[1]:.6g} {pos[2]:.6g}">
      <freejoint name="uav"/>
      <inertial pos="0 0 0" mass="{params.mass}" diaginertia="{ixx} {iyy} {izz}"/>
      <geom name="uav_hull" type="sphere" size="{params.body_radius}" rgba="0.9 0.5 0.1 0.5" mass="0"/>
{sites}
    </body>"""


def uav_actuator_xml(params: QuadParams = DEFAULT_PARAMS) -> str:
    """The `<actuator>` element: one thrust actuator per rotor site, force along body z, yaw torque
    `sign * k_m` per newton (gear "0 0 1 0 0 +-k_m"), ctrl = thrust in N clamped to [0, max_thrust]."""
    lines = [f'    <general name="thrust{i}" site="rotor{i}" '
             f'gear="0 0 1 0 0 {s * params.torque_constant:.6g}" '
             f'ctrllimited="true" ctrlrange="0 {params.max_thrust:.6g}"/>'
             for i, s in enumerate(params.rotor_yaw_sign)]
    note = ("    <!-- rotors: 0 front-left CCW, 1 rear-left CW, 2 rear-right CCW, 3 front-right CW;\n"
            "         a CCW rotor's reaction torque on the body is -z, hence gear yaw -k_m;"
            " ctrl = thrust in N -->")
    return "  <actuator>\n" + note + "\n" + "\n".join(lines) + "\n  </actuator>"


def flight_model_xml(params: QuadParams = DEFAULT_PARAMS) -> str:
    """MJCF of the flight model: the UAV alone. No obstacles and no ground (collisions are analytic
    distances in `ttsjax.sim.collision`; obstacles in the physics cost ~45 % of MJX throughput).
    Euler integrator (MuJoCo's semi-implicit default); contacts, constraints and the implicit-damping
    refactorisation of the Euler step are disabled because one undamped free body needs none of them."""
    return f"""<mujoco model="ttsjax_uav">
  <compiler angle="radian"/>
  <option timestep="{params.timestep}" gravity="0 0 {-GRAVITY}" integrator="Euler">
    <flag contact="disable" constraint="disable" eulerdamp="disable"/>
  </option>
  <worldbody>
{uav_body_xml(params)}
  </worldbody>
{uav_actuator_xml(params)}
</mujoco>
"""


def flight_model(params: QuadParams = DEFAULT_PARAMS) -> mujoco.MjModel:
    """The compiled flight model (`flight_model_xml`)."""
    return mujoco.MjModel.from_xml_string(flight_model_xml(params))


@struct.dataclass
class ControllerGains:
    """Traced gains of the cascaded controller (each may carry a batch axis).

    Attributes:
      k_pos: position -> velocity command, 1/s.
      k_vel: velocity error -> acceleration, 1/s.
      max_tilt: largest tilt the acceleration command may ask for, rad.
      max_vertical_accel: bound on the commanded vertical acceleration, m/s^2.
      k_att, k_rate: roll/pitch attitude (1/s^2) and rate (1/s) gains, multiplied by the inertia.
      k_yaw, k_yaw_rate: yaw attitude (1/s^2) and rate (1/s) gains, multiplied by Izz.
      max_yaw_step: the heading fed to the attitude controller is at most this far from the current yaw, rad.
      max_yaw_torque: bound on the commanded yaw torque so that yaw never starves thrust, N m.
      yaw_min_distance: turn to face the horizontal travel direction only for moves longer than this, m.
    """

    k_pos: jnp.ndarray = 1.0
    k_vel: jnp.ndarray = 3.0
    max_tilt: jnp.ndarray = 0.5
    max_vertical_accel: jnp.ndarray = 4.0
    k_att: jnp.ndarray = 150.0
    k_rate: jnp.ndarray = 20.0
    k_yaw: jnp.ndarray = 8.0
    k_yaw_rate: jnp.ndarray = 4.0
    max_yaw_step: jnp.ndarray = 0.5
    max_yaw_torque: jnp.ndarray = 0.3
    yaw_min_distance: jnp.ndarray = 1.0


# ----------------------------------------------------------------------------------------------- maths


def quat_to_mat(q: jnp.ndarray) -> jnp.ndarray:
    """(4,) unit quaternion (w, x, y, z) -> (3, 3) body-to-world rotation."""
    w, x, y, z = q
    return jnp.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_mul(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return jnp.array([aw * bw - ax * bx - ay * by - az * bz,
                      aw * bx + ax * bw + ay * bz - az * by,
                      aw * by - ax * bz + ay * bw + az * bx,
                      aw * bz + ax * by - ay * bx + az * bw])


def quat_yaw(q: jnp.ndarray) -> jnp.ndarray:
    """Heading of the body x axis projected on the ground, rad about +z from +x."""
    w, x, y, z = q
    return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def desired_yaw(qpos: jnp.ndarray, waypoint: jnp.ndarray, gains: ControllerGains) -> jnp.ndarray:
    """Yaw to hold during a flight: face the horizontal travel direction for moves longer than
    `gains.yaw_min_distance`, else keep the current yaw (a short or vertical move does not turn)."""
    d = waypoint[:2] - qpos[:2]
    travel = jnp.arctan2(d[1], d[0])
    return jnp.where(jnp.hypot(d[0], d[1]) > gains.yaw_min_distance, travel, quat_yaw(qpos[3:7]))


# ------------------------------------------------------------------------------------------ controller


def rotor_thrusts(params: QuadParams, gains: ControllerGains, qpos: jnp.ndarray, qvel: jnp.ndarray,
                  waypoint: jnp.ndarray, yaw_des: jnp.ndarray, max_speed: jnp.ndarray) -> jnp.ndarray:
    """One step of the cascaded controller: (4,) rotor thrusts in N, clipped to [0, max_thrust].

    Args:
      qpos: (7,) free-joint position; qvel: (6,) world linear and body angular velocity.
      waypoint: (3,) commanded position, m. yaw_des: desired yaw, rad. max_speed: speed cap, m/s.
    """
    inertia = jnp.asarray(params.inertia)
    pos, quat, vel, omega = qpos[:3], qpos[3:7], qvel[:3], qvel[3:]
    rot = quat_to_mat(quat)

    v_cmd = gains.k_pos * (waypoint - pos)
    speed = jnp.linalg.norm(v_cmd)
    v_cmd = v_cmd * jnp.minimum(1.0, max_speed / jnp.maximum(speed, 1e-9))

    acc = gains.k_vel * (v_cmd - vel)
    a_xy_max = GRAVITY * jnp.tan(gains.max_tilt)
    a_xy = jnp.linalg.norm(acc[:2])
    acc_xy = acc[:2] * jnp.minimum(1.0, a_xy_max / jnp.maximum(a_xy, 1e-9))
    acc_z = jnp.clip(acc[2], -gains.max_vertical_accel, gains.max_vertical_accel)
    force = params.mass * jnp.array([acc_xy[0], acc_xy[1], acc_z + GRAVITY])

    # Desired attitude: b3 along the thrust vector, b1 as close to the heading as b3 allows. The heading
    # is a carrot at most `max_yaw_step` ahead of the current yaw: Lee's error then stays far from its
    # 180-degree singularity (where a turn-around would stall) and yaw barely couples into roll/pitch.
    b3 = force / jnp.linalg.norm(force)
    yaw_now = quat_yaw(quat)
    yaw_err = jnp.arctan2(jnp.sin(yaw_des - yaw_now), jnp.cos(yaw_des - yaw_now))
    heading_angle = yaw_now + jnp.clip(yaw_err, -gains.max_yaw_step, gains.max_yaw_step)
    heading = jnp.array([jnp.cos(heading_angle), jnp.sin(heading_angle), 0.0])
    b2 = jnp.cross(b3, heading)
    b2 = b2 / jnp.linalg.norm(b2)
    rot_des = jnp.stack([jnp.cross(b2, b3), b2, b3], axis=1)
    thrust = jnp.dot(force, rot[:, 2])

    # Lee et al. (2010): e_R = vee(R_d^T R - R^T R_d) / 2, e_w = w (w_d = 0),
    # tau = -K e_R - K_w e_w + w x I w.
    err = 0.5 * (rot_des.T @ rot - rot.T @ rot_des)
    e_rot = jnp.array([err[2, 1], err[0, 2], err[1, 0]])
    k_att = jnp.stack([gains.k_att, gains.k_att, gains.k_yaw])
    k_rate = jnp.stack([gains.k_rate, gains.k_rate, gains.k_yaw_rate])
    torque = inertia * (-k_att * e_rot - k_rate * omega) + jnp.cross(omega, inertia * omega)
    yaw_torque = jnp.clip(torque[2], -gains.max_yaw_torque, gains.max_yaw_torque)
    return mix(params, thrust, torque[:2], yaw_torque)


def mix(params: QuadParams, thrust, roll_pitch_torque, yaw_torque) -> jnp.ndarray:
    """(4,) rotor thrusts for a total thrust (N) and body torques (N m), yaw given the lowest priority:
    the yaw share is scaled down until no rotor leaves [0, max_thrust], then the rest is clipped
    (as PX4's mixer does: yaw authority of a quadrotor is small and must not starve roll, pitch, thrust)."""
    inv = jnp.asarray(np.linalg.inv(params.wrench_matrix()), dtype=jnp.float32)
    f_base = inv[:, :3] @ jnp.concatenate([jnp.reshape(thrust, (1,)), roll_pitch_torque])
    f_yaw = inv[:, 3] * yaw_torque
    room = jnp.where(f_yaw > 0, params.max_thrust - f_base, f_base)  # headroom in the yaw direction
    scale = jnp.clip(jnp.min(jnp.where(jnp.abs(f_yaw) > 1e-9, room / jnp.maximum(jnp.abs(f_yaw), 1e-9), 1.0)),
                     0.0, 1.0)
    return jnp.clip(f_base + scale * f_yaw, 0.0, params.max_thrust)
