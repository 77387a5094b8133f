"""Your own world: a map written by hand, episodes generated for it, run, shown and exported from the command line
as docs/formats.md ("Bring your own world") tells it, its blocks run as written; `ttsjax scene validate` on a file
with one of each problem; map folders and files, the record of the files in config.json, resuming on them."""

import json
import re
import shlex
import shutil

import numpy as np
import pytest

from ttsjax import cli
from ttsjax.cli.common import CliError
from ttsjax.cli.run import format_table
from ttsjax.world import episodes as E
from ttsjax.world import maps, sources, splits
from ttsjax.world import scene as sc
from ttsjax.world.paths import SCENES_DIR

DOCS = SCENES_DIR.parent / "docs" / "formats.md"
# the smallest configuration the CLI tests run (tests/test_evaluate.py): few episodes, rigid physics, 8 px views
SMALL = ["--episodes", "2", "--par", "2", "--ser", "1", "--engine", "rigid", "--resolution", "8",
         "--max-decisions", "6", "--quiet"]


def walkthrough_blocks() -> list[tuple[str, str]]:
    """(language, text) of the fenced blocks of the "Bring your own world" section, in order."""
    text = DOCS.read_text()
    section = text[text.index("\n## Bring your own world"):]
    nxt = re.search(r"\n## (?!Bring)", section)
    section = section[: nxt.start()] if nxt else section
    return re.findall(r"```(\w+)\n(.*?)```", section, flags=re.S)


def run_commands(text: str, capsys, extra_run=()) -> list[str]:
    """Run every `ttsjax ...` line of a bash block in-process; each must exit 0. Returns their outputs."""
    outs = []
    for line in text.splitlines():
        if not line.startswith("ttsjax "):
            continue
        argv = shlex.split(line)[1:]
        if argv[0] == "run":
            argv += list(extra_run)
        rc = cli.main(argv)
        captured = capsys.readouterr()
        assert rc == 0, (line, captured.err)
        outs.append(captured.out)
    return outs


@pytest.fixture(scope="module")
def walked(tmp_path_factory):
    """The walkthrough run in a fresh folder: (folder, {block index: output or namespace})."""
    return tmp_path_factory.mktemp("own_world")


def test_the_walkthrough_runs_as_written(walked, capsys, monkeypatch):
    monkeypatch.chdir(walked)
    blocks = walkthrough_blocks()
    kinds = [k for k, _ in blocks]
    assert kinds.count("python") == 2 and kinds.count("bash") == 3, kinds
    printed = []
    namespace = {}
    for kind, text in blocks:
        if kind == "bash":
            printed += run_commands(text, capsys, SMALL)
        elif kind == "python":
            namespace = {}
            exec(compile(text, str(DOCS), "exec"), namespace)          # noqa: S102 - the docs' own code
    # 1. the hand-written map: 20 buildings, valid, indexed from its folder by its name
    town = maps.open_maps(walked / "my_world" / "maps").load("my_town")
    assert len(town.geoms) == 22 and (town.geoms.category == sc.CATEGORIES.index("building")).sum() == 20
    assert "no problem found" in printed[0]
    # 2. generated episodes: 5, valid, listed
    eps = sources.read_episodes(walked / "my_world" / "mine.jsonl", walked / "my_world" / "maps")
    assert [e.episode_id for e in eps] == [f"mine-{i:05d}" for i in range(5)] and {e.split for e in eps} == {"mine"}
    assert all(e.map_file == str(walked / "my_world" / "maps" / "my_town.json") for e in eps)
    assert "no problem found" in printed[2] and len(printed[3].splitlines()) == 5
    # 3. the run: one column, the episodes' split field; config.json records the files by content
    assert "MINE NE" in printed[4] and "n/a" not in printed[4]
    metrics = json.loads((walked / "my_world" / "run" / "metrics.json").read_text())
    assert metrics["mine"]["n"] == 2
    config = json.loads((walked / "my_world" / "run" / "config.json").read_text())
    assert config["splits"] == ["mine"]
    assert config["world"] == {"episode_files": [maps.file_sha256(walked / "my_world" / "mine.jsonl")],
                               "maps": {"my_town": maps.file_sha256(walked / "my_world" / "maps" / "my_town.json")}}
    assert config["world_paths"]["maps_option"] == str(walked / "my_world" / "maps")
    assert (walked / "my_world" / "mine-0.png").read_bytes()[:4] == b"\x89PNG"
    # 4. the exported depth against mj_ray, by the documented conventions
    diff = np.abs(namespace["ref"] - namespace["z"]["depth"]).max()
    assert diff <= 1e-3, diff
    assert (namespace["ref"] < 100).mean() > 0.3             # the town is seen, not only sky


