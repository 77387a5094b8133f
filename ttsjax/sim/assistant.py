"""The baseline's assistant: stage hints (take off / landing / left / right / cruise) at several levels.

A level name maps to a rule (`LEVEL_RULES`); the level is static (chosen when the evaluator is built).

  "L1" (rule "gt"):   the baseline's own L1 hint at every decision, exactly as TravelUAV computes it
          (`Assist.get_assist_notice_with_gt` with `always_help`): see `gt_hint` (host, NumPy) and
          `gt_hint_index` (JAX) for the rule and the quirks it keeps. It reads the reference path resampled
          every metre (`densify`), as the baseline's recorded trajectory is.
  "L2" (rule "gt_l2"):   the baseline's L2: the same hint, only when `l2_help` says help is due
          (`Assist.judge_helps` + the deque rule of `Assist.get_assist_notice`); otherwise no hint.
  "L3" (rule "depth"):   rules on depth (no reference path): front central depth < 10 m -> turn to the side
          view with more room; a side view < 7 m -> turn away from it; down view < 7 m -> take off; else cruise.
  "none": never a hint.
  "L1_lookahead" (rule "ahead", the legacy protocol's L1):   a hint at every decision from the reference
          path: the direction from the UAV to the point `lookahead` metres further along the path than the
          path point nearest to it: take off / landing when that point is more than 3 m above / below and the
          climb is steeper than 1 in 2; else left / right when it lies more than 30 degrees off the heading;
          else cruise. (Not the baseline's rule: it hands a policy the direction of the path ahead.)
  "L2_lookahead" (rule "ahead_l2"):   that hint, but only when triggered: at the first decision, or when the
          UAV is more than `trigger_distance` from the reference path; otherwise no hint.
The baseline's rules are written up in docs/protocol.md ("Hints (assistant levels)").
Pure single-episode functions, except `gt_hint` (host-side NumPy, for logs and tests).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ttsjax.sim.views import clean_depth, roi_mask

# The hint vocabulary (the baseline's L1 assistant): an observation's `hint` is an index into HINTS.
HINTS = ("none", "take off", "landing", "left", "right", "cruise")
HINT_NONE, HINT_TAKEOFF, HINT_LANDING, HINT_LEFT, HINT_RIGHT, HINT_CRUISE = range(6)
# Level name -> rule.
LEVEL_RULES = {"L1": "gt", "L2": "gt_l2", "L3": "depth", "none": "none", "L1_lookahead": "ahead",
               "L2_lookahead": "ahead_l2"}
LEVELS = tuple(LEVEL_RULES)
# The baseline's reference is its recorded trajectory, one point per logged frame (about a metre apart); ours
# are the planner's corner points (median 17 m apart, up to ~490 m). The baseline's rules ("take the first
# point more than 3 m away") read a dense path, so the "gt" rules get the reference resampled at this spacing.
GT_PATH_SPACING = 1.0


def densify(path, spacing: float = GT_PATH_SPACING) -> np.ndarray:
    """(Q, 3) the polyline `path` (P, 3) resampled every `spacing` metres of arc length, its corners and last
    point kept (each segment is cut into ceil(length / spacing) equal pieces)."""
    p = np.asarray(path, np.float64).reshape(-1, 3)
    out = [p[:1]]
    for a, b in zip(p[:-1], p[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / spacing - 1e-9)))
        out.append(a + (np.arange(1, n + 1)[:, None] / n) * (b - a))
    return np.concatenate(out)


def level_reference(level: str, path) -> np.ndarray:
    """The reference path the hint of `level` reads: dense (`densify`) for the baseline's rules, the planner's
    polyline for the look-ahead ones (they interpolate it themselves)."""
    if level not in LEVELS:
        raise ValueError(f"unknown assistant level {level!r}; valid: {LEVELS}")
    return densify(path) if LEVEL_RULES[level] in ("gt", "gt_l2") else np.asarray(path)


def _path_hint(position, yaw, path, path_valid, lookahead):
    """Hint toward the reference path point `lookahead` metres (of arc length) beyond the point of the path
    nearest to the UAV, and the distance from the UAV to the path."""
    seg = jnp.linalg.norm(jnp.diff(path, axis=0), axis=-1)
    seg = jnp.where(path_valid[1:], seg, 0.0)
    arc = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])
    a, b = path[:-1], path[1:]
    t = jnp.clip(jnp.sum((position - a) * (b - a), -1) / jnp.maximum(seg * seg, 1e-9), 0.0, 1.0)
    d = jnp.where(path_valid[1:], jnp.linalg.norm(a + t[:, None] * (b - a) - position, axis=-1), jnp.inf)
    d = jnp.concatenate([d, jnp.linalg.norm(path[:1] - position, axis=-1)])   # a one-point path
    nearest = jnp.argmin(d)
    near_arc = jnp.where(nearest < seg.shape[0], arc[jnp.minimum(nearest, seg.shape[0] - 1)]
                         + t[jnp.minimum(nearest, seg.shape[0] - 1)] * seg[jnp.minimum(nearest, seg.shape[0] - 1)],
                         0.0)
    last = jnp.max(jnp.where(path_valid, jnp.arange(path.shape[0]), 0))
    goal_arc = jnp.minimum(near_arc + lookahead, arc[last])
    i = jnp.clip(jnp.searchsorted(arc, goal_arc, side="right") - 1, 0, jnp.maximum(last - 1, 0))
    frac = jnp.clip((goal_arc - arc[i]) / jnp.maximum(seg[jnp.minimum(i, seg.shape[0] - 1)], 1e-6), 0.0, 1.0)
    ahead_point = path[i] + frac * (path[jnp.minimum(i + 1, last)] - path[i])
    v = ahead_point - position
    horiz = jnp.linalg.norm(v[:2])
    rel = jnp.arctan2(v[1], v[0]) - yaw
    rel = jnp.arctan2(jnp.sin(rel), jnp.cos(rel))
    vertical = (jnp.abs(v[2]) > 3.0) & (jnp.abs(v[2]) > 0.5 * horiz)
    hint = jnp.where(vertical, jnp.where(v[2] > 0, HINT_TAKEOFF, HINT_LANDING),
                     jnp.where(rel > jnp.pi / 6, HINT_LEFT, jnp.where(rel < -jnp.pi / 6, HINT_RIGHT, HINT_CRUISE)))
    return hint.astype(jnp.int32), d[nearest]


def central_depth(depth):
    """(K,) each view's minimum depth (m) over its central region of interest, the middle half of each axis
    (the baseline's `depth_detection`: rows and columns 64..191 of 256), after `clean_depth`. depth (K, H, W)
    in the view order front, left, right, rear, down."""
    k, h, w = depth.shape
    depth = clean_depth(depth)
    return jnp.min(jnp.where(roi_mask(h, w, 0.5), depth, jnp.inf), axis=(-2, -1))


def _depth_hint(depth):
    """L3 rules on the five views (front, left, right, rear, down)."""
    centre = central_depth(depth)   # (K,)
    front, left, right, down = centre[0], centre[1], centre[2], centre[4]
    hint = jnp.where(front < 10.0, jnp.where(left >= right, HINT_LEFT, HINT_RIGHT),
                     jnp.where(left < 7.0, HINT_RIGHT, jnp.where(right < 7.0, HINT_LEFT,
                                                                 jnp.where(down < 7.0, HINT_TAKEOFF, HINT_CRUISE))))
    return hint.astype(jnp.int32)


# ---- the baseline's L1 hint (TravelUAV `Assist.get_assist_notice_with_gt`) and L2 trigger -----------------
GT_FRAMES_PER_DECISION = 5   # frames the baseline logs per decision (5 of the 7 waypoints flown)
GT_TARGET_DISTANCE = 3.0     # m: the target point is the first path point (from the nearest on) farther than this
GT_FAR = 99999.0             # m: `find_shortest_pos`'s starting "shortest" distance; points this far never count
GT_RISE = 3.0                # m: the target point this much higher -> "take off"
GT_DROP = 7.0                # m: the target point this much lower -> "landing"
GT_END_DISTANCE = 10.0       # m: horizontal distance to the path's end below which the vertical branch is taken
GT_TURN_DEGREES = 20.0       # horizontal angle between the last move and the target direction for a turn
GT_DOWN_CLEARANCE = 7.0      # m: down view's central minimum depth below which a small rise still is "take off"
L2_NEAR_SIDE = 7.0           # m: L2 help when the down, left or right view's central minimum depth is below this
L2_NEAR_FRONT = 10.0         # m: ... or the front view's is below this
L2_WINDOW = 9                # the baseline's `recent_help_deque` length


def _gt_turn(pre_vec, cur_vec) -> str:
    """The baseline's turn rule on the horizontal parts of the last move `pre_vec` and the target direction
    `cur_vec` (z-up frame): angle = arccos(dot / (|pre| + 1e-6) / (|cur| + 1e-6)) in degrees; > 20 -> "right"
    when int(cross_NED) > 0 else "left"; otherwise (NaN included) "cruise". cross_NED = -cross_z-up (NED's
    y axis points the other way), and int() truncates toward zero, so "right" needs cross_NED >= 1."""
    p, c = pre_vec[:2], cur_vec[:2]
    with np.errstate(invalid="ignore"):
        angle = np.arccos(np.dot(p, c) / (np.linalg.norm(p) + 1e-6) / (np.linalg.norm(c) + 1e-6)) * 180 / np.pi
    if angle > GT_TURN_DEGREES:
        cross_ned = -(p[0] * c[1] - p[1] * c[0])
        return "right" if int(cross_ned) > 0 else "left"
    return "cruise"


def gt_target_point(position, reference_path) -> np.ndarray:
    """(3,) the baseline's target point (`Assist.find_shortest_pos`), host-side: the reference point nearest
    to `position` (3,) in the horizontal plane (the first one on ties; only points nearer than 99999 m count),
    then, from that index on, the first point whose horizontal distance is > 3 m, or the last point.
    reference_path (P, 3), P >= 1; metres, any frame whose first two axes are horizontal."""
    ref = np.asarray(reference_path, np.float64).reshape(-1, 3)
    if len(ref) == 0:
        raise ValueError("the reference path is empty")
    cur = np.asarray(position, np.float64)
    d = np.sqrt((ref[:, 0] - cur[0]) ** 2 + (ref[:, 1] - cur[1]) ** 2)
    ok = d < GT_FAR
    start = int(np.argmin(np.where(ok, d, np.inf))) if ok.any() else 0
    for i in range(start, len(ref)):
        if (ok[i] and d[i] > GT_TARGET_DISTANCE) or i == len(ref) - 1:
            return ref[i]
    raise AssertionError("unreachable")


def gt_hint(positions, reference_path, down_clearance) -> str:
    """The baseline's L1 hint (TravelUAV `Assist.get_assist_notice_with_gt`), host-side NumPy, float64.

    positions (F, 3): the UAV's logged frames as the baseline logs them (the start, then 5 frames per decision:
    `baseline_frames`), metres, this project's frame (x, y horizontal, z UP, right-handed; AirSim's NED is
    x, -y, -z of it). reference_path (P, 3) the same frame. down_clearance: the down view's central-RoI minimum
    depth (m, `central_depth(...)[4]`). Returns one of "take off", "landing", "left", "right", "cruise".

    Rules, in the baseline's order (NED conditions translated: NED z < -3 is "up more than 3 m"):
      * fewer than 6 frames -> "take off";
      * cur = positions[-1], pre = positions[-6] (the position one decision earlier); target = `gt_target_point`;
        cur_vec = target - cur, pre_vec = cur - pre; distance_to_end = horizontal |cur - last path point|;
      * if argmax(|cur_vec| / |cur_vec|) is the vertical axis, or cur_vec points up, or distance_to_end < 10 m:
          up > 3 m -> "take off"; up in (0, 3] m -> "take off" if down_clearance < 7 m else the turn rule;
          else (level or down) down > 7 m or distance_to_end < 10 m -> "landing"; else the turn rule;
      * otherwise the turn rule (`_gt_turn`): horizontal angle between pre_vec and cur_vec > 20 degrees ->
        "right" when int(cross_NED(pre_vec, cur_vec)) > 0, else "left"; otherwise "cruise".
    Quirks reproduced on purpose:
      * argmax takes the first index on ties, so a vertical component only wins when strictly the largest;
        cur_vec = 0 (the UAV exactly on the last point) gives NaN ratios, argmax 0: not vertical;
      * the turn rule's 1e-6 terms: a tiny move (|pre_vec| ~ 1e-6 m) shrinks the cosine and reads as a turn;
        arccos of a value outside [-1, 1] is NaN, which compares False -> "cruise" (in float64 the 1e-6 terms
        keep the value inside for any norm below ~1e9 m);
      * int() truncation: |cross| < 1 m^2 with an angle > 20 degrees is "left" even for a right turn; a hovering
        UAV (pre_vec = 0) gives angle 90 degrees, cross 0 -> "left"; a pure climb / descent to the last point
        (cur_vec horizontally 0) that reaches the turn rule gives angle 90 -> "left";
      * "right" means clockwise seen from above (NED's positive cross product), i.e. cross_z-up <= -1;
      * only frames -1 and -6 and the frame count matter.
    """
    pos = np.asarray(positions, np.float64).reshape(-1, 3)
    if len(pos) < GT_FRAMES_PER_DECISION + 1:
        return "take off"
    cur, pre = pos[-1], pos[-1 - GT_FRAMES_PER_DECISION]
    ref = np.asarray(reference_path, np.float64).reshape(-1, 3)
    cur_vec = gt_target_point(cur, ref) - cur
    pre_vec = cur - pre
    up = cur_vec[2]
    distance_to_end = float(np.linalg.norm(cur[:2] - ref[-1, :2]))
    with np.errstate(invalid="ignore", divide="ignore"):
        axis_ratio = np.abs(cur_vec) / np.linalg.norm(cur_vec)
    if np.argmax(axis_ratio) == 2 or up > 0 or distance_to_end < GT_END_DISTANCE:
        if up > GT_RISE:
            return "take off"
        if up > 0:
            return "take off" if down_clearance < GT_DOWN_CLEARANCE else _gt_turn(pre_vec, cur_vec)
        if up < -GT_DROP or distance_to_end < GT_END_DISTANCE:
            return "landing"
    return _gt_turn(pre_vec, cur_vec)


def baseline_frames(decision_positions) -> np.ndarray:
    """(1 + 5 n, 3) frames as the baseline logs them, from this project's per-decision positions (n + 1, 3):
    the start, then 5 frames per decision, the last of each being the next decision's position (the 4 between
    are interpolated on a straight line: only the frame count and frames -1 and -6 matter to `gt_hint`)."""
    p = np.asarray(decision_positions, np.float64).reshape(-1, 3)
    frames = [p[:1]]
    for a, b in zip(p[:-1], p[1:]):
        t = np.arange(1, GT_FRAMES_PER_DECISION + 1)[:, None] / GT_FRAMES_PER_DECISION
        frames.append(a + t * (b - a))
    return np.concatenate(frames)


def gt_hint_index(position, prev_position, n_decisions, path, path_valid, down_clearance):
    """`gt_hint` in JAX for use inside jit: () int32 index into HINTS (never HINT_NONE).

    position (3,) the UAV now (the last frame); prev_position (3,) its position at the start of the previous
    decision (the frame 5 back); n_decisions () int decisions taken so far (0 -> "take off": fewer than 6
    frames); path (P, 3) padded reference path with path_valid (P,) bool marking the real points ("the last
    point" is the last valid one); down_clearance () m. Same rules and quirks as `gt_hint`, in float32, except
    at the arccos: the cosine is clipped to [-1, 1], because float32 loses the 1e-6 terms for norms above
    ~8 m and would give NaN ("cruise") where float64 gives 0 degrees ("cruise" too) or 180 degrees (a turn).
    """
    position = jnp.asarray(position, jnp.float32)
    idx = jnp.arange(path.shape[0])
    last = jnp.max(jnp.where(path_valid, idx, 0))
    d = jnp.sqrt((path[:, 0] - position[0]) ** 2 + (path[:, 1] - position[1]) ** 2)
    ok = path_valid & (d < GT_FAR)
    start = jnp.argmin(jnp.where(ok, d, jnp.inf))                 # first index on ties; 0 when none counts
    cand = ok & (idx >= start) & (d > GT_TARGET_DISTANCE)
    target = path[jnp.where(jnp.any(cand), jnp.argmax(cand), last)]
    cur_vec = target - position
    pre_vec = position - prev_position
    up = cur_vec[2]
    distance_to_end = jnp.linalg.norm(position[:2] - path[last, :2])
    ratio = jnp.abs(cur_vec) / jnp.linalg.norm(cur_vec)
    vertical = (ratio[2] > ratio[0]) & (ratio[2] > ratio[1])       # np.argmax(...) == 2 (NaN: False)
    p, c = pre_vec[:2], cur_vec[:2]
    cosine = jnp.dot(p, c) / (jnp.linalg.norm(p) + 1e-6) / (jnp.linalg.norm(c) + 1e-6)
    angle = jnp.arccos(jnp.clip(cosine, -1.0, 1.0)) * 180 / jnp.pi
    cross_ned = -(p[0] * c[1] - p[1] * c[0])
    turn = jnp.where(angle > GT_TURN_DEGREES, jnp.where(jnp.trunc(cross_ned) > 0, HINT_RIGHT, HINT_LEFT),
                     HINT_CRUISE)
    near_end = distance_to_end < GT_END_DISTANCE
    vertical_branch = jnp.where(up > GT_RISE, HINT_TAKEOFF, jnp.where(
        up > 0, jnp.where(down_clearance < GT_DOWN_CLEARANCE, HINT_TAKEOFF, turn),
        jnp.where((up < -GT_DROP) | near_end, HINT_LANDING, turn)))
    hint = jnp.where(vertical | (up > 0) | near_end, vertical_branch, turn)
    return jnp.where(n_decisions == 0, HINT_TAKEOFF, hint).astype(jnp.int32)


def l2_help(depth, target_detected, help_history):
    """() bool: the baseline's L2 trigger (`Assist.judge_helps` + `get_assist_notice`'s deque), literally.

    Help when the central-RoI minimum depth (`central_depth`) is < 7 m in the down, left or right view or
    < 10 m in the front view (the rear view never counts), or `target_detected` () bool (the baseline: the
    detector finds the target in any view), or `forced`. depth (K, H, W) m, views front, left, right, rear, down.

    forced = not all(recent helps): help_history (L2_WINDOW,) bool holds the help given at the last (up to) 9
    decisions, oldest first, empty places (the start) filled with True, so all() of it is all() of the
    baseline's `deque(maxlen=9)`. As written (`not all(...)`) help is forced when ANY of the last 9
    decisions had no help, so after one unhelped decision the next 9 are helped: with no obstacle and no
    target the UAV is helped at every decision but one in ten (decisions 0, 10, 20, ...). The apparent intent
    ("forced after 9 decisions without help", `not any(...)`) is NOT what is modelled. Update the history
    with `push_help` after each decision.
    """
    centre = central_depth(depth)
    near = (centre[0] < L2_NEAR_FRONT) | (centre[1] < L2_NEAR_SIDE) | (centre[2] < L2_NEAR_SIDE) \
        | (centre[4] < L2_NEAR_SIDE)
    return near | jnp.asarray(target_detected, bool) | ~jnp.all(help_history)


def push_help(help_history, helped):
    """(L2_WINDOW,) the deque after appending `helped` () bool: drop the oldest, append at the end."""
    return jnp.concatenate([help_history[1:], jnp.asarray(helped, bool)[None]])


def initial_help_history():
    """(L2_WINDOW,) bool, the empty deque (all True: all() of an empty deque is True)."""
    return jnp.ones(L2_WINDOW, bool)


def stage_hint(level: str, position, yaw, step, path, path_valid, depth, *, lookahead=10.0,
               trigger_distance=15.0, prev_position=None, help_history=None, target_detected=False):
    """The hint (int index into `HINTS`) for one episode at one decision.

    position (3,), yaw (), step () int decisions taken so far, path (P, 3) padded reference path with
    path_valid (P,) bool, depth (K, H, W) m. `level` is static: one of LEVELS. lookahead (m, default 10) and
    trigger_distance (m, default 15) serve the look-ahead levels; the baseline's levels ("gt" rules) need
    prev_position (3,) (the position at the start of the previous decision) and depth; "gt_l2" also
    help_history (L2_WINDOW,) bool (see `l2_help`) and target_detected () bool (default False).
    """
    if level not in LEVELS:
        raise ValueError(f"unknown assistant level {level!r}; valid: {LEVELS}")
    rule = LEVEL_RULES[level]
    if rule == "none":
        return jnp.int32(HINT_NONE)
    if rule == "depth":
        return _depth_hint(depth)
    if rule in ("gt", "gt_l2"):
        if prev_position is None or depth is None or (rule == "gt_l2" and help_history is None):
            raise ValueError(f"assistant level {level!r} needs prev_position and depth"
                             + (" and help_history" if rule == "gt_l2" else ""))
        hint = gt_hint_index(position, prev_position, step, path, path_valid, central_depth(depth)[4])
        if rule == "gt":
            return hint
        return jnp.where(l2_help(depth, target_detected, help_history), hint, HINT_NONE).astype(jnp.int32)
    hint, off_path = _path_hint(position, yaw, path, path_valid, lookahead)
    if rule == "ahead":
        return hint
    return jnp.where((step == 0) | (off_path > trigger_distance), hint, HINT_NONE).astype(jnp.int32)
