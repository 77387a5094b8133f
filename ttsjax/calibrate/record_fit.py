"""`ttsjax calibrate --from-record RUN_DIR`: the surrogate's knobs estimated from a real VLM's recorded calls
(docs/record_fit.md).

Input: a run made with `--vlm openai` (its record `vlm_calls.jsonl.gz`, its `decisions.parquet` and
`config.json`). Each recorded reply is joined with its decision (episode, step: the true position from the
parquet, the heading and hint from the prompt) and with the episode's facts (target, distractors, the
instruction's bearing), and the depth views at that pose are rebuilt (`states.DecisionStates`) for the visible
share of each object and the free distance along each reply. Then, per reply (a body-frame waypoint turned into
a world offset: horizontal angle phi, horizontal length h, vertical dz):

  first pass, phi: a mixture, fitted by maximum likelihood, of the surrogate's cases
    T  aims at the target:        phi ~ N(bearing to the target, bearing_noise)
    D  aims at a look-alike d:    phi ~ N(bearing to d, bearing_noise)
    H  follows the stage hint:    phi ~ N(hint direction, sigma_hint) (take off / landing: a vertical reply)
    B  flies by the instruction:  phi ~ N(the instruction's bearing, blind_bearing_noise)
    U  anything else (an obstacle turned it): uniform
  with the surrogate's weights: P(T) = (1 - Q) r(px, vf) where r = sigmoid((ln px - ln recog_px50) /
  recog_px_scale) * vf, px the target's apparent size at the record's image size, vf its visible share (so the
  recognition curve is read as a function of apparent size); P(D) = Q = 1 - prod_d (1 - p_confuse * similarity_d
  * r(px_d, vf_d)); H vs B by p_follow_hint (when a hint was given); U by an outlier share.
  first pass, h and dz: on replies that fly blind (posterior of H or B >= 0.9, a horizontal direction) and
    have room (free distance along the reply >= step cap + 5 m): h ~ LogNormal(ln step_median, step_sigma)
    censored at step_max (the largest h, when it is an atom); -dz ~ N(d, d / 2), d = down_bias (times
    notice_factor when the prompt had the safety notice: only the product is identified).
  refinement: the share of replies that repeat the plan under review or shorten it along itself (p_avoid
    under the surrogate); the slope of the reply on the plan among the others (anchor times the share of
    anchored answers: p_correct and anchor are not separately identified).
  parallel candidates: the correlation of the residual angles of two candidates of one request that fall in
    the same case (T or B), and of their log step lengths (the surrogate draws them independently: 0).

Intervals: a bootstrap over episodes (whole episodes resampled, every estimate refitted). Replies that cannot
be used are counted by reason, excluded and reported: a failed request, an unparsable reply (each parse reason),
a response without `usage` or with a malformed one, a call with no decision in the results, a prompt that is not
ttsjax's, a reply with the target within 5 m horizontally (its bearing is undefined).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
from scipy import optimize, special

from ttsjax.calibrate.states import DecisionStates, PromptError, read_prompt
from ttsjax.evaluation import knobs as knob_lib
from ttsjax.evaluation.env import bearing_direction
from ttsjax.evaluation.options import SettingsError
from ttsjax.policy import perception as perception_lib
from ttsjax.policy import proposers
from ttsjax.policy.vlm import parse, store
from ttsjax.sim import frames

RECORD_NAME = "vlm_calls.jsonl.gz"
NEAR_TARGET = 5.0          # m: horizontal distance under which the bearing to the target is undefined
VERTICAL = 0.05            # m: a reply whose horizontal length is below this is vertical
NEAR_OBSTACLE = 6.0       # m: free distance under which a direction counts as blocked (detours)
ROOM = 5.0                 # m beyond the step cap a blind reply needs free for its length to be uncut
CASES = ("T", "D", "H", "B", "U")
# (name in the fit vector, transform to the model value, its inverse)
_THETA = ("bearing_noise", "blind_bearing_noise", "sigma_hint", "p_other", "p_follow_hint", "recog_px50",
          "recog_px_scale", "p_confuse")


class RecordFitError(SettingsError):
    """RUN_DIR is not a run with a usable record (a user error: one `ttsjax: error:` line)."""


# ---- reading -------------------------------------------------------------------------------------------

def load_run(run_dir, record=None) -> dict:
    """config, record, decisions {(episode id, step): position (3,)}, episodes {id: Episode} of a VLM run.
    `record`: the call record's path (default: the one the run's config names, else RUN_DIR/vlm_calls.jsonl.gz)."""
    from ttsjax.evaluation.rescore import episodes_by_id

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RecordFitError(f"{run_dir} is not a folder")
    if not (run_dir / "config.json").exists():
        raise RecordFitError(f"{run_dir} is not a ttsjax run folder (no config.json)")
    try:
        config = json.loads((run_dir / "config.json").read_text())
    except ValueError as e:
        raise RecordFitError(f"{run_dir}/config.json is not JSON ({e})") from None
    if record is not None:
        record_path = Path(record)
        if not record_path.exists():
            raise RecordFitError(f"VLM record {record_path} does not exist")
    else:
        named = config.get("record") if isinstance(config.get("record"), str) else None
        record_path = Path(named) if named and Path(named).exists() else run_dir / RECORD_NAME
    if not record_path.exists():
        raise RecordFitError(f"{run_dir} has no VLM record ({record_path.name}): fit from a run made with "
                             "--vlm openai (it records every call), or name the record with --record PATH")
    try:
        record = store.read_record(record_path)
    except ValueError as e:
        raise RecordFitError(str(e)) from None
    if record.header is None:
        raise RecordFitError(f"{record_path} has no readable header line")
    dec_path = run_dir / "decisions.parquet"
    if not dec_path.exists():
        raise RecordFitError(f"{run_dir} has no decisions.parquet (is it a finished run? finish it with --resume)")
    table = pq.read_table(dec_path, columns=["episode_id", "step", "position"]).to_pydict()
    decisions = {(e, int(s)): np.asarray(p, float)
                 for e, s, p in zip(table["episode_id"], table["step"], table["position"], strict=True)}
    ids = sorted({e for e, _ in decisions})
    try:
        episodes = episodes_by_id(ids, config.get("splits", []), config)
    except (ValueError, KeyError, OSError) as e:
        raise RecordFitError(f"cannot read the run's episodes: {e}") from None
    missing = [i for i in ids if i not in episodes]
    if missing:
        raise RecordFitError(f"episodes of the run not found: {missing[:5]}")
    return {"config": config, "record": record, "record_path": str(record_path), "decisions": decisions,
            "episodes": {i: episodes[i] for i in ids}}


def call_rows(run: dict) -> tuple[list, dict]:
    """One row per usable reply (first pass: per choice; refinement: per call) and the counts of exclusions."""
    excluded = {k: 0 for k in ("request_failed", *[r for r in parse.REASONS if r not in ("ok", "request_failed")],
                               "usage_missing", "usage_malformed", "no_decision", "not_a_ttsjax_prompt")}
    cap = float(run["record"].header.get("cap", parse.CAP))
    last = {}
    for rec in run["record"].call_lines:                         # the last recorded call of each identity
        m = rec["meta"]
        try:
            ident = (m["episode_id"], int(m["step"]), m["phase"], int(m["round"]), int(m["index"]))
        except (KeyError, TypeError, ValueError):
            excluded["not_a_ttsjax_prompt"] += 1
            continue
        last[ident] = rec
    rows = []
    for (eid, step, phase, rnd, index), rec in last.items():
        reply = rec["reply"]
        texts = reply.get("texts") or []
        n = max(len(texts), int(rec.get("request", {}).get("n", 1) or 1))
        if (eid, step) not in run["decisions"]:
            excluded["no_decision"] += n
            continue
        if reply.get("error"):
            excluded["request_failed"] += n
            continue
        if reply.get("usage_missing") or reply.get("usage_malformed"):
            excluded["usage_missing" if reply.get("usage_missing") else "usage_malformed"] += n
            continue
        try:
            prompt = read_prompt(rec["request"]["messages"])
        except (PromptError, KeyError, TypeError, ValueError):
            excluded["not_a_ttsjax_prompt"] += n
            continue
        for i in range(n):
            got = parse.parse_waypoint(texts[i] if i < len(texts) else "", cap)
            if got.xyz is None:
                excluded[got.reason] += 1
                continue
            rows.append({"episode_id": eid, "step": step, "phase": phase, "round": rnd,
                         "index": index + i if phase == "propose" else index,
                         "position": run["decisions"][(eid, step)], "yaw": prompt["yaw"], "hint": prompt["hint"],
                         "notice": prompt["safety_notice"], "body": np.asarray(got.xyz, float),
                         "plan": prompt.get("plan")})
    return rows, excluded


# ---- per-decision facts --------------------------------------------------------------------------------

def _features_fn(vlm_px: float):
    def one(obs, info, dirs):
        def seen(points, valid, size, centre):
            observed, s, dist = proposers.observed_through(obs, points)
            vf = perception_lib.visible_fraction(observed, s, dist, valid)
            px = perception_lib.apparent_size_px(size, jnp.linalg.norm(centre - obs.position), vlm_px)
            return px, vf
        px_t, vf_t = seen(info.target_points, info.target_points_valid, info.target_size, info.target)
        px_d, vf_d = jax.vmap(seen)(info.distractor_points, info.distractor_points_valid, info.distractor_size,
                                    info.distractors)
        around = jnp.linspace(0.0, 2 * jnp.pi, 36, endpoint=False)
        ring = jnp.stack([jnp.cos(around), jnp.sin(around), jnp.zeros_like(around)], -1)   # (36, 3) horizontal
        return px_t, vf_t, px_d, vf_d, proposers.free_distance(obs, dirs), proposers.free_distance(obs, ring).min()
    return jax.jit(one)


def features(rows: list, run: dict) -> dict:
    """Arrays (one entry per row) of what the fit reads: angles (rad, world), lengths (m), apparent sizes (px)."""
    cfg = run["config"].get("eval", {})
    header = run["record"].header
    states = DecisionStates(list(run["episodes"].values()), cfg.get("resolution", 16), cfg.get("max_distractors"),
                            cfg.get("assistant", "L1"))
    fn = _features_fn(float(header.get("image_size", 256)))
    by_decision: dict = {}
    for k, r in enumerate(rows):
        by_decision.setdefault((r["episode_id"], r["step"]), []).append(k)
    n, dmax = len(rows), states.config.max_distractors
    out = {k: np.zeros(n) for k in ("phi", "h", "dz", "theta_t", "dist_t", "px_t", "vf_t", "theta_b", "free",
                                    "fan", "theta_h")}
    out.update({k: np.zeros((n, dmax)) for k in ("theta_d", "px_d", "vf_d", "sim_d")})
    out["valid_d"] = np.zeros((n, dmax), bool)
    out["hint"] = np.array([r["hint"] for r in rows], object)
    for (eid, step), ks in by_decision.items():
        r0 = rows[ks[0]]
        pos, yaw = r0["position"], r0["yaw"]
        world = np.array([frames.instruction_to_world(rows[k]["body"], pos, yaw) - pos for k in ks])
        horiz = np.linalg.norm(world[:, :2], axis=1)
        dirs = np.where(horiz[:, None] > 1e-6, np.c_[world[:, :2] / np.maximum(horiz, 1e-9)[:, None],
                                                     np.zeros(len(ks))], [[1.0, 0.0, 0.0]])
        obs = states.observation(eid, pos, yaw, step, r0["hint"])
        info = states.info(eid)
        px_t, vf_t, px_d, vf_d, free, fan = (np.asarray(a, float)
                                             for a in fn(obs, info, jnp.asarray(dirs, jnp.float32)))
        ep, arr = run["episodes"][eid], states.arrays(eid)
        rel_t = np.asarray(arr.target, float) - pos
        rel_d = np.asarray(arr.distractors, float) - pos
        bearing = bearing_direction(ep)
        hint_angle = {"cruise": 0.0, "left": math.pi / 2, "right": -math.pi / 2}.get(r0["hint"], 0.0)
        for j, k in enumerate(ks):
            out["phi"][k] = math.atan2(world[j, 1], world[j, 0])
            out["h"][k], out["dz"][k] = horiz[j], world[j, 2]
            out["theta_t"][k], out["dist_t"][k] = math.atan2(rel_t[1], rel_t[0]), float(np.hypot(*rel_t[:2]))
            out["px_t"][k], out["vf_t"][k], out["free"][k], out["fan"][k] = px_t, vf_t, free[j], fan
            out["theta_b"][k] = math.atan2(bearing[1], bearing[0])
            out["theta_h"][k] = yaw + hint_angle
            out["theta_d"][k] = np.arctan2(rel_d[:, 1], rel_d[:, 0])
            out["px_d"][k], out["vf_d"][k] = px_d, vf_d
            out["sim_d"][k] = np.asarray(arr.distractor_similarity, float)
            out["valid_d"][k] = np.asarray(arr.distractor_valid, bool)
    out["episode_id"] = np.array([r["episode_id"] for r in rows], object)
    return out


# ---- the first-pass mixture ----------------------------------------------------------------------------

def wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _wn(e, sigma):
    """Wrapped normal density of angles e (rad) with scale sigma (three windings)."""
    e = wrap_angle(e)
    return sum(np.exp(-0.5 * ((e + 2 * np.pi * k) / sigma) ** 2) for k in (-1, 0, 1)) / (sigma * math.sqrt(2 * np.pi))


def _unpack(x) -> dict:
    s = special.expit
    return {"bearing_noise": math.exp(x[0]), "blind_bearing_noise": math.exp(x[1]), "sigma_hint": math.exp(x[2]),
            "p_other": s(x[3]), "p_follow_hint": s(x[4]), "recog_px50": math.exp(x[5]),
            "recog_px_scale": math.exp(x[6]), "p_confuse": s(x[7])}


def _pack(p: dict) -> np.ndarray:
    lg = special.logit
    return np.array([math.log(p["bearing_noise"]), math.log(p["blind_bearing_noise"]), math.log(p["sigma_hint"]),
                     lg(p["p_other"]), lg(p["p_follow_hint"]), math.log(p["recog_px50"]),
                     math.log(p["recog_px_scale"]), lg(p["p_confuse"])])


def recognised(px, vf, px50, scale):
    size = special.expit((np.log(np.maximum(px, 1e-6)) - math.log(px50)) / scale)
    return np.where(vf > 0, size * vf, 0.0)


def case_likelihoods(f: dict, p: dict) -> dict:
    """Per row and case (CASES), prior weight times density of the reply. A vertical reply (no horizontal
    move) is a probability: following a take off / landing hint when it goes that way, else a move of no length
    (an obstacle ahead, the target reached) in any case but H, assumed equally likely in each."""
    vertical = f["h"] < VERTICAL
    rho = recognised(f["px_t"], f["vf_t"], p["recog_px50"], p["recog_px_scale"])
    q = p["p_confuse"] * np.clip(f["sim_d"], 0, 1) * recognised(f["px_d"], f["vf_d"], p["recog_px50"],
                                                                 p["recog_px_scale"]) * f["valid_d"]
    big_q = 1.0 - np.prod(1.0 - q, axis=1)
    share_d = q / np.maximum(q.sum(axis=1, keepdims=True), 1e-300)
    hinted = f["hint"] != "none"
    vhint = np.isin(f["hint"], ("take off", "landing"))
    ph = np.where(hinted, p["p_follow_hint"], 0.0)
    keep = 1.0 - p["p_other"]
    sb, sh, sn = p["bearing_noise"], p["sigma_hint"], p["blind_bearing_noise"]
    f_t = _wn(f["phi"] - f["theta_t"], sb)
    f_d = np.sum(share_d * _wn(f["phi"][:, None] - f["theta_d"], sb), axis=1)
    f_h = np.where(vhint, 0.0, _wn(f["phi"] - f["theta_h"], sh))
    f_b = _wn(f["phi"] - f["theta_b"], sn)
    up = np.where(f["hint"] == "take off", f["dz"] > 0, f["dz"] < 0)
    hint_move = vertical & vhint & up               # a vertical reply the way the hint says
    still = vertical & ~hint_move                   # a vertical reply of no length: 1 in each case but H
    ang = (~vertical).astype(float)
    out = {"T": keep * (1 - big_q) * rho * (f_t * ang + still),
           "D": keep * big_q * (f_d * ang + still),
           "H": keep * (1 - big_q) * (1 - rho) * ph * np.where(vertical, hint_move.astype(float), f_h),
           "B": keep * (1 - big_q) * (1 - rho) * (1 - ph) * (f_b * ang + still),
           "U": p["p_other"] * (ang / (2 * np.pi) + still)}
    return out


def _nll(x, f):
    lik = case_likelihoods(f, _unpack(x))
    return -float(np.sum(np.log(sum(lik.values()) + 1e-300)))


START = {"bearing_noise": 0.2, "blind_bearing_noise": 0.5, "sigma_hint": 0.05, "p_other": 0.05,
         "p_follow_hint": 0.3, "recog_px50": 12.0, "recog_px_scale": 0.5, "p_confuse": 0.3}
_BOUNDS = [(math.log(0.005), math.log(3.0)), (math.log(0.01), math.log(3.0)), (math.log(0.005), math.log(1.0)),
           (-9, 3), (-9, 9), (math.log(0.5), math.log(500.0)), (math.log(0.05), math.log(5.0)), (-9, 9)]


def fit_mixture(f: dict, start: dict | None = None) -> dict:
    """Maximum-likelihood mixture parameters (names `_THETA`) of first-pass replies `f` (`features` arrays)."""
    starts = [start] if start else [START, {**START, "recog_px50": 4.0, "bearing_noise": 0.1},
                                    {**START, "recog_px50": 30.0, "blind_bearing_noise": 1.0}]
    best = None
    for s in starts:
        res = optimize.minimize(_nll, _pack(s), args=(f,), method="L-BFGS-B", bounds=_BOUNDS)
        if best is None or res.fun < best.fun:
            best = res
    return _unpack(best.x)


def responsibilities(f: dict, p: dict) -> dict:
    lik = case_likelihoods(f, p)
    total = sum(lik.values()) + 1e-300
    return {c: lik[c] / total for c in CASES}


# ---- steps, drift, refinement, correlation ---------------------------------------------------------------

def fit_steps(h, capped_at: float | None) -> tuple[float, float]:
    """(median, sigma) of LogNormal step lengths h (m), right-censored at `capped_at` (None: no cap)."""
    h = np.asarray(h, float)
    cens = np.zeros(len(h), bool) if capped_at is None else h >= capped_at - 0.01
    y = np.log(np.maximum(h, 1e-3))

    def nll(x):
        mu, sig = x[0], math.exp(x[1])
        ll = special.log_ndtr(-(y[cens] - mu) / sig).sum() if cens.any() else 0.0
        ll += np.sum(-0.5 * ((y[~cens] - mu) / sig) ** 2 - math.log(sig))
        return -ll
    res = optimize.minimize(nll, [float(np.median(y)), math.log(max(float(np.std(y)), 0.05))], method="Nelder-Mead")
    return math.exp(res.x[0]), math.exp(res.x[1])


def step_cap(h) -> float | None:
    """The step cap: the largest length when at least 3 replies share it (within 1 cm), else None."""
    h = np.asarray(h, float)
    if len(h) == 0:
        return None
    top = h.max()
    return float(top) if np.sum(h >= top - 0.01) >= 3 else None


def fit_drop(drop) -> float:
    """d of drops ~ N(d, (d/2)^2) (m), maximum likelihood."""
    x = np.asarray(drop, float)

    def nll(d):
        s = max(abs(d) / 2, 1e-3)
        return float(np.sum(0.5 * ((x - d) / s) ** 2 + math.log(s)))
    lo, hi = min(x.min(), -0.01), max(x.max(), 0.01)
    return float(optimize.minimize_scalar(nll, bounds=(lo, hi), method="bounded").x)


def refinement_stats(rows: list) -> dict:
    """Share of refinements that keep or shorten the plan, and the slope of the reply on the plan among the rest
    (within each decision and round); on plans with a horizontal move (a vertical answer to a vertical plan is
    collinear with it whatever the refinement did)."""
    kept = shortened = 0
    changed: dict = {}
    rows = [r for r in rows if np.hypot(r["plan"][0], r["plan"][1]) >= VERTICAL]
    for r in rows:
        p, y = r["plan"], r["body"]
        if np.max(np.abs(y - p)) <= 0.011:
            kept += 1
            continue
        np_, ny = np.linalg.norm(p), np.linalg.norm(y)
        if np_ > 1e-6 and ny > 1e-6 and np.linalg.norm(np.cross(p, y)) / (np_ * ny) < 0.005 and ny < np_ \
                and float(p @ y) > 0:
            shortened += 1
            continue
        changed.setdefault((r["episode_id"], r["step"], r["round"]), []).append((p, y))
    dp, dy = [], []
    for pairs in changed.values():
        if len(pairs) < 2:
            continue
        ps, ys = np.array([a for a, _ in pairs]), np.array([b for _, b in pairs])
        dp.append(ps - ps.mean(0))
        dy.append(ys - ys.mean(0))
    slope = float(np.sum(np.concatenate(dp) * np.concatenate(dy)) / np.sum(np.concatenate(dp) ** 2)) if dp else math.nan
    n = len(rows)
    share = (kept + shortened) / n if n else math.nan
    return {"n": n, "kept": kept, "shortened": shortened, "p_keep_or_shorten": share, "anchor_slope": slope}


def candidate_correlation(f: dict, resp: dict, rows_idx: list, groups: list) -> dict:
    """Correlation of the residual angles of two candidates of one request in the same case (T or B)."""
    case = np.array(CASES)[np.argmax(np.stack([resp[c] for c in CASES]), axis=0)]
    ref = {"T": f["theta_t"], "B": f["theta_b"]}
    a, b = [], []
    for g in groups:
        for i in range(len(g)):
            for j in range(i + 1, len(g)):
                ci, cj = case[g[i]], case[g[j]]
                if ci == cj and ci in ref:
                    a.append(wrap_angle(f["phi"][g[i]] - ref[ci][g[i]]))
                    b.append(wrap_angle(f["phi"][g[j]] - ref[cj][g[j]]))
    a, b = np.asarray(a), np.asarray(b)
    r = float(np.sum(a * b) / math.sqrt(np.sum(a * a) * np.sum(b * b))) if len(a) > 2 else math.nan
    return {"pairs": len(a), "angle_correlation": r}


# ---- everything together -------------------------------------------------------------------------------

def _subset(f: dict, idx) -> dict:
    return {k: v[idx] for k, v in f.items()}


def estimate(f: dict, rows: list, propose_idx: np.ndarray, refine_rows: list, notice: bool, start=None,
             copy=None) -> dict:
    """Every estimate from the first-pass rows `propose_idx` of features `f` and the refinement rows. `copy`
    (one label per entry of propose_idx): which bootstrap copy of its episode a row belongs to (the parallel
    candidates of one request are the rows of one decision within one copy)."""
    fp = _subset(f, propose_idx)
    p = fit_mixture(fp, start)
    resp = responsibilities(fp, p)
    blind = (resp["B"] + resp["H"] >= 0.9) & (fp["h"] >= VERTICAL)
    cap = step_cap(fp["h"][blind])
    room = fp["free"] >= (cap if cap is not None else fp["h"][blind].max(initial=15.0)) + ROOM
    use = blind & room
    median, sigma = fit_steps(fp["h"][use], cap) if use.sum() >= 5 else (math.nan, math.nan)
    drop = fit_drop(-fp["dz"][use]) if use.sum() >= 5 else math.nan
    groups: dict = {}
    for k, i in enumerate(propose_idx):
        groups.setdefault((0 if copy is None else copy[k], rows[i]["episode_id"], rows[i]["step"]), []).append(k)
    corr = candidate_correlation(fp, resp, [], list(groups.values()))
    ref = refinement_stats(refine_rows)
    nf = proposers.SurrogateParams().notice_factor
    return {**p, "step_median": median, "step_sigma": sigma, "step_max": cap if cap is not None else math.nan,
            "drop": drop, "down_bias": drop / nf if notice else drop,
            "p_avoid": ref["p_keep_or_shorten"], "anchor_slope": ref["anchor_slope"],
            "candidate_angle_correlation": corr["angle_correlation"],
            "_n": {"first_pass": int(len(propose_idx)), "steps": int(use.sum()), "refine": ref["n"],
                   "pairs": corr["pairs"], "target_cases": float(resp["T"].sum()),
                   "blind_cases": float((resp["B"] + resp["H"]).sum()), "confused_cases": float(resp["D"].sum()),
                   "hinted_blind": float(((resp["B"] + resp["H"]) * (fp["hint"] != "none")).sum())},
            "_resp": resp, "_refine": ref}


MIN_CASES = 30   # replies (expected, from the mixture) a case needs before its estimates go into the knob file
# which case count each estimate rests on
RESTS_ON = {"bearing_noise": "target_or_look_alike", "recog_px50": "target", "recog_px_scale": "target",
            "p_confuse": "look_alike", "blind_bearing_noise": "blind", "p_follow_hint": "hinted_blind",
            "step_median": "steps", "step_sigma": "steps", "down_bias": "steps", "drop": "steps",
            "p_avoid": "refine", "anchor_slope": "refine", "candidate_angle_correlation": "pairs"}

# What each estimate is, and whether it goes into the knob file
ESTIMATES = {
    "bearing_noise": ("surrogate.bearing_noise", "rad: spread of the aim at a recognised target (or look-alike)"),
    "blind_bearing_noise": ("surrogate.blind_bearing_noise", "rad: spread around the instruction's bearing when "
                            "the target is not recognised"),
    "p_follow_hint": ("surrogate.p_follow_hint", "share of unrecognised-target replies that follow the hint"),
    "recog_px50": ("surrogate.recog_px50", "px at the record's image size: apparent size recognised half the time"),
    "recog_px_scale": ("surrogate.recog_px_scale", "width of the recognition curve in ln px"),
    "p_confuse": ("surrogate.p_confuse", "look-alike confusion (times similarity and the look-alike's recognition)"),
    "step_median": ("surrogate.step_median", "m: median step length of blind replies with room"),
    "step_sigma": ("surrogate.step_sigma", "log-sd of the step length"),
    "step_max": ("surrogate.step_max", "m: the step cap (the largest length, when it is an atom)"),
    "down_bias": ("surrogate.down_bias", "m: vertical drift per reply (drop / notice_factor when the prompt had "
                  "the safety notice)"),
    "p_avoid": ("surrogate.p_avoid", "share of refinements that repeat or shorten the plan"),
    "drop": (None, "m: mean drop per blind reply, as observed"),
    "sigma_hint": (None, "rad: spread around the hint direction (the surrogate has none)"),
    "p_other": (None, "share of first-pass replies none of the cases explains (obstacle turns, other)"),
    "anchor_slope": (None, "slope of a changed refinement on its plan = anchor x share anchored (p_correct and "
                     "anchor are not separately identified)"),
    "candidate_angle_correlation": (None, "correlation of two parallel candidates' residual angles (surrogate: 0)"),
}


def fit_record(run_dir, out_dir=None, *, bootstrap: int = 200, seed: int = 0, log=None, record=None) -> dict:
    """Fit a run's record; writes `fitted_knobs.json`, `record_fit.json`, `record_fit.md` in `out_dir`
    (default: RUN_DIR/record_fit). Returns the report (the JSON's content)."""
    log = log or (lambda line: None)
    run = load_run(run_dir, record)
    rows, excluded = call_rows(run)
    propose_idx = np.array([k for k, r in enumerate(rows) if r["phase"] == "propose"], int)
    refine_rows = [r for r in rows if r["phase"] == "refine" and r["plan"] is not None]
    if len(propose_idx) < 20:
        raise RecordFitError(f"{run_dir}: only {len(propose_idx)} usable first-pass replies (excluded: "
                             f"{ {k: v for k, v in excluded.items() if v} }); a fit needs at least 20")
    log(f"{len(rows)} usable replies; rebuilding {len({(r['episode_id'], r['step']) for r in rows})} decisions' views")
    f = features(rows, run)
    near = f["dist_t"] < NEAR_TARGET
    excluded["near_target"] = int(np.sum(near[propose_idx]))
    propose_idx = propose_idx[~near[propose_idx]]
    # at a decision with an obstacle nearer than NEAR_OBSTACLE in some horizontal direction, a reply may be a
    # detour around it: its angle says nothing about the bearing noises. Chosen by the state, not by the reply
    # (excluding detour-like replies only would bias the shares of the cases)
    detour = f["fan"] < NEAR_OBSTACLE
    excluded["near_obstacle"] = int(np.sum(detour[propose_idx]))
    propose_idx = propose_idx[~detour[propose_idx]]
    notice = bool(run["record"].header.get("safety_notice", True))
    point = estimate(f, rows, propose_idx, refine_rows, notice)
    log("point estimate done; bootstrap over episodes")
    rng = np.random.default_rng(seed)
    eps = sorted(run["episodes"])
    by_ep_p = {e: propose_idx[f["episode_id"][propose_idx] == e] for e in eps}
    by_ep_r = {e: [r for r in refine_rows if r["episode_id"] == e] for e in eps}
    start = {k: point[k] for k in _THETA}
    draws = []
    for _ in range(bootstrap):
        pick = rng.choice(len(eps), len(eps))
        idx = np.concatenate([by_ep_p[eps[i]] for i in pick])
        copy = np.concatenate([np.full(len(by_ep_p[eps[i]]), c) for c, i in enumerate(pick)])
        if len(idx) < 20:
            continue
        # a refinement's statistic pairs candidates within (episode, step, round): a copy gets its own step keys
        rrows = [{**r, "step": (c, r["step"])} for c, i in enumerate(pick) for r in by_ep_r[eps[i]]]
        draws.append(estimate(f, rows, idx, rrows, notice, start, copy))
    report = _report(run, run_dir, point, draws, excluded, rows, f, propose_idx)
    out = Path(out_dir) if out_dir else Path(run_dir) / "record_fit"
    out.mkdir(parents=True, exist_ok=True)
    knobs = {ESTIMATES[k][0]: v for k, v in report["estimates"].items()
             if ESTIMATES[k][0] and v["value"] is not None and v["cases"] >= MIN_CASES}
    knobs = {k: _clip(k, v["value"]) for k, v in knobs.items()}
    if "surrogate.recog_px50" in knobs:    # px50 is in pixels of the record's images; unwritten, keep the run's scale
        knobs["surrogate.vlm_px"] = float(run["record"].header.get("image_size", 256))
    if notice:
        knobs["surrogate.notice_factor"] = proposers.SurrogateParams().notice_factor
    knobs.update(run_detector_knobs(run["config"]))
    knob_lib.write_knob_file(out / "fitted_knobs.json", knobs,
                             fit={"source": "ttsjax calibrate --from-record", "run": str(run_dir),
                                  "record": run["record_path"]})
    from ttsjax.world.files import atomic_write_text
    atomic_write_text(out / "record_fit.json", json.dumps(report, indent=1, default=_json_default) + "\n")
    atomic_write_text(out / "record_fit.md", markdown(report))
    report["out"] = str(out)
    return report


def run_detector_knobs(config: dict) -> dict[str, float]:
    """The stop detector's knobs the recorded run flew with (its config.json), so that the surrogate standing in
    for the VLM meets the same detector (a knob file replaces the protocol's knob set: docs/protocol.md)."""
    out = {f"detector.{k}": float(config[k]) for k in knob_lib.STOP_FIELDS if config.get(k) is not None}
    ranges = knob_lib.knob_ranges()
    out.update({f"detector.{k}": float(v) for k, v in (config.get("detector_params") or {}).items()
                if f"detector.{k}" in ranges})
    return out


def _clip(name: str, value: float) -> float:
    r = knob_lib.knob_ranges()[name]
    lo, hi = r.get("low"), r.get("high")
    if lo is not None:
        value = max(value, lo + (1e-6 if r.get("low_open") else 0.0))
    if hi is not None:
        value = min(value, hi)
    return float(value)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o).__name__)


