"""Training of the CMA policy: mixture NLL on the demonstrations, optax AdamW with warm-up + cosine decay,
seeded minibatches; the same network is trained for both modes:
  propose (mode 0): inputs without a candidate -> the expert waypoint;
  refine  (mode 1): the candidate under review = the expert waypoint perturbed (Gaussian, scale ~ U(0.5, 5) m
                    per sample, or with probability `p_random_candidate` a random plan: uniform direction,
                    length U(0, 12) m) -> the expert waypoint.
Each minibatch is split `refine_fraction` refine / rest propose. Validation uses fixed perturbations.

`label_check`: how much of the label a lookup table on the hint alone predicts, against a constant and the network
(validation poses; docs/learned.md "Does the hint give the label away?").

Checkpoint (`save_checkpoint` / `load_checkpoint`): `<dir>/params.msgpack` (flax.serialization) and
`<dir>/model.json` (model config, vocabulary size and hash, parameter count, training summary).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax

from ttsjax.policy.learned import cma
from ttsjax.sim.frames import world_to_body
from ttsjax.world import text
from ttsjax.world.paths import SCENES_DIR

DEFAULT_CHECKPOINT_DIR = SCENES_DIR / "models" / "cma"
CHECKPOINT_FORMAT = "ttsjax.cma/1"
BUILD_COMMAND = "python experiments/train_cma.py"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    steps: int = 3000
    batch_size: int = 256
    lr: float = 2e-3
    warmup: int = 100
    weight_decay: float = 1e-4
    clip_norm: float = 1.0
    refine_fraction: float = 0.5
    p_random_candidate: float = 0.2
    eval_every: int = 100
    val_max: int = 2048


def vocab_hash() -> str:
    return hashlib.sha256("\n".join(text.vocabulary()).encode()).hexdigest()[:16]


def model_inputs(data: dict) -> dict:
    """Demonstration arrays -> the network's per-sample inputs and the label (NumPy)."""
    yaw = data["yaw"].astype(np.float32)
    return {
        "depth": data["depth"],
        "instruction": data["instruction"].astype(np.int32),
        "hint": data["hint"].astype(np.int32),
        "bearing_body": np.asarray(world_to_body(data["bearing"], yaw, xp=np), np.float32),
        "altitude": data["position"][:, 2].astype(np.float32),
        "label": data["label"].astype(np.float32),
    }


def perturb(key, label, p_random: float):
    """Candidates under review: the label perturbed, or (with probability p_random) a random plan."""
    k_s, k_n, k_r, k_d, k_l = jax.random.split(key, 5)
    b = label.shape[0]
    sigma = jax.random.uniform(k_s, (b, 1), minval=0.5, maxval=5.0)
    noisy = label + sigma * jax.random.normal(k_n, label.shape)
    d = jax.random.normal(k_d, label.shape)
    d = d / jnp.linalg.norm(d, axis=-1, keepdims=True)
    rand = d * jax.random.uniform(k_l, (b, 1), maxval=12.0)
    return jnp.where(jax.random.uniform(k_r, (b, 1)) < p_random, rand, noisy)


def _forward(cfg, params, batch, candidate, mode):
    return cma.CMAPolicy(cfg).apply({"params": params}, batch["depth"], batch["instruction"], batch["hint"],
                                    batch["bearing_body"], batch["altitude"], candidate, mode)


