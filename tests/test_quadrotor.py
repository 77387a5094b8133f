"""The quadrotor model, its controller and batched flight: MJX against MuJoCo C, rigid body against MJX,
hand-built cases with known answers (reaching, speed cap, hover, yaw sign) and vmap smoke checks.

All flights share two module-level jitted functions (MJX and rigid, vmapped over B = 4 episodes, 600 steps
= 6 s each), so each compiles once per session (and hits the persistent cache after that)."""

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from ttsjax.sim.flight import ENGINES, FlightResult, UAVState, make_flight, make_step
from ttsjax.sim.quadrotor import (
    ControllerGains,
    QuadParams,
    desired_yaw,
    flight_model,
    flight_model_xml,
    mix,
    rotor_thrusts,
    uav_actuator_xml,
    uav_body_xml,
)
from ttsjax.world import scene as scene_mod

PARAMS = QuadParams()
DT = PARAMS.timestep
N_STEPS = 600
GAINS = ControllerGains()

START = np.array([[0.0, 0.0, 10.0], [5.0, 5.0, 20.0], [-3.0, 2.0, 5.0], [0.0, -4.0, 8.0]], np.float32)
START_YAW = np.array([0.0, 1.0, 0.0, 0.5], np.float32)
# Decision 1: 10 m along +x at 2 m/s; a 3-D move at 1 m/s (the baseline's speed); a 180-degree turn-around
# at 3 m/s; a purely vertical move (yaw must be held).
WAYPOINT_1 = np.array([[10.0, 0.0, 10.0], [2.0, 8.0, 21.0], [-8.0, 2.0, 5.0], [0.0, -4.0, 11.0]], np.float32)
MAX_SPEED = np.array([2.0, 1.0, 3.0, 2.0], np.float32)
# Decision 2 (from where decision 1 ended): episode 0 hovers at its waypoint, the others fly on.
WAYPOINT_2 = np.array([[10.0, 0.0, 10.0], [2.0, 3.0, 19.0], [-4.0, 8.0, 7.0], [-6.0, -4.0, 11.0]], np.float32)


@functools.lru_cache(maxsize=None)
def batched_fly(engine: str):
    fly = make_flight(PARAMS, engine, n_steps=N_STEPS)
    return jax.jit(jax.vmap(fly, in_axes=(0, 0, None, 0)))


@functools.lru_cache(maxsize=None)
def two_decisions(engine: str) -> tuple[FlightResult, FlightResult]:
    fly = batched_fly(engine)
    state = UAVState.hover(START, START_YAW)
    r1 = fly(state, WAYPOINT_1, GAINS, MAX_SPEED)
    r2 = fly(r1.state, WAYPOINT_2, GAINS, MAX_SPEED)
    return jax.device_get(r1), jax.device_get(r2)


def _speeds(positions: np.ndarray, start: np.ndarray) -> np.ndarray:
    p = np.concatenate([start[:, None], positions], axis=1)
    return np.linalg.norm(np.diff(p, axis=1), axis=-1) / DT


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


# ------------------------------------------------------------------------------------------- the model


def test_flight_model_matches_params():
    m = flight_model(PARAMS)
    uav = m.body("uav").id
    assert m.nq == 7 and m.nv == 6 and m.nu == 4 and m.ngeom == 1
    assert m.body_mass[uav] == pytest.approx(1.5)
    np.testing.assert_allclose(m.body_inertia[uav], PARAMS.inertia)
    np.testing.assert_allclose(m.body_ipos[uav], 0.0)
    assert m.geom_size[0, 0] == pytest.approx(PARAMS.body_radius)
    np.testing.assert_allclose(m.actuator_ctrlrange, [[0.0, PARAMS.max_thrust]] * 4)
    assert PARAMS.max_thrust == pytest.approx(7.0664)
    assert m.opt.timestep == DT and m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER


def test_committed_uav_mjcf_is_current():
    path = Path(__file__).resolve().parents[1] / "scenes" / "uav.xml"
    assert flight_model_xml(PARAMS) in path.read_text(), "regenerate scenes/uav.xml from flight_model_xml()"


def test_uav_body_embeds_in_a_scene():
    geoms = scene_mod.Geoms(type=np.array([6], np.int32), pos=np.array([[5.0, 0, 5]]),
                            quat=np.array([[1.0, 0, 0, 0]]), size=np.array([[1.0, 1, 5]]),
                            rgba=np.ones((1, 4)),
                            category=np.zeros(1, np.int32))
    sc = scene_mod.Scene("t", "test", (-10, -10, 10, 10), geoms)
    xml = scene_mod.scene_to_mjcf(sc, uav_xml=uav_body_xml(PARAMS))
    xml = xml.replace("</worldbody>", "</worldbody>\n" + uav_actuator_xml(PARAMS))
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.body("uav").id > 0 and m.nu == 4
    assert m.geom("uav_hull").size[0] == pytest.approx(PARAMS.body_radius)