def test_generating_twice_gives_the_same_bytes(walked, tmp_path, capsys):
    first = walked / "my_world" / "mine.jsonl"
    if not first.exists():
        pytest.skip("needs the walkthrough's files")
    again = tmp_path / "again.jsonl"
    argv = ["episodes", "generate", "--map", str(walked / "my_world" / "maps" / "my_town.json"), "--n", "5",
            "--split-name", "mine", "--seed", "7", "--out", str(again), "--quiet"]
    assert cli.main(argv) == 0
    assert again.read_bytes() == first.read_bytes()
    gz = tmp_path / "again.jsonl.gz"
    assert cli.main(argv[:-3] + ["--out", str(gz), "--quiet"]) == 0
    assert cli.main(argv[:-3] + ["--out", str(tmp_path / "b.jsonl.gz"), "--quiet"]) == 0
    assert gz.read_bytes() == (tmp_path / "b.jsonl.gz").read_bytes()
    assert [e.to_dict() for e in E.load_episodes(gz, check_scenes=False)] == [
        e.to_dict() for e in E.load_episodes(first, check_scenes=False)]
    assert cli.main(argv) == 2 and "exists; pass --overwrite" in capsys.readouterr().err


def test_resuming_needs_only_the_results_folder_and_the_files(walked, tmp_path, capsys, monkeypatch):
    """The run folder and the files moved elsewhere: resuming there (no environment variable) finds nothing to
    redo; a changed map is refused, naming the file; forgetting --episodes is told the flags."""
    if not (walked / "my_world" / "run" / "config.json").exists():
        pytest.skip("needs the walkthrough's run")
    moved = tmp_path / "elsewhere"
    shutil.copytree(walked / "my_world", moved)
    monkeypatch.chdir(tmp_path)
    resume = ["run", "--episodes", "elsewhere/mine.jsonl", "--maps", "elsewhere/maps", "--out", "elsewhere/run",
              "--resume", *SMALL]
    assert cli.main(resume) == 0
    assert "0 episodes in" in capsys.readouterr().out
    town = json.loads((moved / "maps" / "my_town.json").read_text())
    town["geoms"][0]["size"][2] += 1.0
    (moved / "maps" / "my_town.json").write_text(json.dumps(town))
    assert cli.main(resume) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "map 'my_town' in " in err[0] and "my_town.json changed since the run began" in err[0]
    assert cli.main(["run", "--out", "elsewhere/run", "--resume", *SMALL]) == 2
    err = capsys.readouterr().err
    assert "the run read episodes from" in err and "--episodes " in err and "mine.jsonl --maps " in err


# ---- scene validate: one of each problem ----------------------------------------------------------------

def _box(x, y, h, **extra):
    return {"type": "box", "pos": [x, y, h / 2], "size": [15, 15, h / 2], "category": "building", **extra}


TOWN = {"format": "ttsjax.scene/1", "name": "grid_town", "style": "mine", "extent": [-150, -150, 150, 150],
        "geoms": [_box(-100 + 50 * i, -75 + 50 * j, 20.0) for i in range(5) for j in range(4)]}


