"""Flight of one decision: the UAV flies to a commanded waypoint for a static number of physics steps.

`make_flight(params, engine, n_steps)` returns a pure single-episode function
`fly(state, waypoint, gains, max_speed) -> FlightResult`; the evaluator composes `jit`/`vmap`.
The flight is one `lax.scan` over physics steps carrying only `qpos`/`qvel` (carrying a whole `mjx.Data`
through the scan is ~30x slower). It always runs all `n_steps` steps: once within `reach_tolerance` of
the waypoint the same controller simply holds it (hover), and `reached_step` records the first such step.
Obstacles are not in the physics; one flight model serves every scene and the collision module checks
`positions` afterwards.

Engines (chosen by name when the flight is built, never silently):
  "mjx":   `mujoco.mjx.step` on `quadrotor.flight_model(params)`.
  "rigid": a single-rigid-body Newton-Euler step in JAX with MuJoCo's Euler scheme (semi-implicit:
           velocity first, then position and quaternion with the new velocity), ~100x faster than MJX.
"""

from __future__ import annotations

import contextlib
import io
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from ttsjax.sim.quadrotor import (
    DEFAULT_PARAMS,
    GRAVITY,
    ControllerGains,
    QuadParams,
    desired_yaw,
    flight_model,
    quat_mul,
    quat_to_mat,
    quat_yaw,
    rotor_thrusts,
)

ENGINES = ("mjx", "rigid")
StepFn = Callable[[jnp.ndarray, jnp.ndarray, jnp.ndarray], tuple[jnp.ndarray, jnp.ndarray]]


@struct.dataclass
class UAVState:
    """Physical state of one UAV (a leading batch axis is allowed).

    Attributes:
      qpos: (..., 7) position (m) and unit quaternion (w, x, y, z), body-to-world.
      qvel: (..., 6) linear velocity in the world frame (m/s), angular velocity in the body frame (rad/s).
    """

    qpos: jnp.ndarray
    qvel: jnp.ndarray

    @staticmethod
    def hover(pos, yaw=0.0) -> "UAVState":
        """At rest at `pos` (3,) with heading `yaw` (rad)."""
        pos = jnp.asarray(pos, jnp.float32)
        yaw = jnp.asarray(yaw, jnp.float32)
        quat = jnp.stack([jnp.cos(yaw / 2), 0.0 * yaw, 0.0 * yaw, jnp.sin(yaw / 2)], -1)
        return UAVState(qpos=jnp.concatenate([pos, quat], -1), qvel=jnp.zeros(pos.shape[:-1] + (6,)))

    @property
    def position(self) -> jnp.ndarray:
        return self.qpos[..., :3]

    @property
    def yaw(self) -> jnp.ndarray:
        return jnp.vectorize(quat_yaw, signature="(4)->()")(self.qpos[..., 3:7])

    def validate(self) -> None:
        qs, vs = self.qpos.shape, self.qvel.shape
        if qs[-1:] != (7,) or vs[-1:] != (6,) or qs[:-1] != vs[:-1]:
            raise ValueError(f"UAVState: qpos {qs} / qvel {vs}, expected (..., 7) / (..., 6)")
        norm = np.linalg.norm(np.asarray(self.qpos[..., 3:7]), axis=-1)
        if not np.all(np.abs(norm - 1) < 1e-3):
            raise ValueError("UAVState: qpos[..., 3:7] is not a unit quaternion")


@struct.dataclass
class FlightResult:
    """Outcome of one decision's flight (a leading batch axis under `vmap`).

    Attributes:
      qpos: (7,) final position and quaternion; qvel: (6,) final velocity (see `UAVState`).
      positions: (n_steps, 3) position after every physics step, m (the collision module checks each).
      ctrl: (n_steps, 4) rotor thrusts applied at every step, N.
      reached_step: () int32, first step index after which the UAV was within the tolerance of the
        waypoint; -1 if it never was.
    """

    qpos: jnp.ndarray
    qvel: jnp.ndarray
    positions: jnp.ndarray
    ctrl: jnp.ndarray
    reached_step: jnp.ndarray

    @property
    def state(self) -> UAVState:
        return UAVState(qpos=self.qpos, qvel=self.qvel)

    @property
    def reached(self) -> jnp.ndarray:
        return self.reached_step >= 0

    @property
    def yaw(self) -> jnp.ndarray:
        """Final yaw, rad (the cameras are yaw-levelled, so this is their heading)."""
        return self.state.yaw


