"""Episodes and splits: committed files checked against independent references (MuJoCo C distances and rays,
a plain recomputation of the instruction's angle), determinism, and malformed files."""

import gzip
import json
import math
import re

import mujoco
import numpy as np
import pytest

from ttsjax.world import episodes as E
from ttsjax.world import maps, objects
from ttsjax.world import scene as sc
from ttsjax.world import splits as S

PROBE = 0.05  # radius of the MuJoCo probe sphere, added back to its distances
CLEARANCE = 1.0  # the planner's guarantee (UAV radius 0.3 m + 0.7 m); the committed paths keep 2 m
PROBE_XML = (
    f'<body name="probe" mocap="true" pos="0 0 -50"><geom name="probe" type="sphere" size="{PROBE}" '
    'contype="0" conaffinity="0"/></body>'
)


def _sampled(path, step):
    pts = [path[:1]]
    for a, b in zip(path[:-1], path[1:], strict=True):
        n = max(1, math.ceil(np.linalg.norm(b - a) / step))
        pts.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(pts)


def _mujoco_check(ep: E.Episode):
    """(min clearance along the path, name of the first geom hit by a ray from the end point to the target,
    lowest z of the path)."""
    scene = maps.load_map(ep.scene)
    m = mujoco.MjModel.from_xml_string(sc.scene_to_mjcf(scene, extra=ep.object_geoms(), uav_xml=PROBE_XML))
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    probe = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "probe")
    ground = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "ground")
    others = np.array([g for g in range(m.ngeom) if g not in (probe, ground)])
    centres, rbound = d.geom_xpos[others].copy(), m.geom_rbound[others]
    best = math.inf
    for p in _sampled(ep.reference_path, 0.25):
        near = others[np.linalg.norm(centres - p, axis=1) - rbound < 2.0]
        if not len(near):
            continue
        d.mocap_pos[0] = p
        mujoco.mj_kinematics(m, d)
        for g in near:
            best = min(best, mujoco.mj_geomDistance(m, d, probe, int(g), 2.0, None) + PROBE)
    end, centre = ep.reference_path[-1], ep.target_position
    d.mocap_pos[0] = (0, 0, -50)
    mujoco.mj_kinematics(m, d)
    hit = np.zeros(1, np.int32)
    dist = mujoco.mj_ray(m, d, end, (centre - end) / np.linalg.norm(centre - end), None, 1, -1, hit)
    name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, int(hit[0])) if dist >= 0 else None
    return best, name, min(p[2] for p in ep.reference_path)


def _sample_episodes():
    ci = [e for s in ("ci_ts", "ci_uo", "ci_um") for e in E.load_split(s)]
    big = [e for s in ("ts", "uo", "um") for e in E.load_split(s)]
    rng = np.random.default_rng(0)
    return ci + [big[i] for i in rng.choice(len(big), 50, replace=False)]


def test_reference_paths_are_collision_free_and_end_in_view_of_the_target():
    for ep in _sample_episodes():
        clearance, hit, zmin = _mujoco_check(ep)
        assert clearance >= CLEARANCE, (ep.episode_id, clearance)
        assert zmin >= 1.5, ep.episode_id
        assert np.allclose(ep.reference_path[0], ep.start_pos)
        assert 5.0 - 0.05 <= np.linalg.norm(ep.reference_path[-1] - ep.target_position) <= 15.0 + 0.05
        assert np.linalg.norm(ep.reference_path[-1] - ep.target_position) < E.STOP_RANGE
        assert hit is not None and hit.endswith("_target"), (
            ep.episode_id,
            hit,
        )  # line of sight to the target


def _instruction_angle(ep):
    """Angle to the path's end in the start body frame, right positive, via an explicit rotation matrix."""
    c, s = math.cos(ep.start_yaw), math.sin(ep.start_yaw)
    body = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T @ (ep.reference_path[-1] - ep.start_pos)
    return math.degrees(math.atan2(-body[1], body[0]))  # body y points left; the instruction's y points right


def test_instructions_follow_the_template_and_angle():
    pattern = re.compile(
        r"There is a target in the (right|left|front|back|right front|right back|left front|"
        r"left back) of uav\. Using your front as the x-axis and your right as the y-axis, "
        r"The target is at a yaw angle of (-?\d+\.0) degrees from you\. The target is an? "
        r"([a-z ]+)\. Please control the drone and find the target\.$"
    )
    for split in ("ci_ts", "ci_uo", "ci_um", "ts"):
        for ep in E.load_split(split)[:300]:
            m = pattern.match(ep.instruction)
            assert m, ep.instruction
            angle = _instruction_angle(ep)
            assert abs(float(m.group(2)) - angle) <= 0.5 + 1e-6, (ep.episode_id, m.group(2), angle)
            assert m.group(3) == objects.CATALOGUE[ep.target.type].description
            words = m.group(1).split()
            assert ("right" in words) == (angle > 0 and "left" not in words) or len(words) == 1
            if "right" in words or "left" in words:
                assert ("right" in words) == (angle > 0)
            if "front" in words or "back" in words:
                assert ("front" in words) == (abs(angle) < 90)


