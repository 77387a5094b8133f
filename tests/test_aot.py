"""The stored decision step (`ttsjax.evaluation.aot.StoredStep`): exported once per signature, loaded by a new
instance (a new process) without tracing, with the jitted function's results bit for bit; a new salt or a new
signature exports again; a torn artifact is rewritten; the evaluator stores only pure JAX steps."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import step_programs
from flax import struct

from ttsjax.evaluation import aot
from ttsjax.evaluation import loop as EV
from ttsjax.world import episodes


@struct.dataclass
class Pair:
    a: jax.Array
    b: jax.Array


def toy(p: Pair, w):
    """A pytree in, a pytree out, reductions and a loop (rounding-sensitive)."""
    x = jax.lax.fori_loop(0, 5, lambda i, x: jnp.sin(x) * w + jnp.sum(p.b) / (i + 1), p.a)
    return {"x": x, "pair": Pair(a=jnp.cumsum(x), b=p.b @ p.b.T)}, jnp.linalg.norm(x)


def same(a, b) -> bool:
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.fixture()
def args():
    rs = np.random.default_rng(0)
    return Pair(a=rs.normal(size=(7,)).astype(np.float32), b=rs.normal(size=(3, 4)).astype(np.float32)), \
        np.float32(0.7)


def test_export_then_load_gives_the_jitted_results(tmp_path, args):
    want = jax.jit(toy)(*args)
    first = aot.StoredStep(jax.jit(toy), tmp_path, "salt")
    assert same(first(*args), want) and first.stats == {"loaded": 0, "exported": 1}
    assert same(first(*args), want) and first.stats == {"loaded": 0, "exported": 1}   # kept in memory
    files = list(tmp_path.glob(f"*{aot.SUFFIX}"))
    assert len(files) == 1
    second = aot.StoredStep(jax.jit(lambda *a: pytest.fail("traced the function")), tmp_path, "salt")
    assert same(second(*args), want) and second.stats == {"loaded": 1, "exported": 0}


def test_a_new_salt_or_signature_exports_again_and_a_torn_file_is_rewritten(tmp_path, args):
    aot.StoredStep(jax.jit(toy), tmp_path, "salt")(*args)
    other = aot.StoredStep(jax.jit(toy), tmp_path, "other code")
    other(*args)
    longer = (args[0].replace(a=np.zeros(9, np.float32)), args[1])
    other(*longer)
    assert other.stats == {"loaded": 0, "exported": 2} and len(list(tmp_path.glob(f"*{aot.SUFFIX}"))) == 3
    for f in tmp_path.glob(f"*{aot.SUFFIX}"):
        f.write_bytes(f.read_bytes()[:50])
    again = aot.StoredStep(jax.jit(toy), tmp_path, "salt")
    assert same(again(*args), jax.jit(toy)(*args)) and again.stats == {"loaded": 0, "exported": 1}
    assert aot.StoredStep(jax.jit(toy), tmp_path, "salt")(*args) is not None


def test_no_folder_is_the_plain_jit(args):
    step = aot.StoredStep(jax.jit(toy), None, "")
    assert same(step(*args), jax.jit(toy)(*args)) and step.stats == {"loaded": 0, "exported": 0}


def test_the_package_digest_covers_the_code():
    d = aot.package_digest()
    assert len(d) == 64 and d == aot.package_digest()
    assert aot.environment_salt("x") != aot.environment_salt("y")


def test_committed_arguments_after_uncommitted_ones_compile_the_stored_step_once(tmp_path, args):
    """The loop feeds a step's (committed) outputs to the next call: the exported module must not be compiled
    again for them (it was, at every cold run's second decision, until the arguments were committed)."""
    step = aot.StoredStep(jax.jit(toy), tmp_path, "salt")
    first = step(*args)                                              # NumPy arguments (uncommitted)
    again = step(*jax.device_put(args, jax.devices()[0]))            # committed, as the loop's next call
    assert same(first, again) and len(step._calls) == 1
    (call, _), = step._calls.values()
    assert call._cache_size() == 1 and step_programs(step) == 1
    step(*(args[0].replace(a=np.zeros(9, np.float32)), args[1]))     # a new signature: a second program
    assert step_programs(step) == 2
    plain = aot.StoredStep(jax.jit(lambda *a: toy(*a)), None, "")   # a function of its own (jit caches per function)
    plain(*args)
    plain(*jax.device_put(args, jax.devices()[0]))
    assert step_programs(plain) == 1


def test_two_threads_store_one_signature_once(tmp_path, args):
    """The loop and its tail-compile thread may ask for one signature at once: one export, one file, the same
    results (two threads had written one temporary file and one of them failed)."""
    import threading

    step = aot.StoredStep(jax.jit(toy), tmp_path, "salt")
    barrier, out, errors = threading.Barrier(2), [], []

    def call():
        barrier.wait()
        try:
            out.append(step(*args))
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=call) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(out) == 2 and same(out[0], out[1]) and same(out[0], jax.jit(toy)(*args))
    assert step.stats == {"loaded": 0, "exported": 1} and len(list(tmp_path.iterdir())) == 1