def make_fns(cfg: cma.CMAConfig, tcfg: TrainConfig):
    sched = optax.warmup_cosine_decay_schedule(0.0, tcfg.lr, tcfg.warmup, max(tcfg.steps, tcfg.warmup + 1),
                                               end_value=tcfg.lr * 0.02)
    opt = optax.chain(optax.clip_by_global_norm(tcfg.clip_norm),
                      optax.adamw(sched, weight_decay=tcfg.weight_decay))

    def losses(params, batch, key):
        b = batch["label"].shape[0]
        mode = (jnp.arange(b) < int(round(tcfg.refine_fraction * b))).astype(jnp.int32)
        cand = perturb(key, batch["label"], tcfg.p_random_candidate)
        cand = jnp.where(mode[:, None] == 1, cand, 0.0)
        nll = cma.mixture_nll(*_forward(cfg, params, batch, cand, mode), batch["label"])
        return nll, mode

    def loss_fn(params, batch, key):
        nll, _ = losses(params, batch, key)
        return jnp.mean(nll)

    @jax.jit
    def step(params, opt_state, batch, key):
        loss, grads = jax.value_and_grad(loss_fn)(params, batch, key)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    @jax.jit
    def evaluate(params, batch, key):
        """Mean NLL of each mode and the greedy decoding's mean error (m) of each mode."""
        b = batch["label"].shape[0]
        cand = perturb(key, batch["label"], tcfg.p_random_candidate)
        out = {}
        for name, m, c in (("propose", 0, jnp.zeros_like(cand)), ("refine", 1, cand)):
            mode = jnp.full((b,), m, jnp.int32)
            logits, means, ls = _forward(cfg, params, batch, c, mode)
            out[f"{name}_nll"] = jnp.mean(cma.mixture_nll(logits, means, ls, batch["label"]))
            out[f"{name}_err_m"] = jnp.mean(jnp.linalg.norm(cma.greedy(logits, means, ls) - batch["label"], axis=-1))
        out["candidate_err_m"] = jnp.mean(jnp.linalg.norm(cand - batch["label"], axis=-1))
        return out

    return opt, step, evaluate


def train(data: dict, cfg: cma.CMAConfig | None = None, tcfg: TrainConfig = TrainConfig(), log=print,
          params=None):
    """Train on demonstrations (`demos.build_demos` output). Returns (params, history dict)."""
    cfg = cfg or cma.CMAConfig(vocab_size=len(text.vocabulary()), resolution=data["depth"].shape[-1])
    inputs = model_inputs(data)
    is_val = data["is_val"].astype(bool)
    tr_idx = np.flatnonzero(~is_val)
    va_idx = np.flatnonzero(is_val)
    rng = np.random.default_rng(tcfg.seed)
    if len(va_idx) > tcfg.val_max:
        va_idx = np.sort(rng.choice(va_idx, tcfg.val_max, replace=False))
    take = lambda idx: {k: jnp.asarray(v[idx]) for k, v in inputs.items()}  # noqa: E731
    val = take(va_idx) if len(va_idx) else None
    key = jax.random.PRNGKey(tcfg.seed)
    key, k_init = jax.random.split(key)
    params = params if params is not None else cma.init_params(cfg, k_init)
    opt, step, evaluate = make_fns(cfg, tcfg)
    opt_state = opt.init(params)
    hist = {"step": [], "train_loss": [], "val": [], "wall_s": []}
    t0 = time.perf_counter()
    order = rng.permutation(tr_idx)
    pos = 0
    run = []
    val_key = jax.random.PRNGKey(tcfg.seed + 12345)
    for s in range(1, tcfg.steps + 1):
        if pos + tcfg.batch_size > len(order):
            order, pos = rng.permutation(tr_idx), 0
        bidx = np.sort(order[pos: pos + tcfg.batch_size])
        pos += tcfg.batch_size
        key, k = jax.random.split(key)
        params, opt_state, loss = step(params, opt_state, take(bidx), k)
        run.append(loss)
        if s % tcfg.eval_every == 0 or s == tcfg.steps:
            tl = float(np.mean(jax.device_get(run)))
            run = []
            v = {k: float(x) for k, x in jax.device_get(evaluate(params, val, val_key)).items()} if val else {}
            hist["step"].append(s), hist["train_loss"].append(tl), hist["val"].append(v)
            hist["wall_s"].append(time.perf_counter() - t0)
            if log:
                log(f"step {s}/{tcfg.steps} train {tl:.3f} " + " ".join(f"{k} {x:.3f}" for k, x in v.items())
                    + f" ({time.perf_counter() - t0:.0f} s)")
    hist["train_seconds"] = time.perf_counter() - t0
    hist["n_train"], hist["n_val"] = int(len(tr_idx)), int(len(va_idx))
    return params, hist


