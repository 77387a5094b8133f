"""The decision step kept on disk as a serialized `jax.export` artifact, so a new process skips tracing and
lowering it: with a warm compilation cache those are most of the first decision (default run, MJX, 16²: trace
2.1 s, lower 0.6 s, loading the compiled program 0.7 s, running it 0.1 s; first decision 0.99 s stored against
3.38 s jitted, results/README.md). On by default in `Evaluator` (TTSJAX_STORED_STEP=0 turns it off).

`StoredStep(jitted, folder, salt)` is called like the jitted function. Per call signature (the arguments'
tree structure, shapes, dtypes and weak types) it looks for `folder/<key>.jaxexport`: found, it loads the
`jax.export.Exported` (pickled, less its vjp builder: `jax.export.serialize` needs the flatbuffers package)
and calls it, jitted (XLA compiles the module once, through the persistent cache like any program); missing,
it exports the function (one trace), writes the artifact atomically and uses it. Every call commits its
arguments to the default device first: a jitted call keys on that, and the outputs of one step (committed)
fed to the next had made `jax.jit(exported.call)` compile the whole module a second time at the second
decision, 10 s of a cold run (the "2-3x slower compile" that had kept the store opt-in until 2026-12-23; the
exported module itself compiles as fast as the jitted step: 9.8 s against 10.3 s, default run, MJX). The key
hashes `salt` and the signature; the evaluator's salt holds everything else the trace depends on: the digest
of every file of the ttsjax package (`package_digest`), the jax, jaxlib and mujoco versions, the backend,
the x64 flag, the static config, the quadrotor and the proposer's settings. Only pure JAX steps are stored
(no host callback: not a host proposer, not the MuJoCo depth backend), and not for an evaluator made with
share=False (code that changes its env after construction, which the salt cannot see). A stored artifact that
cannot be read is ignored and rewritten. Results are those of the jitted step (tests/test_aot.py compares them).

Tried and dropped (2026-12-23, jax 0.10.2, CPU): storing the compiled executable instead
(`jax.experimental.serialize_executable`, which would also skip the lowering and the cache lookup). A toy
function and the rigid 8² step at batch 1 loaded and ran in a new process, but the default MJX run's step
failed at its first call after loading, "NOT_FOUND: Function wrapped_broadcast.25 not found", whether it had
been compiled afresh or loaded from the persistent cache (which passes its compile options to
`deserialize_executable`; that API does not).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import pickle
import threading
from pathlib import Path

import jax
import numpy as np

from ttsjax.world.files import atomic_write

SUFFIX = ".jaxexport"


@functools.lru_cache(maxsize=1)
def package_digest() -> str:
    """sha256 of every file of the installed ttsjax package (relative path and bytes), bytecode excluded."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc":
            h.update(p.relative_to(root).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def environment_salt(*parts) -> str:
    """What, besides the code and the arguments, a trace depends on, as one string."""
    import jaxlib
    import mujoco

    return repr((package_digest(), jax.__version__, jaxlib.__version__, mujoco.__version__, jax.default_backend(),
                 bool(jax.config.jax_enable_x64), *parts))


def _signature(leaves) -> tuple:
    return tuple((tuple(np.shape(x)), str(np.asarray(x).dtype if not hasattr(x, "dtype") else x.dtype),
                  bool(getattr(x, "weak_type", False))) for x in leaves)


class StoredStep:
    """`jitted` through serialized exports in `folder` (see the module docstring); `folder` None: plain jit.
    `stats` counts {"loaded", "exported"} artifacts."""

    def __init__(self, jitted, folder, salt: str):
        self.jitted, self.salt = jitted, salt
        self.folder = Path(folder) if folder is not None else None
        self._calls: dict = {}
        self._lock = threading.Lock()       # the loop and its tail-compile thread: one export per signature
        self._device = jax.devices()[0]     # where every call's arguments are committed (__call__)
        self.stats = {"loaded": 0, "exported": 0}

    def __call__(self, *args):
        args = jax.device_put(args, self._device)     # committed, as the outputs it is fed next (docstring)
        if self.folder is None:
            return self.jitted(*args)
        leaves, tree = jax.tree.flatten(args)
        sig = (tree, _signature(leaves))
        entry = self._calls.get(sig)
        if entry is None:
            with self._lock:
                entry = self._calls.get(sig)
                if entry is None:
                    entry = self._calls[sig] = self._load_or_export(tree, leaves, sig)
        call, _ = entry
        return call(*args)

    def _path(self, sig) -> Path:
        key = hashlib.sha256(repr((self.salt, str(sig[0]), sig[1])).encode()).hexdigest()[:32]
        return self.folder / f"{key}{SUFFIX}"

    def _load_or_export(self, tree, leaves, sig):
        path = self._path(sig)
        if path.exists():
            try:
                exported = pickle.loads(path.read_bytes())
                if not isinstance(exported, jax.export.Exported):
                    raise TypeError(type(exported))
                self.stats["loaded"] += 1
                return jax.jit(exported.call), exported.out_tree
            except Exception:  # noqa: BLE001 - a torn or foreign file: export again below
                pass
        specs = [jax.ShapeDtypeStruct(np.shape(x), x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype,
                                      weak_type=bool(getattr(x, "weak_type", False))) for x in leaves]
        exported = jax.export.export(self.jitted)(*jax.tree.unflatten(tree, specs))
        try:
            # Exported is a dataclass; its vjp builder (a local function, for differentiation, not used here)
            # is what pickle cannot take. jax.export.serialize would need the flatbuffers package.
            data = pickle.dumps(dataclasses.replace(exported, _get_vjp=None))
        except Exception:  # noqa: BLE001 - another jax: keep the export in memory only
            data = None
        if data is not None:
            self.folder.mkdir(parents=True, exist_ok=True)
            atomic_write(path, lambda tmp: tmp.write_bytes(data))
        self.stats["exported"] += 1
        return jax.jit(exported.call), exported.out_tree