def _episode(eid, start, via, end, target, distractors=()):
    """An episode written by hand: path start -> via... -> end, target base at `target`."""
    path = np.array([start, *via, end], float)
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=-1).sum())
    tgt = {"type": "red_traffic_cone", "pos": [target[0], target[1], 0.0], "yaw": 0.0}
    return {"episode_id": eid, "split": "hand", "scene": "grid_town", "start_pos": list(start), "start_yaw": 0.0,
            "target": tgt, "distractors": list(distractors),
            "instruction": E.make_instruction(path[0], 0.0, path[-1], "red_traffic_cone"),
            "reference_path": path.tolist(), "reference_length": round(length, 2),
            "difficulty": E.difficulty_of(length)}


def _street(eid, start=(-75, -130, 5), end=(-75, -5, 5), target=(-75, 5), **kw):
    """Along the street x = -75 at 25 m (above every 20 m building), down to 5 m near the target."""
    return _episode(eid, start, [(start[0], start[1], 25), (end[0], end[1], 25)], end, target, **kw)


PLANTED = [
    # (file, line or geom, fragment of the one problem expected there)
    ("bad_town.json", "geoms[20]", "a cylinder takes 2 numbers [radius, half-height]"),
    ("bad_town.json", "geoms[21]", "field 'rgba' = [1.5, 0.0, 0.0, 1.0] must be in 0..1"),
    ("bad_town.json", "geoms[22]", "field 'category' = 'target' (reserved for an episode's objects)"),
    ("bad_town.json", "geoms[23]", "field 'type' = 'cone' is not one of"),
    ("hand.jsonl", "line 2", "missing field 'target'"),
    ("hand.jsonl", "line 3", "field 'start_pos' = [-50.0, -25.0, 5.0] is inside geom 5 (building)"),
    ("hand.jsonl", "line 4", "field 'target.pos' = [0.0, 25.0, 0.0]: the red_traffic_cone is inside geom 10"),
    ("hand.jsonl", "line 5", "field 'reference_path' collides: at"),
    ("hand.jsonl", "line 6", "without a line of sight to the target's centre"),
    ("hand.jsonl", "line 7", "field 'scene' = 'atlantis' is not a known map"),
]


def _write_planted(folder):
    (folder / "grid_town.json").write_text(json.dumps(TOWN))
    bad = json.loads(json.dumps(TOWN))
    bad["name"] = "bad_town"
    bad["geoms"] += [{"type": "cylinder", "pos": [-125, 0, 4], "size": [0.2, 4, 3], "category": "pole"},
                     {"type": "sphere", "pos": [125, 0, 3], "size": [1], "rgba": [1.5, 0, 0, 1]},
                     {"type": "box", "pos": [125, 50, 1], "size": [1, 1, 1], "category": "target"},
                     {"type": "cone", "pos": [125, 90, 1], "size": [1, 1, 1]}]
    (folder / "bad_town.json").write_text(json.dumps(bad))
    good = _street("hand-0")
    no_target = {k: v for k, v in _street("hand-1").items() if k != "target"}
    start_inside = _episode("hand-2", (-50, -25, 5), [(-50, -25, 25), (-75, -25, 25), (-75, -5, 25)],
                            (-75, -5, 5), (-75, 5))
    target_inside = _episode("hand-3", (-75, -130, 5), [(-75, -130, 25), (-25, -130, 25), (-25, 25, 25)],
                             (-25, 25, 5), (0, 25))
    collides = _episode("hand-4", (-75, -130, 5), [(-75, -75, 5), (-50, -75, 5), (-50, -50, 5)], (-75, -50, 5),
                        (-75, -40))
    blind = _street("hand-5", end=(-75, -40, 5), target=(-25, 0))
    unknown_map = {**_street("hand-6"), "scene": "atlantis"}
    lines = [good, no_target, start_inside, target_inside, collides, blind, unknown_map]
    (folder / "hand.jsonl").write_text("".join(json.dumps(d) + "\n" for d in lines))