def test_split_sizes_roles_and_object_splits():
    sizes = {"ts": 1418, "uo": 629, "um": 958, "ci_ts": 8, "ci_uo": 8, "ci_um": 8}
    for name, n in sizes.items():
        assert len(E.load_split(name)) == n
    seen_maps, unseen_maps = set(maps.list_maps("seen")), set(maps.list_maps("unseen"))
    ts, uo, um, train = (E.load_split(s) for s in ("ts", "uo", "um", "train"))
    assert all(objects.CATALOGUE[e.target.type].split == "unseen" for e in uo)
    assert {e.target.type for e in ts + train}.isdisjoint(objects.UNSEEN_TYPES)
    assert all(objects.CATALOGUE[d.type].split == "seen" for e in ts + train + um for d in e.distractors)
    assert all(e.scene in unseen_maps for e in um) and {e.scene for e in um} == unseen_maps
    assert all(e.scene in seen_maps for e in ts + uo + train)
    ids = [e.episode_id for e in ts + uo + um + train]
    assert len(ids) == len(set(ids))
    for e in ts + uo + um:
        assert 2 <= len(e.distractors) <= 4
        assert all(5.0 - 0.1 <= np.linalg.norm(d.pos - e.target.pos) <= 30.0 + 0.1 for d in e.distractors)
        assert e.difficulty == ("easy" if e.reference_length <= 250 else "hard")
    for split in (ts, uo, um):
        n_easy = sum(e.difficulty == "easy" for e in split)
        assert 0.3 < n_easy / len(split) < 0.7
    for ci, parent in (("ci_ts", ts), ("ci_uo", uo), ("ci_um", um)):
        by_id = {e.episode_id: e for e in parent}
        for e in E.load_split(ci):
            assert e.split == ci and e.to_dict() | {"split": "x"} == by_id[e.episode_id].to_dict() | {
                "split": "x"
            }


def test_generation_is_deterministic():
    jobs = {j[1]: j for j in S.split_jobs("ts")}
    committed = E.load_split("ts")
    for i in (3, 1001):
        assert S.generate_episode(*jobs[i]).to_dict() == committed[i].to_dict()
    um = E.load_split("um")
    job = S.split_jobs("um")[17]
    assert S.generate_episode(*job).to_dict() == um[17].to_dict()
    ci = S.generate_split("ci_uo", parent=E.load_split("uo"))
    assert [e.to_dict() for e in ci] == [e.to_dict() for e in E.load_split("ci_uo")]


def test_save_load_roundtrip_is_byte_identical(tmp_path):
    eps = E.load_split("ci_um")
    E.save_episodes(tmp_path / "a.jsonl.gz", eps)
    E.save_episodes(tmp_path / "b.jsonl.gz", E.load_episodes(tmp_path / "a.jsonl.gz"))
    assert (tmp_path / "a.jsonl.gz").read_bytes() == (tmp_path / "b.jsonl.gz").read_bytes()
    assert (tmp_path / "a.jsonl.gz").read_bytes() == E.split_path("ci_um").read_bytes()
    assert not list(tmp_path.glob("*.tmp"))


def test_unknown_split_lists_the_valid_ones_and_says_how_to_run_a_file():
    with pytest.raises(KeyError, match="valid splits: ts, .*ci_um; to run episodes of your own.*--episodes FILE"):
        E.load_split("tss")


def _good_record():
    return E.load_split("ci_ts")[0].to_dict()


def _edit(d, path, value):
    d = json.loads(json.dumps(d))
    *head, last = path
    obj = d
    for k in head:
        obj = obj[k]
    if value is _DELETE:
        del obj[last]
    else:
        obj[last] = value
    return d


_DELETE = object()
BAD = [
    (("instruction",), _DELETE, "missing field 'instruction'"),
    (("start_pos",), [1.0, 2.0], "field 'start_pos' must be a list of 3 numbers"),
    (("start_yaw",), float("nan"), "field 'start_yaw' is not finite"),
    (("reference_path", 1), [1.0, float("inf"), 2.0], r"field 'reference_path\[1\]' is not finite"),
    (("target", "type"), "blue_unicorn", "field 'target.type' = 'blue_unicorn' is not an object type"),
    (("distractors", 0, "pos"), [1, 2], r"field 'distractors\[0\].pos' must be a list of 3 numbers"),
    (("scene",), "atlantis_0", "field 'scene' = 'atlantis_0' is not a known map"),
    (("difficulty",), "medium", "field 'difficulty' = 'medium' is inconsistent with reference_length"),
    (("reference_length",), 3.0, "field 'reference_length' = 3.0 does not match the path's length"),
]