def test_unknown_engine_lists_valid_ones():
    with pytest.raises(ValueError, match="mjx, rigid"):
        make_flight(PARAMS, engine="bullet")
    assert ENGINES == ("mjx", "rigid")


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_yaw_torque_sign(sign):
    """A positive yaw torque through the mixer turns the body counter-clockwise (+z) in MuJoCo C and in
    the rigid engine, with no roll or pitch (the Skydio X2's old gear signs coupled yaw into roll)."""
    hover = PARAMS.mass * 9.81
    ctrl = np.asarray(mix(PARAMS, hover, jnp.zeros(2), sign * 0.2))
    assert np.ptp(ctrl) > 0.1  # the command really differs between rotors
    m = flight_model(PARAMS)
    d = mujoco.MjData(m)
    d.qpos[:] = [0, 0, 10, 1, 0, 0, 0]
    d.ctrl[:] = ctrl
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qfrc_actuator[:3], [0, 0, hover], atol=1e-5)
    np.testing.assert_allclose(d.qfrc_actuator[3:], [0, 0, sign * 0.2], atol=1e-6)
    assert np.sign(d.qacc[5]) == sign and np.abs(d.qacc[3:5]).max() < 1e-6
    qpos, qvel = make_step(PARAMS, "rigid")(jnp.asarray(d.qpos, jnp.float32), jnp.zeros(6), jnp.asarray(ctrl))
    assert np.sign(qvel[5]) == sign and np.abs(np.asarray(qvel[3:5])).max() < 1e-6


# --------------------------------------------------------------------------------------------- flights


def test_batched_flights_land_at_their_own_waypoints():
    r1, r2 = two_decisions("mjx")
    for r, wp in ((r1, WAYPOINT_1), (r2, WAYPOINT_2)):
        assert np.isfinite(r.qpos).all() and np.isfinite(r.qvel).all() and np.isfinite(r.positions).all()
        assert r.positions.shape == (4, N_STEPS, 3) and r.ctrl.shape == (4, N_STEPS, 4)
        assert (r.reached_step >= 0).all(), r.reached_step
        dist = np.linalg.norm(r.qpos[:, None, :3] - wp[None], axis=-1)  # (episode, waypoint)
        np.testing.assert_array_less(np.diag(dist), 0.3)  # within the reach tolerance of its own waypoint
        np.testing.assert_array_equal(dist.argmin(axis=1), np.arange(4))
        np.testing.assert_allclose(np.linalg.norm(r.qpos[:, 3:7], axis=-1), 1.0, atol=1e-5)
        assert r.ctrl.min() >= 0.0 and r.ctrl.max() <= PARAMS.max_thrust + 1e-5


def test_reaches_10m_waypoint_in_expected_time_and_respects_speed_cap():
    r1, r2 = two_decisions("mjx")
    # Episode 0: 10 m at a 2 m/s cap. At least (10 - 0.3) / 2 s; the cascade adds ~1 s of ramp-up and an
    # exponential approach (k_pos = 1/s) to the 0.3 m tolerance.
    t_reach = (r1.reached_step[0] + 1) * DT
    assert 4.85 <= t_reach <= 6.5, t_reach
    for r, start in ((r1, START), (r2, r1.qpos[:, :3])):
        vmax = _speeds(r.positions, start).max(axis=1)
        np.testing.assert_array_less(vmax, MAX_SPEED * 1.05)
    # the caps were actually reached: speed is limited by the cap, not by the gains
    assert _speeds(r1.positions, START).max(axis=1)[0] > 1.9


def test_yaw_faces_travel_or_holds():
    r1, _ = two_decisions("mjx")
    final_yaw = np.asarray(jax.vmap(lambda q: UAVState(q, jnp.zeros(6)).yaw)(r1.qpos))
    d = WAYPOINT_1 - START
    travel = np.arctan2(d[:, 1], d[:, 0])
    expect = np.array([travel[0], travel[1], travel[2], START_YAW[3]])  # episode 3 moves only vertically
    np.testing.assert_allclose(_wrap(final_yaw - expect), 0.0, atol=0.02)
    assert np.abs(_wrap(START_YAW[2] - travel[2])) > 2.5  # episode 2 really turned around


def test_hover_holds_altitude():
    _, r2 = two_decisions("mjx")
    # episode 0 starts decision 2 at 0.13 m from its waypoint, still settling: altitude holds throughout
    assert np.abs(r2.positions[0, :, 2] - WAYPOINT_2[0, 2]).max() < 0.01
    assert np.linalg.norm(r2.qpos[0, :3] - WAYPOINT_2[0]) < 0.02
    # from rest, exactly at the waypoint: the controller balances gravity to float32 precision
    fly = jax.jit(make_flight(PARAMS, "rigid", n_steps=N_STEPS))
    r = fly(UAVState.hover(jnp.array([1.0, 2.0, 30.0]), 0.3), jnp.array([1.0, 2.0, 30.0]), GAINS, 2.0)
    assert np.abs(np.asarray(r.positions) - np.array([1.0, 2.0, 30.0])).max() < 1e-3
    assert int(r.reached_step) == 0