def _report(run, run_dir, point, draws, excluded, rows, f, propose_idx) -> dict:
    n = point["_n"]
    cases = {"target": n["target_cases"], "look_alike": n["confused_cases"],
             "target_or_look_alike": n["target_cases"] + n["confused_cases"], "blind": n["blind_cases"],
             "hinted_blind": n["hinted_blind"], "steps": n["steps"], "refine": n["refine"], "pairs": n["pairs"]}
    est = {}
    for k, (_, what) in ESTIMATES.items():
        v = point.get(k, math.nan)
        vals = np.array([d[k] for d in draws if np.isfinite(d.get(k, math.nan))])
        ok = np.isfinite(v)
        est[k] = {"value": float(v) if ok else None,
                  "ci": [float(np.quantile(vals, 0.025)), float(np.quantile(vals, 0.975))] if ok and len(vals) > 9
                  else None, "what": what, "knob": ESTIMATES[k][0],
                  "cases": float(cases.get(RESTS_ON.get(k, "blind"), 0.0))}
        if est[k]["knob"] and est[k]["cases"] < MIN_CASES:
            est[k]["knob_file"] = f"not written: {est[k]['cases']:.0f} replies of its case (< {MIN_CASES})"
    fp = _subset(f, propose_idx)
    resp = point["_resp"]
    bins = [0, 2, 4, 8, 16, 32, 64, 1e9]
    by_px = []
    for lo, hi in zip(bins[:-1], bins[1:], strict=True):
        m = (fp["px_t"] >= lo) & (fp["px_t"] < hi)
        if not m.any():
            continue
        t = resp["T"][m]
        err = wrap_angle(fp["phi"][m] - fp["theta_t"][m])
        by_px.append({"px": [lo, hi if hi < 1e9 else None], "replies": int(m.sum()), "visible_share": float(
            fp["vf_t"][m].mean()), "aimed_at_target": float(t.mean()),
            "rms_error_aimed": float(math.sqrt(np.sum(t * err ** 2) / t.sum())) if t.sum() > 0.5 else None,
            "rms_error_other": float(math.sqrt(np.sum((1 - t) * err ** 2) / (1 - t).sum()))
            if (1 - t).sum() > 0.5 else None})
    return {"format": "ttsjax.record-fit/1", "run": str(run_dir), "record": run["record_path"],
            "model": run["record"].header.get("model"), "image_size": run["record"].header.get("image_size"),
            "episodes": len(run["episodes"]), "replies_used": {"first_pass": point["_n"]["first_pass"],
                                                            "refine": point["_n"]["refine"],
                                                            "steps": point["_n"]["steps"],
                                                            "candidate_pairs": point["_n"]["pairs"]},
            "cases": {"target": point["_n"]["target_cases"], "look_alike": point["_n"]["confused_cases"],
                      "blind_or_hint": point["_n"]["blind_cases"]},
            "excluded": excluded, "record_dropped": list(run["record"].dropped), "bootstrap": len(draws),
            "estimates": est, "by_apparent_size": by_px, "refinement": point["_refine"],
            "not_identified": ["p_correct and anchor separately (only their product-like slope: anchor_slope)",
                               "refine_noise_scale, p_obstacle_aware, clear_margin, approach_margin, range_noise "
                               "(not fitted: kept at the run's values)",
                               "notice_factor (only down_bias x notice_factor is seen in a run with the notice)",
                               "recog_vis_power, confuse_power, unseen_px_factor (fixed at 1 / not fitted)",
                               "token counts (the record has them; the surrogate's token model is not fitted)"]}


