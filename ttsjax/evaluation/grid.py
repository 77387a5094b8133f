"""Score-parameter grids: many (weights, alpha) configurations on the same episodes, with shared trajectories.

Configurations that differ only in the score's weights and alpha see the same observations, the same
proposals and the same random draws until the first decision at which they select different candidates:
every random stream depends on (seed, episode, decision) only, never on the configuration. So an episode
under C configurations is a tree: a node is one (episode, decision history) shared by the set of
configurations that made exactly those choices; each decision observes and proposes once per node, selects
under all C configurations at once (the configuration axis is a batch axis of the compiled program), and
flies once per distinct choice. The records a configuration gets are those `Evaluator.run` gives it alone,
up to float rounding: the two are different compiled programs, and a last-bit difference in a position can
flip a later near-tie (tests: identical on the CI episodes; experiment 6: 5 of 2,048 episode outcomes
differ, no configuration's SR changes). The work is the number of tree nodes instead of C x episodes x decisions.

    grid = ScoreGrid(evaluator)
    result = grid.run(episodes, base_params, weights (C, 3), alpha (C,))
    result.records[c]      # EpisodeRecords of configuration c, in episode order
    result.node_decisions  # decisions computed; result.naive_decisions: what C separate runs would compute
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ttsjax.evaluation import metrics as M
from ttsjax.evaluation.loop import TERM_RUNNING, TERMINATIONS, EvalParams, Evaluator
from ttsjax.policy import scoring
from ttsjax.world.episodes import Episode


@struct.dataclass
class _Position:
    """What `Environment.act` reads of an observation here: the position and the hint (the L2 deque)."""

    position: jax.Array
    hint: jax.Array


@struct.dataclass
class _Choice:
    waypoint: jax.Array
    tokens: jax.Array


@dataclasses.dataclass
class GridResult:
    """records[c]: configuration c's EpisodeRecords in episode order; node_decisions: decisions computed
    (tree nodes); naive_decisions: decisions C separate runs would compute; flights: waypoints flown;
    wall_s: seconds."""

    records: list[list[M.EpisodeRecord]]
    node_decisions: int
    naive_decisions: int
    flights: int
    wall_s: float


class _Arena:
    """Growable per-node storage of pytree rows (NumPy), addressed by node id."""

    def __init__(self, example):
        leaves, self.treedef = jax.tree.flatten(example)
        self.leaves = [np.zeros((1024,) + np.shape(x), np.asarray(x).dtype) for x in leaves]
        self.n = 0

    def add(self, rows) -> np.ndarray:
        leaves = jax.tree.leaves(rows)
        k = len(leaves[0])
        while self.n + k > len(self.leaves[0]):
            self.leaves = [np.concatenate([a, np.zeros_like(a)]) for a in self.leaves]
        for a, x in zip(self.leaves, leaves):
            a[self.n:self.n + k] = x
        ids = np.arange(self.n, self.n + k)
        self.n += k
        return ids

    def get(self, ids):
        return jax.tree.unflatten(self.treedef, [a[ids] for a in self.leaves])


class ScoreGrid:
    """Evaluates a grid of score weights x alpha over episodes with the evaluator's static config, sharing
    every trajectory prefix the configurations have in common. Needs a JAX-native proposer."""

    def __init__(self, evaluator: Evaluator, devices: int | None = None):
        """devices: how many local devices share each batch (default: all; on a CPU start Python with
        XLA_FLAGS=--xla_force_host_platform_device_count=N to get N host devices, one thread each). The batch
        size must be a multiple of it. Results do not depend on it."""
        if not evaluator.proposer.jax_native:
            raise ValueError("ScoreGrid needs a JAX-native proposer (a host proposer is called once per "
                             "decision; run its configurations with Evaluator.run_many)")
        self.ev = evaluator
        n = jax.local_device_count() if devices is None else devices
        if not 1 <= n <= jax.local_device_count():
            raise ValueError(f"devices={devices}: {jax.local_device_count()} local devices")
        if evaluator.config.batch_size % n:
            raise ValueError(f"batch_size {evaluator.config.batch_size} is not a multiple of {n} devices")
        if evaluator.config.depth_backend != "jax" and n > 1:
            raise ValueError("the host depth backend runs on one device: pass devices=1")
        self.devices = n
        if n == 1:
            self.mesh = None
            self._decide = jax.jit(self._decide_batch)
            self._act = jax.jit(self._act_batch)
        else:  # each device runs its slice of the batch (depth and collision loops are per-device threads)
            self.mesh = Mesh(np.array(jax.local_devices()[:n]), ("d",))
            d, r = PartitionSpec("d"), PartitionSpec()
            self._decide = jax.jit(jax.shard_map(self._decide_batch, mesh=self.mesh, in_specs=(r, d, d, r, r, r),
                                                 out_specs=d, check_vma=False))
            self._act = jax.jit(jax.shard_map(self._act_batch, mesh=self.mesh, in_specs=(r, d, d, d, d, d, d, r),
                                              out_specs=d, check_vma=False))

    def _replicate(self, tree):
        if self.mesh is None:
            return jax.device_put(tree)
        return jax.device_put(tree, NamedSharding(self.mesh, PartitionSpec()))

    @staticmethod
    def _per_slot(params: EvalParams, b: int) -> EvalParams:
        return jax.tree.map(lambda x: jnp.broadcast_to(jnp.asarray(x), (b,) + jnp.shape(x)), params)

    def _decide_batch(self, pool, ep_idx, state, base: EvalParams, weights, alpha):
        """Observe and propose once per node; the choice under every configuration: (B, C)."""
        env = self.ev.env
        eps = jax.tree.map(lambda x: x[ep_idx], pool)
        state, keys = env.split_keys(state)
        obs = env.observe(eps, state)
        dec = jax.vmap(env.decide)(keys[:, 1], eps, obs, self._per_slot(base, ep_idx.shape[0]))
        final = dec.candidates[:, -1]
        length, finite = scoring.step_length(final, obs.position)

        def choose(w, a):
            total, _ = scoring.combine(dec.scores.safety, dec.scores.alignment, length, finite, w, a)
            total = jnp.where(dec.valid, total, 2 * scoring.INVALID_SCORE)
            return jnp.argmax(total, axis=-1).astype(jnp.int32)

        choice = jax.vmap(choose, out_axes=1)(weights, alpha)
        return state, keys[:, 2], _Position(obs.position, obs.hint), final, choice, dec.tokens

    def _act_batch(self, pool, ep_idx, state, keys, position, waypoint, tokens, base: EvalParams):
        eps = jax.tree.map(lambda x: x[ep_idx], pool)
        return self.ev.env.act(keys, eps, state, position, _Choice(waypoint, tokens),
                       self._per_slot(base, ep_idx.shape[0]))

    def run(self, episodes: Sequence[Episode], base: EvalParams, weights, alpha, seed: int = 0,
            indices: Sequence[int] | None = None,
            progress: Callable[[int, int, int], None] | None = None) -> GridResult:
        """Evaluate configurations c = (weights[c], alpha[c]) (C of them; everything else from `base`) on
        `episodes`. `indices` (default 0..n-1) seed the episodes' random streams as in `Evaluator.run` (under
        `streams="legacy"`; "crn" keys an episode by its id), so
        configuration c's records are those of `Evaluator.run(episodes, base with c's score)` (up to float
        rounding, see the module docstring).
        `progress(node decisions so far, open nodes, finished (configuration, episode) pairs)`."""
        ev, cfg = self.ev, self.ev.config
        episodes = list(episodes)
        weights = np.asarray(weights, np.float32)
        alpha = np.asarray(alpha, np.float32)
        if weights.ndim != 2 or weights.shape[1] != 3 or alpha.shape != (len(weights),):
            raise ValueError(f"weights must be (C, 3) and alpha (C,), got {weights.shape} and {alpha.shape}")
        if not (np.all(np.isfinite(weights)) and np.all(np.isfinite(alpha)) and np.all(alpha > 0)):
            raise ValueError("weights must be finite and alpha finite and > 0")
        n_cfg, n_eps, b = len(weights), len(episodes), cfg.batch_size
        if n_eps == 0:
            return GridResult([[] for _ in range(n_cfg)], 0, 0, 0, 0.0)
        indices = list(range(n_eps)) if indices is None else list(indices)
        t0 = time.perf_counter()
        pads = ev.env.pads(episodes)
        items = [ev.env.load(e, i, pads) for i, e in enumerate(episodes)]
        pool = jax.tree.map(lambda *a: jnp.stack(a), *items)
        init = [jax.device_get(ev.env.init(it, seed, indices[i])) for i, it in enumerate(items)]
        states = _Arena(init[0])
        states.add(jax.tree.map(lambda *a: np.stack(a), *init))
        node_ep = list(range(n_eps))
        parent = [-1] * n_eps
        waypoint = [np.full(3, np.nan, np.float32)] * n_eps
        end_pos = [np.full(3, np.nan, np.float32)] * n_eps
        configs = {i: np.arange(n_cfg) for i in range(n_eps)}     # open nodes -> their configurations
        open_nodes = list(range(n_eps))
        leaf = np.full((n_cfg, n_eps), -1, np.int64)
        pool, w_dev, a_dev, base = self._replicate((pool, jnp.asarray(weights), jnp.asarray(alpha), base))
        flights = None                          # waypoints to fly: rows of the decided state and the choice
        flight_meta: list[tuple[int, int, np.ndarray]] = []       # (episode, parent node, configurations)
        pending: list[int] = []
        node_decisions = n_flights = finished = 0
        while open_nodes or pending:
            if open_nodes and len(pending) < b:
                batch, open_nodes = open_nodes[:b], open_nodes[b:]
                ids = np.array(batch + [batch[0]] * (b - len(batch)))
                state = states.get(ids)
                state = state.replace(active=state.active & (np.arange(b) < len(batch)))
                ep_idx = np.asarray([node_ep[i] for i in ids], np.int32)
                new_state, keys, pos, final, choice, tokens = jax.device_get(
                    self._decide(pool, ep_idx, state, base, w_dev, a_dev))
                node_decisions += len(batch)
                rows, cands = [], []
                for row, node in enumerate(batch):
                    mine = configs.pop(node)
                    picks = choice[row, mine]
                    for j in np.unique(picks):
                        rows.append(row)
                        cands.append(int(j))
                        flight_meta.append((int(ep_idx[row]), node, mine[picks == j]))
                rows, cands = np.array(rows), np.array(cands)
                kid = {"state": jax.tree.map(lambda a, r=rows: a[r], new_state), "key": keys[rows],
                       "position": jax.tree.map(lambda a, r=rows: a[r], pos), "waypoint": final[rows, cands],
                       "tokens": tokens[rows]}
                if flights is None:
                    flights = _Arena(jax.tree.map(lambda a: a[0], kid))
                pending += flights.add(kid).tolist()
                continue
            chunk, pending = pending[:b], pending[b:]
            ids = np.array(chunk + [chunk[0]] * (b - len(chunk)))
            f = flights.get(ids)
            st = f["state"].replace(active=f["state"].active & (np.arange(b) < len(chunk)))
            ep_idx = np.asarray([flight_meta[i][0] for i in ids], np.int32)
            out, end, _ = jax.device_get(self._act(pool, ep_idx, st, f["key"], f["position"], f["waypoint"],
                                                   f["tokens"], base))
            n_flights += len(chunk)
            new_ids = states.add(jax.tree.map(lambda a, n=len(chunk): a[:n], out))
            for i, fid in enumerate(chunk):
                e, par_node, cfgs = flight_meta[fid]
                node = int(new_ids[i])
                node_ep.append(e)
                parent.append(par_node)
                waypoint.append(f["waypoint"][i])
                end_pos.append(end[i])
                if out.active[i]:
                    configs[node] = cfgs
                    open_nodes.append(node)
                else:
                    leaf[cfgs, e] = node
                    finished += len(cfgs)
            if progress is not None:
                progress(node_decisions, len(open_nodes) + len(pending), finished)
        records = self._records(episodes, leaf, states, parent, waypoint, end_pos)
        naive = int(sum(r.decisions for rs in records for r in rs))
        return GridResult(records, node_decisions, naive, n_flights, time.perf_counter() - t0)

    @staticmethod
    def _records(episodes, leaf, states, parent, waypoint, end_pos):
        """Configuration x episode records by walking each leaf back to its root (one walk per leaf)."""
        cache: dict[int, M.EpisodeRecord] = {}
        out = []
        for c in range(leaf.shape[0]):
            recs = []
            for e, ep in enumerate(episodes):
                node = int(leaf[c, e])
                if node < 0:
                    raise RuntimeError(f"configuration {c} episode {ep.episode_id} did not finish")
                if node not in cache:
                    chain = []
                    n = node
                    while parent[n] >= 0:
                        chain.append(n)
                        n = parent[n]
                    chain.reverse()
                    f = states.get(node)
                    if int(f.termination) == TERM_RUNNING:
                        raise RuntimeError(f"leaf {node} is not terminal")
                    cache[node] = M.EpisodeRecord(
                        episode_id=ep.episode_id, split=ep.split, difficulty=ep.difficulty,
                        target=ep.target_position, reference_path=ep.reference_path,
                        reference_length=ep.reference_length,
                        path=np.concatenate([np.asarray(ep.start_pos, float)[None],
                                             np.array([end_pos[i] for i in chain], float).reshape(-1, 3)]),
                        waypoints=np.array([waypoint[i] for i in chain]).reshape(-1, 3),
                        stop_index=int(f.stop_index), stop_position=f.stop_position, collision=bool(f.collision),
                        termination=TERMINATIONS[int(f.termination)], tokens=int(f.tokens), decisions=len(chain))
                recs.append(cache[node])
            out.append(recs)
        return out