def mjx_step_fn(params: QuadParams) -> StepFn:
    """(qpos, qvel, ctrl) -> (qpos, qvel) by `mjx.step`, rebuilding data from one template each step."""
    with contextlib.redirect_stdout(io.StringIO()):  # mjx prints "Failed to import warp" when warp is absent
        from mujoco import mjx

    model = mjx.put_model(flight_model(params), impl="jax")
    template = mjx.make_data(model)

    def step(qpos, qvel, ctrl):
        data = mjx.step(model, template.replace(qpos=qpos, qvel=qvel, ctrl=ctrl))
        return data.qpos, data.qvel

    return step


def rigid_step_fn(params: QuadParams) -> StepFn:
    """(qpos, qvel, ctrl) -> (qpos, qvel): Newton-Euler for one rigid body, MuJoCo's Euler scheme.

    As MuJoCo does it for a free joint whose body frame is at the centre of mass: ctrl clamped to the
    ctrlrange; world force = R (0, 0, sum f) + m g; body torque = sum r_i x f_i + yaw gear torques
    - omega x I omega; v += h a, omega += h alpha; then x += h v and q <- normalize(q * exp(h omega / 2))
    with the updated velocities."""
    h = params.timestep
    inertia = jnp.asarray(params.inertia, jnp.float32)
    wrench = jnp.asarray(params.wrench_matrix(), jnp.float32)  # thrusts -> (F, tau_x, tau_y, tau_z)
    gravity = jnp.array([0.0, 0.0, -GRAVITY], jnp.float32)

    def step(qpos, qvel, ctrl):
        ctrl = jnp.clip(ctrl, 0.0, params.max_thrust)
        quat, vel, omega = qpos[3:7], qvel[:3], qvel[3:]
        w = wrench @ ctrl
        acc = quat_to_mat(quat)[:, 2] * (w[0] / params.mass) + gravity
        alpha = (w[1:] - jnp.cross(omega, inertia * omega)) / inertia
        vel = vel + h * acc
        omega = omega + h * alpha
        angle = jnp.linalg.norm(omega) * h
        axis = omega / jnp.maximum(jnp.linalg.norm(omega), 1e-12)
        q_rot = jnp.concatenate([jnp.cos(angle / 2)[None], axis * jnp.sin(angle / 2)])
        quat = quat_mul(quat, q_rot)
        quat = quat / jnp.linalg.norm(quat)
        return jnp.concatenate([qpos[:3] + h * vel, quat]), jnp.concatenate([vel, omega])

    return step


_STEP_BUILDERS = {"mjx": mjx_step_fn, "rigid": rigid_step_fn}


def make_step(params: QuadParams, engine: str) -> StepFn:
    """The physics step of a named engine; an unknown name raises ValueError listing the valid ones."""
    if engine not in _STEP_BUILDERS:
        raise ValueError(f"unknown flight engine {engine!r}; valid engines: {', '.join(ENGINES)}")
    return _STEP_BUILDERS[engine](params)


def make_flight(params: QuadParams = DEFAULT_PARAMS, engine: str = "mjx", n_steps: int = 500,
                reach_tolerance: float = 0.3) -> Callable[..., FlightResult]:
    """Build the pure single-episode flight of one decision.

    Args:
      params: the airframe (static). engine: "mjx" or "rigid" (static).
      n_steps: physics steps per decision (static; n_steps * params.timestep seconds of flight).
      reach_tolerance: distance to the waypoint that counts as reached, m (static).
    Returns:
      fly(state: UAVState, waypoint (3,), gains: ControllerGains, max_speed ()) -> FlightResult.
      Yaw is chosen once at the start of the flight (`quadrotor.desired_yaw`) and held.
    """
    step = make_step(params, engine)

    def fly(state: UAVState, waypoint, gains: ControllerGains, max_speed) -> FlightResult:
        waypoint = jnp.asarray(waypoint, jnp.float32)
        yaw_des = desired_yaw(state.qpos, waypoint, gains)

        def body(carry, i):
            qpos, qvel, reached_step = carry
            ctrl = rotor_thrusts(params, gains, qpos, qvel, waypoint, yaw_des, max_speed)
            qpos, qvel = step(qpos, qvel, ctrl)
            near = jnp.linalg.norm(qpos[:3] - waypoint) <= reach_tolerance
            reached_step = jnp.where((reached_step < 0) & near, i, reached_step)
            return (qpos, qvel, reached_step), (qpos[:3], ctrl)

        init = (state.qpos.astype(jnp.float32), state.qvel.astype(jnp.float32), jnp.int32(-1))
        (qpos, qvel, reached_step), (positions, ctrl) = jax.lax.scan(
            body, init, jnp.arange(n_steps, dtype=jnp.int32))
        return FlightResult(qpos=qpos, qvel=qvel, positions=positions, ctrl=ctrl, reached_step=reached_step)

    return fly