def markdown(report: dict) -> str:
    lines = [f"# Record fit: {report['model']} ({report['run']})", "",
             f"{report['episodes']} episodes; replies used: {report['replies_used']}; bootstrap over episodes: "
             f"{report['bootstrap']} draws.", "", "| estimate | value | 95 % interval | replies | knob | what |",
             "|---|---|---|---|---|---|"]
    for k, e in report["estimates"].items():
        v = "n/a" if e["value"] is None else f"{e['value']:.4g}"
        ci = "n/a" if e["ci"] is None else f"[{e['ci'][0]:.4g}, {e['ci'][1]:.4g}]"
        knob = e["knob"] or "(report only)"
        if "knob_file" in e:
            knob += f" ({e['knob_file']})"
        lines.append(f"| {k} | {v} | {ci} | {e['cases']:.0f} | {knob} | {e['what']} |")
    lines += ["", "Excluded replies (counted, not used):", "", "| reason | replies |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in report["excluded"].items()]
    lines += ["", "First-pass replies by the target's apparent size:", "",
              "| px | replies | visible share | aimed at target | rms error, aimed (rad) | rms error, others (rad) |",
              "|---|---|---|---|---|---|"]
    for b in report["by_apparent_size"]:
        fmt = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
        hi = "" if b["px"][1] is None else b["px"][1]
        lines.append(f"| {b['px'][0]}-{hi} | {b['replies']} | {b['visible_share']:.2f} | {b['aimed_at_target']:.2f} "
                     f"| {fmt(b['rms_error_aimed'])} | {fmt(b['rms_error_other'])} |")
    lines += ["", "Not identified from a record:", ""] + [f"- {x}" for x in report["not_identified"]]
    if report["record_dropped"]:
        lines += ["", "The record reader dropped: " + "; ".join(report["record_dropped"])]
    return "\n".join(lines) + "\n"