def test_validate_finds_each_planted_problem_at_once(tmp_path, capsys):
    _write_planted(tmp_path)
    files = [str(tmp_path / n) for n in ("grid_town.json", "bad_town.json", "hand.jsonl")]
    assert cli.main(["scene", "validate", *files]) == 2
    captured = capsys.readouterr()
    lines = captured.out.strip().splitlines()
    where = lambda ln, name, at: ln.startswith(f"{tmp_path / name}: {at}")  # noqa: E731
    for name, at, fragment in PLANTED:
        found = [ln for ln in lines if where(ln, name, at)]
        assert any(fragment in ln for ln in found), (name, at, fragment, found)
    # nothing elsewhere (the good map, the good episode); a start or a target inside a building also blocks the
    # path or the sight line there, one more line each
    assert all(any(where(ln, name, at) for name, at, _ in PLANTED) for ln in lines), "\n".join(lines)
    assert len(lines) == len(PLANTED) + 2, "\n".join(lines)
    assert captured.err.strip() == f"ttsjax: error: {len(PLANTED) + 2} problems in 2 of 3 files"
    assert cli.main(["scene", "validate", files[0]]) == 0
    assert "1 file: no problem found" in capsys.readouterr().out
    assert cli.main(["scene", "validate", str(tmp_path)]) == 2              # a folder: the files in it
    assert capsys.readouterr().out.strip().splitlines() == lines


def test_a_planted_map_problem_is_also_refused_on_load(tmp_path):
    _write_planted(tmp_path)
    with pytest.raises(sc.SceneFormatError, match=r"bad_town.json: geoms\[20\]: field .size. = \[0.2, 4, 3\]: a cyl"):
        sc.load_scene(tmp_path / "bad_town.json")


# ---- map sources --------------------------------------------------------------------------------------

def test_a_maps_folder_with_or_without_an_index_and_a_single_file(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "t.json").write_text(json.dumps(TOWN))
    (tmp_path / "a" / "u.json").write_text(json.dumps({**TOWN, "name": "other"}))
    src = maps.open_maps(tmp_path / "a")
    assert src.names() == ["grid_town", "other"] and src.info("other")["role"] is None
    assert src.load("other").name == "other" and src.load("other") is src.load("other")
    single = maps.open_maps(tmp_path / "a" / "t.json")
    assert single.names() == ["grid_town"]
    (tmp_path / "a" / "index.json").write_text(json.dumps(
        {"format": "ttsjax.maps/1", "maps": {"grid_town": {"file": "t.json", "style": "mine", "role": "seen"}}}))
    indexed = maps.open_maps(tmp_path / "a")
    assert indexed.names() == ["grid_town"] and indexed.names("seen") == ["grid_town"]
    (tmp_path / "a" / "index.json").unlink()
    (tmp_path / "a" / "v.json").write_text(json.dumps(TOWN))
    with pytest.raises(sc.SceneFormatError, match="map name 'grid_town' is also the name of"):
        maps.open_maps(tmp_path / "a")
    with pytest.raises(KeyError, match="known maps: .*--maps DIR_OR_FILE"):
        maps.map_info("grid_town")
    # a copy of a committed map may keep its name; anything else may not
    copy = tmp_path / "c"
    copy.mkdir()
    shutil.copy(maps.MAPS_DIR / maps.map_info("park_0")["file"], copy / "p.json")
    assert maps.combined(maps.open_maps(copy)).path("park_0") == copy / "p.json"


def test_generate_episodes_object_pools(tmp_path):
    town = sc.Scene.from_dict(TOWN)
    unseen = splits.generate_episodes(town, 2, "u", 3, "unseen")
    assert all(e.target.type in splits.objects.UNSEEN_TYPES for e in unseen)
    seen = splits.generate_episodes(town, 3, "s", 3)
    assert all(t in splits.objects.SEEN_TYPES for e in seen for t in [e.target.type] + [d.type for d in e.distractors])
    assert [e.to_dict() for e in seen] == [e.to_dict() for e in splits.generate_episodes(town, 3, "s", 3)]
    again = splits.generate_episodes(town, 1, "s", 3, start=2)          # episode i alone, from its own stream
    assert again[0].to_dict() == seen[2].to_dict()
    with pytest.raises(ValueError, match="unknown object split"):
        splits.generate_episodes(town, 1, "s", 3, "some")


# ---- the table and the record -------------------------------------------------------------------------