def save_checkpoint(directory, cfg: cma.CMAConfig, params, extra: dict | None = None) -> Path:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "params.msgpack").write_bytes(flax.serialization.to_bytes(params))
    meta = {"format": CHECKPOINT_FORMAT, "model": cfg.to_dict(), "vocab_size": len(text.vocabulary()),
            "vocab_hash": vocab_hash(), "n_params": cma.count_params(params),
            "body_frame": "x forward, y left, z up (metres)"}
    meta.update(extra or {})
    (directory / "model.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return directory


class CheckpointMissing(FileNotFoundError):
    pass


def load_checkpoint(directory=None):
    """(CMAConfig, params) from a checkpoint folder; a clear error when it is missing or mismatched."""
    directory = Path(directory or DEFAULT_CHECKPOINT_DIR)
    pfile, mfile = directory / "params.msgpack", directory / "model.json"
    if not (pfile.exists() and mfile.exists()):
        raise CheckpointMissing(f"CMA checkpoint not found at {directory} (needs params.msgpack and model.json); "
                                f"build it with `{BUILD_COMMAND}`")
    meta = json.loads(mfile.read_text())
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{mfile}: format {meta.get('format')!r}, expected {CHECKPOINT_FORMAT!r}")
    if meta.get("vocab_hash") != vocab_hash():
        raise ValueError(f"{mfile}: the checkpoint's vocabulary (hash {meta.get('vocab_hash')}) differs from "
                         f"ttsjax.world.text's ({vocab_hash()}); retrain with `{BUILD_COMMAND}`")
    cfg = cma.CMAConfig.from_dict(meta["model"])
    template = cma.init_params(cfg, jax.random.PRNGKey(0))
    params = flax.serialization.from_bytes(template, pfile.read_bytes())
    return cfg, params


# ------------------------------------------------------------------------------------------ score weights

def fit_score_weights(data: dict, cfg: cma.CMAConfig, params, *, safety: str = "corridor", n_poses: int = 2048,
                      n_candidates: int = 6, steps: int = 300, lr: float = 0.05, seed: int = 0, log=print) -> dict:
    """Fit (w_obs, w_tar, w_prog) and alpha of `ttsjax.policy.scoring.score` by a differentiable surrogate of
    selection: for training poses, draw `n_candidates` proposals from the policy (sampled), take the softmax
    over the score totals as the selection distribution, and minimise the cross-entropy to the candidate
    closest to the expert waypoint (goal = the true target, goal_mode "oracle"). Weights = softplus(theta)
    (their overall scale acts as the inverse temperature), alpha = 1 + softplus(a). Reports the fitted values,
    the normalised weights, and top-1 accuracy / mean distance to the expert of the argmax pick for the fitted
    and the paper's (0.5, 0.3, 0.2, alpha 10) settings, on the train poses used and on held-out val poses."""
    from ttsjax.policy import scoring
    from ttsjax.sim import depth as depth_lib
    from ttsjax.sim.frames import body_to_world
    from ttsjax.world import episodes as episodes_lib

    eps = episodes_lib.load_split("train")
    rng = np.random.default_rng(seed)
    inputs = model_inputs(data)
    is_val = data["is_val"].astype(bool)

    def prepare(idx, key):
        b = {k: jnp.asarray(v[idx]) for k, v in inputs.items()}
        out = cma.CMAPolicy(cfg).apply({"params": params}, b["depth"], b["instruction"], b["hint"],
                                       b["bearing_body"], b["altitude"], jnp.zeros((len(idx), 3)),
                                       jnp.zeros(len(idx), jnp.int32))
        keys = jax.random.split(key, n_candidates)
        body = jnp.stack([cma.sample(k, *out) for k in keys], 1)                       # (B, C, 3)
        err = jnp.linalg.norm(body - b["label"][:, None], axis=-1)
        yaw = jnp.asarray(data["yaw"][idx])
        pos = jnp.asarray(data["position"][idx])
        cand = pos[:, None] + body_to_world(body, yaw[:, None])
        cam_pos, cam_mat = jax.vmap(depth_lib.camera_frames)(pos, yaw)
        goal = jnp.asarray(np.stack([eps[i].target_position for i in data["episode"][idx]]), jnp.float32)
        return dict(cand=cand, pos=pos, goal=goal, depth=b["depth"].astype(jnp.float32), cam_pos=cam_pos,
                    cam_mat=cam_mat, err=err, best=jnp.argmin(err, -1))

    def totals(th, d):
        w = jax.nn.softplus(th[:3])
        alpha = 1.0 + jax.nn.softplus(th[3])
        return scoring.score(d["cand"], d["pos"], d["goal"], d["depth"], weights=w, alpha=alpha, safety=safety,
                             cam_pos=d["cam_pos"], cam_mat=d["cam_mat"]).total

    def report(total, d):
        pick = jnp.argmax(total, -1)
        return {"top1": float(jnp.mean(pick == d["best"])),
                "picked_err_m": float(jnp.mean(jnp.take_along_axis(d["err"], pick[:, None], 1))),
                "oracle_err_m": float(jnp.mean(jnp.min(d["err"], -1))),
                "random_err_m": float(jnp.mean(d["err"]))}

    k_tr, k_va = jax.random.split(jax.random.PRNGKey(seed + 7))
    tr_pool = np.flatnonzero(~is_val)
    tr = prepare(np.sort(rng.choice(tr_pool, min(n_poses, len(tr_pool)), replace=False)), k_tr)
    va = prepare(np.sort(rng.choice(np.flatnonzero(is_val), min(n_poses, int(is_val.sum())), replace=False)), k_va)
    inv = lambda y: float(np.log(np.expm1(y)))  # noqa: E731
    th = jnp.asarray([inv(0.5), inv(0.3), inv(0.2), inv(9.0)], jnp.float32)
    opt = optax.adam(lr)
    state = opt.init(th)

    def loss(th):
        return jnp.mean(-jnp.take_along_axis(jax.nn.log_softmax(totals(th, tr), -1), tr["best"][:, None], 1))

    @jax.jit
    def step(th, state):
        v, g = jax.value_and_grad(loss)(th)
        u, state = opt.update(g, state)
        return optax.apply_updates(th, u), state, v

    l0 = float(loss(th))
    for _ in range(steps):
        th, state, v = step(th, state)
    w = np.asarray(jax.nn.softplus(th[:3]))
    paper = jnp.asarray([inv(0.5), inv(0.3), inv(0.2), inv(9.0)], jnp.float32)
    res = {"safety": safety, "goal_mode": "oracle", "n_poses_train": int(tr["pos"].shape[0]),
           "n_poses_val": int(va["pos"].shape[0]), "n_candidates": n_candidates,
           "weights": w.tolist(), "weights_normalised": (w / w.sum()).tolist(),
           "alpha": float(1.0 + jax.nn.softplus(th[3])), "ce_initial": l0, "ce_final": float(v),
           "fitted_train": report(totals(th, tr), tr), "fitted_val": report(totals(th, va), va),
           "paper_train": report(totals(paper, tr), tr), "paper_val": report(totals(paper, va), va)}
    if log:
        log(f"score fit ({safety}): {json.dumps(res)}")
    return res


# ------------------------------------------------------------------------------------------ label vs hint

def _horizontal_angle_deg(a, b):
    """Horizontal angle (deg, [0, 180]) between the xy parts of a and b (N, 3); NaN where either is ~0."""
    na, nb = np.linalg.norm(a[:, :2], axis=-1), np.linalg.norm(b[:, :2], axis=-1)
    cos = np.sum(a[:, :2] * b[:, :2], -1) / np.maximum(na * nb, 1e-12)
    ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return np.where((na > 1e-6) & (nb > 1e-6), ang, np.nan)


def _to_move_frame(data: dict, body):
    """(N, 3) body-frame vectors turned into the frame of each pose's last horizontal move (x along
    position - prev_position, y left, z up); poses without one (decision 0, or a move under 0.5 m) keep the
    body frame."""
    move = (data["position"] - data["prev_position"]).astype(np.float64)
    ok = (np.asarray(data["n_decisions"]) > 0) & (np.hypot(move[:, 0], move[:, 1]) > 0.5)
    rel = np.where(ok, data["yaw"].astype(np.float64) - np.arctan2(move[:, 1], move[:, 0]), 0.0)
    c, s = np.cos(rel), np.sin(rel)
    b = np.asarray(body, np.float64)
    return np.stack([c * b[:, 0] - s * b[:, 1], s * b[:, 0] + c * b[:, 1], b[:, 2]], -1)


def label_check(data: dict, hint_fields=("hint", "hint_lookahead"), cfg: cma.CMAConfig | None = None, params=None,
                batch: int = 512, frame: str = "body") -> dict:
    """How much of the label (body-frame expert waypoint, m) the hint alone gives away, on the validation poses.

    Predictors fitted on the training poses only and scored on all validation poses:
      * "constant": the mean training label (no input at all);
      * "lookup[<field>]": a lookup table hint -> mean training label of that hint (an unseen hint gets the
        constant), one per field of `hint_fields` ("hint": the input the network is trained on,
        "hint_lookahead": the legacy look-ahead hint at the same poses, for contrast);
      * "network" (when `params` is given): the CMA policy's greedy proposal (mode 0), all inputs.
    Each reports the mean Euclidean error (m), the mean horizontal-direction error (deg, poses whose label has
    a horizontal part) and, for the lookups, the fraction of the constant's squared error the table explains
    (R^2 = 1 - SSE_lookup / SSE_constant, over the 3 components).
    frame: "body" (default) fits and scores the labels as the network sees them (x along the yaw); "move" turns
    labels (and the network's proposals) into the frame of the pose's last move (`_to_move_frame`), the frame
    the baseline's turn rule reads (network errors are the same in both frames)."""
    if frame not in ("body", "move"):
        raise ValueError(f"frame must be 'body' or 'move', got {frame!r}")
    to_frame = (lambda v: np.asarray(v, np.float64)) if frame == "body" else (lambda v: _to_move_frame(data, v))  # noqa: E731
    is_val = data["is_val"].astype(bool)
    label = to_frame(data["label"])
    tr, va = label[~is_val], label[is_val]
    if len(va) == 0:
        raise ValueError("label_check needs validation poses")

    def score(pred):
        err = np.linalg.norm(pred - va, axis=-1)
        return {"err_m": float(err.mean()), "dir_err_deg": float(np.nanmean(_horizontal_angle_deg(pred, va)))}

    const = tr.mean(0)
    sse_const = float(np.sum((va - const) ** 2))
    out = {"frame": frame, "n_train": int(len(tr)), "n_val": int(len(va)),
           "mean_label_norm_m": float(np.linalg.norm(va, axis=-1).mean()),
           "constant": score(np.broadcast_to(const, va.shape))}
    for field in hint_fields:
        h = data[field].astype(np.int64)
        table = {int(k): tr[h[~is_val] == k].mean(0) for k in np.unique(h[~is_val])}
        pred = np.stack([table.get(int(k), const) for k in h[is_val]])
        res = score(pred)
        res["r2"] = 1.0 - float(np.sum((va - pred) ** 2)) / sse_const
        res["counts_val"] = {assistant_hint_name(k): int(np.sum(h[is_val] == k)) for k in np.unique(h[is_val])}
        out[f"lookup[{field}]"] = res
    if params is not None:
        inputs = model_inputs(data)
        idx = np.flatnonzero(is_val)
        preds = []
        for i in range(0, len(idx), batch):
            b = {k: jnp.asarray(v[idx[i:i + batch]]) for k, v in inputs.items()}
            n = len(idx[i:i + batch])
            mix = _forward(cfg, params, b, jnp.zeros((n, 3)), jnp.zeros(n, jnp.int32))
            preds.append(np.asarray(cma.greedy(*mix), np.float64))
        pred = np.zeros_like(label)
        pred[is_val] = np.concatenate(preds)
        pred = to_frame(pred)[is_val]
        res = score(pred)
        res["r2"] = 1.0 - float(np.sum((va - pred) ** 2)) / sse_const
        out["network"] = res
    return out


def assistant_hint_name(k) -> str:
    from ttsjax.sim.assistant import HINTS
    return HINTS[int(k)]