CHILD = """
import json, sys
import numpy as np
from ttsjax.cli.common import setup_jax
setup_jax()
from ttsjax.evaluation import loop as EV
from ttsjax.world import episodes
ev = EV.Evaluator(EV.EvalConfig(**json.loads(sys.argv[1])))
eps = episodes.load_split("ci_ts")[:2]
paths = [np.asarray(r.path).tolist() for rs, _ in ev.run(eps, ev.default_params()) for r in rs]
print(json.dumps({"stats": ev.step.stats, "paths": paths}))
"""


def test_the_evaluator_stores_pure_jax_steps_and_a_new_process_loads_them(monkeypatch):
    import json
    import os
    import subprocess
    import sys

    folder = jax.config.jax_compilation_cache_dir         # conftest: the session's temporary cache
    assert folder
    # tests/test_batch_invariance.py's configuration at batch 1 (its program is in the session's cache)
    cfg = dict(proposer="surrogate", p_max=2, s_max=2, engine="rigid", resolution=8, max_decisions=12,
               decision_time=3.0, batch_size=1)
    ev = EV.Evaluator(EV.EvalConfig(**cfg))
    assert ev.step.folder == Path(folder) / "ttsjax-steps"                       # on by default
    assert EV.Evaluator(EV.EvalConfig(**cfg, depth_backend="mujoco")).step.folder is None
    assert EV.Evaluator(EV.EvalConfig(**{**cfg, "proposer": "cma"})).step.folder is None
    assert EV.Evaluator(EV.EvalConfig(**cfg), share=False).step.folder is None    # its env may be changed
    assert EV.Evaluator(EV.EvalConfig(**{**cfg, "resolution": 16})).step.salt != ev.step.salt
    monkeypatch.setenv("TTSJAX_STORED_STEP", "0")
    assert EV.Evaluator(EV.EvalConfig(**{**cfg, "max_decisions": 13})).step.folder is None
    # the stored step's decisions are the plain jit's, bit for bit, in this process and in a new one
    eps = episodes.load_split("ci_ts")[:2]
    stored = [r.path for rs, _ in ev.run(eps, ev.default_params()) for r in rs]   # batch 1: refills, no tail
    assert ev.step.stats["exported"] + ev.step.stats["loaded"] == 1
    plain = EV.Evaluator(EV.EvalConfig(**cfg), share=False)
    want = [r.path for rs, _ in plain.run(eps, plain.default_params()) for r in rs]
    assert len(stored) == 2 and all(np.array_equal(a, b) for a, b in zip(stored, want))
    env = {**os.environ, "TTSJAX_STORED_STEP": "1"}       # this process's cache folder: the same salt
    out = subprocess.run([sys.executable, "-c", CHILD, json.dumps(cfg)], capture_output=True, text=True, env=env,
                         check=True)
    child = json.loads(out.stdout.strip().splitlines()[-1])
    assert child["stats"] == {"loaded": 1, "exported": 0}, child["stats"]         # no trace
    assert all(np.array_equal(np.asarray(a), b) for a, b in zip(child["paths"], want))