def test_a_table_column_without_episodes_is_an_error():
    metrics = {"all": {"NE": 1.0}, "mine": {"NE": 1.0, "SR": 0.0, "OSR": 0.0, "SPL": 0.0}, "mine/easy": {}}
    assert "MINE NE" in format_table(metrics, ["mine"], "x")
    with pytest.raises(CliError, match="no episode of split 'ci_ts' was evaluated.*groups: mine"):
        format_table(metrics, ["mine", "ci_ts"], "x")


def test_episodes_are_grouped_by_their_split_field(tmp_path):
    eps = [E.episode_from_dict({**_street(f"e{i}"), "split": s}, known_scenes=None)
           for i, s in enumerate(["b", "a", "b", "b"])]
    assert sources.select(eps) == (["b", "a"], eps[:1] + eps[2:] + eps[1:2])
    names, first = sources.select(eps, ["b"], 2)
    assert names == ["b"] and [e.episode_id for e in first] == ["e0", "e2"]
    with pytest.raises(E.EpisodeFormatError, match="holds no episode of split 'c'; its splits .*: b, a"):
        sources.select(eps, ["c"])


def test_the_record_names_the_file_that_changed(tmp_path):
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "t.json").write_text(json.dumps(TOWN))
    (tmp_path / "e.jsonl").write_text(json.dumps(_street("e0")) + "\n")
    eps = sources.read_episodes(tmp_path / "e.jsonl", tmp_path / "m")
    world, paths = sources.record(eps, tmp_path / "m")
    old = {"world": world, "world_paths": paths}
    assert sources.changes(old, old) == []
    (tmp_path / "e.jsonl").write_text(json.dumps(_street("e0")) + "\n\n")
    new = dict(zip(("world", "world_paths"), sources.record(sources.read_episodes(tmp_path / "e.jsonl", tmp_path / "m"),
                                                            tmp_path / "m")))
    assert sources.changes(old, new) == [
        f"episode file {tmp_path / 'e.jsonl'} changed since the run began: sha256 {world['episode_files'][0][:12]}... "
        f"then, {new['world']['episode_files'][0][:12]}... now"]
    assert sources.changes({}, new) == []                      # a config.json from before the record
    (tmp_path / "e.jsonl").write_text(json.dumps(_street("e0")) + "\n")
    (tmp_path / "m" / "t.json").write_text(json.dumps({**TOWN, "source": "edited"}))
    new = dict(zip(("world", "world_paths"), sources.record(sources.read_episodes(tmp_path / "e.jsonl", tmp_path / "m"),
                                                            tmp_path / "m")))
    assert sources.changes(old, new) == [
        f"map 'grid_town' in {tmp_path / 'm' / 't.json'} changed since the run began: sha256 "
        f"{world['maps']['grid_town'][:12]}... then, {new['world']['maps']['grid_town'][:12]}... now"]


def test_a_sweep_grid_reads_an_episode_file(tmp_path, capsys):
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "t.json").write_text(json.dumps(TOWN))
    (tmp_path / "e.jsonl").write_text("".join(json.dumps({**_street(f"e{i}"), "split": s}) + "\n"
                                              for i, s in enumerate(["a", "b", "a"])))
    grid = tmp_path / "g.toml"
    grid.write_text(f"[fixed]\nepisodes_file = '{tmp_path / 'e.jsonl'}'\nmaps = '{tmp_path / 'm'}'\n"
                    "[grid]\nsplit = ['a', 'b']\n")
    from ttsjax import sweep as S

    sweep = S.load_sweep(grid)
    assert [(c.splits, [e.episode_id for e in c.episodes]) for c in sweep.configs] == [
        (["a"], ["e0", "e2"]), (["b"], ["e1"])]
    assert cli.main(["sweep", str(grid), "--dry-run", "--out", str(tmp_path / "s")]) == 0
    grid.write_text(f"[fixed]\nepisodes_file = '{tmp_path / 'e.jsonl'}'\nmaps = '{tmp_path / 'm'}'\nsplit = 'c'\n")
    assert cli.main(["sweep", str(grid), "--dry-run", "--out", str(tmp_path / "s")]) == 2
    assert "holds no episode of split 'c'" in capsys.readouterr().err