# ---------------------------------------------------------------------------------------------- oracles

MJX_STEP_TOL = 1e-5  # m and m/s, one physics step from the same state (float32 vs C's float64); ~1.3e-6 seen
MJX_VS_C_POS_TOL = 1e-3  # m, closed loop over 12 s, the same controller driving both; ~8e-5 seen
RIGID_VS_MJX_POS_TOL = 1e-4  # m, closed loop over 12 s (both float32); ~5e-7 seen


def test_mjx_step_matches_mujoco_c():
    """From every MJX state of the flights, one `mujoco.mj_step` with the same rotor thrusts lands where MJX
    did (open-loop replay over many steps would drift: float32 errors integrate in an unstable plant)."""
    r1, _ = two_decisions("mjx")
    m = flight_model(PARAMS)
    d = mujoco.MjData(m)
    start = np.asarray(UAVState.hover(START, START_YAW).qpos)
    step = jax.jit(jax.vmap(make_step(PARAMS, "mjx")))
    qpos, qvel = jnp.asarray(start), jnp.zeros((4, 6))  # replay decision 1 in MJX, keeping full states
    worst = 0.0
    for k in range(N_STEPS):
        nq, nv = step(qpos, qvel, jnp.asarray(r1.ctrl[:, k]))
        if k % 10 == 0:
            for b in range(4):
                d.qpos[:], d.qvel[:], d.ctrl[:] = np.asarray(qpos[b]), np.asarray(qvel[b]), r1.ctrl[b, k]
                mujoco.mj_step(m, d)
                worst = max(worst, np.abs(d.qpos - nq[b]).max(), np.abs(d.qvel - nv[b]).max())
        qpos, qvel = nq, nv
    np.testing.assert_allclose(np.asarray(qpos[:, :3]), r1.qpos[:, :3], atol=1e-5)  # the replay is the flight
    assert worst < MJX_STEP_TOL, worst


def test_mjx_flight_matches_mujoco_c_closed_loop():
    """The same controller flying MuJoCo C (`mj_step`, float64 state fed to the float32 controller) and MJX
    through both decisions: positions agree to MJX_VS_C_POS_TOL at every step."""
    r1, r2 = two_decisions("mjx")
    m = flight_model(PARAMS)
    datas = [mujoco.MjData(m) for _ in range(4)]
    start = np.asarray(UAVState.hover(START, START_YAW).qpos)
    control = jax.jit(jax.vmap(functools.partial(rotor_thrusts, PARAMS, GAINS)))
    c_pos = np.empty((4, 2 * N_STEPS, 3))
    for d, q in zip(datas, start, strict=True):
        d.qpos[:] = q
    for decision, wp in enumerate((WAYPOINT_1, WAYPOINT_2)):
        qpos = np.stack([d.qpos.copy() for d in datas])
        yaw_des = jax.vmap(desired_yaw, in_axes=(0, 0, None))(jnp.asarray(qpos, jnp.float32), wp, GAINS)
        for k in range(N_STEPS):
            qpos = jnp.asarray(np.stack([d.qpos for d in datas]), jnp.float32)
            qvel = jnp.asarray(np.stack([d.qvel for d in datas]), jnp.float32)
            ctrl = np.asarray(control(qpos, qvel, jnp.asarray(wp), yaw_des, jnp.asarray(MAX_SPEED)))
            for b, d in enumerate(datas):
                d.ctrl[:] = ctrl[b]
                mujoco.mj_step(m, d)
                c_pos[b, decision * N_STEPS + k] = d.qpos[:3]
    mjx_pos = np.concatenate([r1.positions, r2.positions], axis=1)
    worst = np.abs(c_pos - mjx_pos).max()
    assert worst < MJX_VS_C_POS_TOL, worst


def test_rigid_engine_matches_mjx_over_whole_flights():
    mjx_r = two_decisions("mjx")
    rig_r = two_decisions("rigid")
    for a, b in zip(mjx_r, rig_r, strict=True):
        assert np.abs(a.positions - b.positions).max() < RIGID_VS_MJX_POS_TOL
        assert np.abs(a.qvel - b.qvel).max() < 1e-2
        np.testing.assert_array_equal(a.reached_step, b.reached_step)


def test_gains_and_speed_are_traced_no_recompile():
    fly = batched_fly("rigid")
    two_decisions("rigid")
    n = fly._cache_size()
    gains = ControllerGains(k_pos=1.5, k_vel=2.5)
    r = fly(UAVState.hover(START, START_YAW), WAYPOINT_1, gains, MAX_SPEED * 0.5)
    assert fly._cache_size() == n
    assert np.isfinite(np.asarray(r.positions)).all()
    np.testing.assert_array_less(_speeds(np.asarray(r.positions), START).max(axis=1), MAX_SPEED * 0.5 * 1.05)