@pytest.mark.parametrize("path,value,message", BAD, ids=[m.split("'")[1] for _, _, m in BAD])
def test_malformed_files_are_rejected_with_the_place_and_problem(tmp_path, path, value, message):
    good, bad = _good_record(), _edit(_good_record(), path, value)
    file = tmp_path / "bad.jsonl.gz"
    file.write_bytes(gzip.compress((json.dumps(good) + "\n" + json.dumps(bad) + "\n").encode()))
    with pytest.raises(E.EpisodeFormatError, match=message) as err:
        E.load_episodes(file)
    assert str(file) in str(err.value) and "line 2" in str(err.value)
    assert repr(good["episode_id"]) in str(err.value)
    assert isinstance(err.value, sc.SceneFormatError)


def test_difficulty_must_match_the_length(tmp_path):
    d = _good_record()
    d = _edit(d, ("difficulty",), "hard" if d["difficulty"] == "easy" else "easy")
    file = tmp_path / "d.jsonl"
    file.write_text(json.dumps(d) + "\n")
    with pytest.raises(E.EpisodeFormatError, match="line 1 .*field 'difficulty'.*inconsistent"):
        E.load_episodes(file)


def test_unreadable_files(tmp_path):
    (tmp_path / "x.jsonl").write_text("{not json\n")
    with pytest.raises(E.EpisodeFormatError, match="x.jsonl: line 1: not valid JSON"):
        E.load_episodes(tmp_path / "x.jsonl")
    with pytest.raises(E.EpisodeFormatError, match="no such episode file"):
        E.load_episodes(tmp_path / "missing.jsonl.gz")
    good = json.dumps(_good_record())
    (tmp_path / "dup.jsonl").write_text(good + "\n" + good + "\n")
    with pytest.raises(E.EpisodeFormatError, match="line 2: field 'episode_id' .* repeats line 1"):
        E.load_episodes(tmp_path / "dup.jsonl")


def test_episode_objects_and_target_position():
    ep = E.load_split("ci_uo")[0]
    g = ep.object_geoms()
    cats = [sc.CATEGORIES[c] for c in g.category]
    assert cats.count("target") == len(objects.object_geoms(ep.target.type, ep.target.pos, ep.target.yaw))
    assert set(cats) == {"target", "distractor"}
    h = objects.CATALOGUE[ep.target.type].height
    assert np.allclose(ep.target_position, ep.target.pos + [0, 0, h / 2])


def test_episodes_were_built_against_the_committed_maps():
    import hashlib

    manifest = json.loads((E.EPISODES_DIR / "manifest.json").read_text())
    built = manifest["generator"]["map_sha256"]
    for name in maps.list_maps():
        digest = hashlib.sha256((maps.MAPS_DIR / maps.map_info(name)["file"]).read_bytes()).hexdigest()
        assert built.get(name) == digest, f"map {name!r} changed: rerun experiments/build_episodes.py"


def test_world_modules_stay_small():
    """STYLE: no module over 500 lines (episodes.py was 666 before split generation moved to splits.py)."""
    from pathlib import Path

    import ttsjax.world

    sizes = {p.name: len(p.read_text().splitlines()) for p in Path(ttsjax.world.__file__).parent.glob("*.py")}
    assert {n: k for n, k in sizes.items() if k > 500} == {}


def test_too_many_distractors_and_an_empty_file_are_refused(tmp_path):
    from ttsjax.evaluation.settings import EvalConfig

    assert EvalConfig().max_distractors == E.MAX_DISTRACTORS == 4      # the evaluator's slots, one number
    ep = E.load_split("ci_ts")[0]
    d = ep.to_dict()
    d["distractors"] = [d["target"]] * (E.MAX_DISTRACTORS + 1)
    path = tmp_path / "five.jsonl"
    path.write_text(json.dumps(d) + "\n")
    with pytest.raises(E.EpisodeFormatError, match="field 'distractors' has 5 objects; at most 4"):
        E.load_episodes(path)
    d["distractors"] = d["distractors"][:E.MAX_DISTRACTORS]
    path.write_text(json.dumps(d) + "\n")
    assert len(E.load_episodes(path)[0].distractors) == 4
    for text in ("", "\n  \n"):
        path.write_text(text)
        with pytest.raises(E.EpisodeFormatError, match="five.jsonl: holds no episodes"):
            E.load_episodes(path)
