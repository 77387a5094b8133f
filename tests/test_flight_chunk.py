"""The batch's flights in chunks (`Environment.fly_batch`, `EvalConfig.flight_chunk`): a chunk whose slots have all
ended is not flown, a live slot's numbers do not depend on which other slots have ended, every slot still flies
the single-episode flight (to float rounding), and the option's defaults, bad values and resume rule."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ttsjax import cli
from ttsjax.evaluation import loop as EV
from ttsjax.evaluation import results as R
from ttsjax.sim.flight import UAVState
from ttsjax.sim.quadrotor import ControllerGains

B, CHUNK = 10, 4          # chunks: slots 0-3, 4-7, 8-9 (+ two copies of slot 9)
FIELDS = ("qpos", "qvel", "positions", "ctrl", "reached_step")


def flights(b, seed=0):
    """b hovering UAVs with waypoints 2-12 m away, per-slot gains and speed caps (as `take_params` gives)."""
    rng = np.random.default_rng(seed)
    pos = np.column_stack([rng.uniform(-30, 30, (b, 2)), rng.uniform(3, 40, b)]).astype(np.float32)
    uav = jax.vmap(UAVState.hover)(pos, rng.uniform(-np.pi, np.pi, b).astype(np.float32))
    step = rng.normal(size=(b, 3))
    step *= rng.uniform(2, 12, (b, 1)) / np.linalg.norm(step, axis=1, keepdims=True)
    gains = jax.tree.map(lambda x: jnp.full((b,), x, jnp.float32) * rng.uniform(0.8, 1.2, b).astype(np.float32),
                         ControllerGains())
    return uav, jnp.asarray(pos + step, jnp.float32), gains, jnp.asarray(rng.uniform(1, 3, b), jnp.float32)


def env_of(engine, chunk):
    ev = EV.Evaluator(EV.EvalConfig(engine=engine, batch_size=B, resolution=8, decision_time=2.0,
                                    flight_chunk=chunk))
    return ev.env


@pytest.mark.parametrize("engine", ["mjx", "rigid"])
def test_an_ended_chunk_is_not_flown_and_live_slots_never_see_it(engine):
    env = env_of(engine, CHUNK)
    fly = jax.jit(env.fly_batch)
    uav, waypoint, gains, speed = flights(B)
    everyone = fly(uav, waypoint, gains, speed, jnp.ones(B, bool))
    active = np.ones(B, bool)
    active[[1, 4, 5, 6, 7, 9]] = False           # chunk 1 has ended; chunks 0 and 2 each keep a live slot
    some = fly(uav, waypoint, gains, speed, jnp.asarray(active))
    flown = np.array([True] * 4 + [False] * 4 + [True] * 2)
    for f in FIELDS:
        a, b = np.asarray(getattr(everyone, f)), np.asarray(getattr(some, f))
        assert np.array_equal(a[flown], b[flown]), f      # bit for bit, the ended slots 1 and 9 included
    # the ended chunk hovers where it is: no thrust, never reached
    q = np.asarray(uav.qpos)
    assert np.array_equal(np.asarray(some.qpos)[~flown], q[~flown])
    assert np.array_equal(np.asarray(some.qvel)[~flown], np.asarray(uav.qvel)[~flown])
    assert np.array_equal(np.asarray(some.positions)[~flown],
                          np.broadcast_to(q[~flown, None, :3], (4, env.n_steps, 3)))
    assert not np.any(np.asarray(some.ctrl)[~flown]) and np.all(np.asarray(some.reached_step)[~flown] == -1)
    assert np.asarray(some.ctrl)[flown].min() >= 0 and np.asarray(some.ctrl)[flown].max() > 1.0   # they flew
    # every slot flies its own single-episode flight: the chunked batch, the one-vmap batch and the flight
    # alone agree to float rounding (as batch sizes do, docs/results.md)
    whole = jax.jit(env_of(engine, 0).fly_batch)(uav, waypoint, gains, speed, jnp.ones(B, bool))
    alone = jax.jit(env.fly)
    for i in range(B):
        pick = lambda x, i=i: x[i]  # noqa: E731
        one = alone(jax.tree.map(pick, uav), waypoint[i], jax.tree.map(pick, gains), speed[i])
        for f in FIELDS:
            ref = np.asarray(getattr(one, f))
            for got in (everyone, whole):
                np.testing.assert_allclose(np.asarray(getattr(got, f))[i], ref, atol=2e-4, rtol=1e-5, err_msg=f)
    start, end = (np.linalg.norm(np.asarray(x)[:, :3] - np.asarray(waypoint), axis=1) for x in (q, everyone.qpos))
    assert np.all(end < start - 0.5), (start, end)                  # each one flew towards its own waypoint


def test_flight_chunk_defaults_and_bad_values(capsys, tmp_path):
    # unset: chunks of 32 with MJX, one vmap with rigid physics (since 2026-12-23; one vmap for both before)
    assert EV.EvalConfig(engine="mjx").flight_chunk == 32 and EV.EvalConfig(engine="rigid").flight_chunk == 0
    assert EV.EvalConfig(engine="rigid", flight_chunk=16).flight_chunk == 16 and EV.EvalConfig().engine == "mjx"
    assert EV.EvalConfig(engine="rigid", flight_chunk=np.int64(8)).flight_chunk == 8
    assert type(EV.EvalConfig(flight_chunk=np.int64(8)).flight_chunk) is int                # config.json-ready
    assert EV.EvalConfig(flight_chunk=0) != EV.EvalConfig()                                 # another program
    for bad in (-1, True, 2.5, "4"):
        with pytest.raises(ValueError, match="flight_chunk must be an integer >= 0"):
            EV.EvalConfig(flight_chunk=bad)
    out = tmp_path / "run"
    assert cli.main(["run", "--flight-chunk", "-1", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("ttsjax: error: ") and "flight_chunk" in err[0], err
    assert not out.exists()


def test_a_run_written_before_flight_chunk_resumes_only_with_one_vmap(tmp_path):
    from test_metrics import random_records

    old = {"seed": 0, "eval": {"engine": "mjx", "streams": "crn", "flight_chunk": 0}}
    w = R.RunWriter(tmp_path, old, False, bootstrap=50)
    w.append(random_records(4, seed=3))
    w.finalize()

    def forget():                                           # as written before the field existed
        cfg = json.loads((tmp_path / "config.json").read_text())
        del cfg["eval"]["flight_chunk"]
        (tmp_path / "config.json").write_text(json.dumps(cfg))

    forget()
    R.RunWriter(tmp_path, old, True, bootstrap=50).close()    # it flew one vmap over the batch
    forget()
    with pytest.raises(R.ConfigMismatchError, match="eval.flight_chunk.*resume with --flight-chunk 0: what it ran"):
        R.RunWriter(tmp_path, {**old, "eval": {**old["eval"], "flight_chunk": 32}}, True)
