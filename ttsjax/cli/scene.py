"""`ttsjax scene ...`: look at the world an episode is flown in.

    ttsjax scene list <split>  |  ttsjax scene list --episodes FILE [--maps DIR_OR_FILE] [<split>]
        one line per episode: id, map, target type, reference length (m), easy/hard.
    ttsjax scene show <split>/<index> --out episode.png [--resolution 64]
        a PNG: top-down map of the episode's scene (geom footprints coloured by category), a close-up of the
        target and its distractors, start pose, reference path, and the five depth views at the start pose
        (JAX caster `depth.cast_depth`).
    ttsjax scene export <split>/<index> --out episode.xml [--depth depth.npz] [--resolution 32]
        the episode's MJCF (map + target/distractors + the UAV body `uav` at the start pose and yaw, with its
        rotor actuators) and an npz of the five start-pose depth views with their cameras:
          depth (5, H, W) float32 metres, views in `depth.VIEW_NAMES` order (front, left, right, rear,
          down); cam_pos (5, 3) metres; cam_mat (5, 3, 3) camera-to-world rotation (MuJoCo convention: the
          camera looks along its -z, +x right, +y up); fovy (5,) degrees; resolution (); max_depth ();
          view_names (5,).
        Pixel (i, j) (row from the top, column from the left) is the ray through the pixel centre,
        camera-frame direction (x, y, z) = ((j+0.5)/W*2-1) tan(fovy/2), (1-(i+0.5)/H*2) tan(fovy/2), -1,
        normalised; world direction cam_mat @ dir from cam_pos. Depth is the distance to the first hit,
        `max_depth` (100 m) if none within it: `mujoco.mj_ray(model, data, cam_pos, world_dir, None, 1,
        uav_body_id, geomid)` on the exported model reproduces it (the depth is cast on the geoms as the
        exported model holds them, so the MJCF's 6-digit rounding does not come between the two).

    ttsjax scene validate FILE... [--maps DIR_OR_FILE]
        every problem of map files, map indexes and episode files at once (`ttsjax.world.validate`): format
        errors, starts and objects inside geoms, reference paths that collide or end out of sight of the
        target; exit 2 if any.

An episode is named `<split>/<index>` (0-based position in the split) or `<split>/<episode_id>`; with
`--episodes FILE` (your own episodes, `--maps DIR_OR_FILE` for maps of your own) by its index or its id in
that file. User errors (unknown split, index out of range, ...) print one line to stderr and return exit code 2.
"""

from __future__ import annotations

import argparse
import re
import sys

from ttsjax.cli.common import CliError, Parser, run_command, setup_jax


class SceneCliError(CliError):
    """A user error of a scene command: printed without a traceback, exit code 2."""


# ------------------------------------------------------------------------------------------------ helpers

def _episodes(split: str):
    """The episodes of `split`; a CI split without a committed file is drawn from its committed parent."""
    from ttsjax.world import episodes as E
    from ttsjax.world import splits as splits_lib

    if split not in E.SPLITS:
        raise SceneCliError(str(E.unknown_split(split)))
    if E.split_path(split).exists():
        return E.load_split(split)      # a malformed file's EpisodeFormatError takes the one error path
    parent = E.SPLITS[split].parent
    if parent is not None and E.split_path(parent).exists():
        return splits_lib.generate_split(split, parent=E.load_split(parent))
    have = [n for n in E.SPLITS if E.split_path(n).exists()]
    raise SceneCliError(f"split {split!r} has no episode file ({E.split_path(split)}); build it with "
                        f"`python experiments/build_episodes.py`; splits with files: "
                        f"{', '.join(have) or 'none'}")


def _file_episodes(args):
    """The episodes of `--episodes FILE` (with `--maps`)."""
    from ttsjax.world import sources

    return sources.read_episodes(args.episodes, args.maps)


def resolve_episode(ref: str, args=None):
    """`<split>/<index>` or `<split>/<episode_id>` -> the Episode; with `args.episodes` (a file), `<index>` or
    `<episode_id>` in that file."""
    if args is not None and getattr(args, "episodes", None):
        eps = _file_episodes(args)
        if re.fullmatch(r"\d+", ref):
            if int(ref) >= len(eps):
                raise SceneCliError(f"episode index {ref} is out of range for {args.episodes} ({len(eps)} "
                                    f"episodes: indices 0..{len(eps) - 1})")
            return eps[int(ref)]
        for e in eps:
            if e.episode_id == ref:
                return e
        raise SceneCliError(f"episode {ref!r} is neither an index (0..{len(eps) - 1}) nor an episode id of "
                            f"{args.episodes}")
    if args is not None and getattr(args, "maps", None):
        raise SceneCliError("--maps gives the maps of an episode file of your own (--episodes FILE)")
    if "/" not in ref:
        raise SceneCliError(f"episode {ref!r}: expected <split>/<index>, e.g. ts/0")
    split, key = ref.split("/", 1)
    eps = _episodes(split)
    if re.fullmatch(r"\d+", key):
        i = int(key)
        if i >= len(eps):
            raise SceneCliError(f"episode index {i} is out of range for split {split!r} "
                                f"({len(eps)} episodes: indices 0..{len(eps) - 1})")
        return eps[i]
    for e in eps:
        if e.episode_id == key:
            return e
    raise SceneCliError(f"episode {ref!r}: {key!r} is neither an index (0..{len(eps) - 1}) nor an episode id "
                        f"of split {split!r}")


# ------------------------------------------------------------------------------------------------ list

def cmd_list(args) -> int:
    if args.episodes:
        from ttsjax.world import sources

        eps = _file_episodes(args)
        if args.split is not None:
            eps = sources.select(eps, [args.split], where=args.episodes)[1]
    elif args.maps:
        raise SceneCliError("--maps gives the maps of an episode file of your own (--episodes FILE)")
    elif args.split is None:
        raise SceneCliError("scene list: name a split (e.g. ts) or an episode file (--episodes FILE)")
    else:
        eps = _episodes(args.split)
    w_id = max([len(e.episode_id) for e in eps] + [1])
    w_map = max([len(e.scene) for e in eps] + [1])
    w_t = max([len(e.target.type) for e in eps] + [1])
    out = [f"{e.episode_id:<{w_id}}  {e.scene:<{w_map}}  {e.target.type:<{w_t}}  "
           f"{e.reference_length:>6.1f} m  {e.difficulty}" for e in eps]
    sys.stdout.write("\n".join(out) + "\n")
    return 0


# ------------------------------------------------------------------------------------------------ show

def cmd_show(args) -> int:
    episode = resolve_episode(args.episode, args)
    setup_jax()
    from ttsjax.viz.topdown import render_episode_figure

    render_episode_figure(episode, args.out, args.resolution)
    print(f"wrote {args.out}")
    return 0


# ------------------------------------------------------------------------------------------------ export

def cmd_export(args) -> int:
    episode = resolve_episode(args.episode, args)
    setup_jax()
    from ttsjax.sim.export import export_episode

    export_episode(episode, args.out, args.depth, args.resolution)
    print(f"wrote {args.out}" + (f" and {args.depth}" if args.depth else ""))
    return 0


# ------------------------------------------------------------------------------------------------ validate

def cmd_validate(args) -> int:
    from ttsjax.world import validate

    problems = validate.problems(args.files, maps=args.maps)
    for p in problems:
        print(p)
    if problems:
        raise SceneCliError(f"{len(problems)} problem{'s' if len(problems) > 1 else ''} in "
                            f"{len({p.split(': ', 1)[0] for p in problems})} of {len(args.files)} files")
    print(f"{len(args.files)} file{'s' if len(args.files) > 1 else ''}: no problem found")
    return 0


# ------------------------------------------------------------------------------------------------ argparse

def _resolution(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if not 1 <= v <= 1024:
        raise argparse.ArgumentTypeError(f"resolution must be in 1..1024, got {v}")
    return v


def add_scene_commands(subparsers) -> argparse.ArgumentParser:
    """Register `scene` (with `list`, `show`, `export`) on an argparse subparsers object; each leaf sets
    `func(args) -> exit code` (user errors are printed and give 2)."""
    p = subparsers.add_parser("scene", help="look at the episodes' scenes: list, show, export, validate",
                              description="Look at the episodes' scenes.")
    sub = p.add_subparsers(dest="scene_command", metavar="{list,show,export,validate}")

    def own_files(q):
        q.add_argument("--episodes", default=None, metavar="FILE",
                       help="an episode file of your own (.jsonl or .jsonl.gz); episodes are then named by index "
                            "or id in it")
        q.add_argument("--maps", default=None, metavar="DIR_OR_FILE",
                       help="maps of your own the episodes fly in: a folder (with or without index.json) or a file")


    def usage(args):
        p.print_help(sys.stderr)
        return 2

    p.set_defaults(func=usage)
    q = sub.add_parser("list", help="one line per episode of a split",
                       description="One line per episode: id, map, target type, reference length (m), "
                                   "difficulty.")
    q.add_argument("split", nargs="?", default=None,
                   help="split name, e.g. ts, uo, um, ci_ts (with --episodes: a split field value to keep)")
    own_files(q)
    q.set_defaults(func=cmd_list)
    q = sub.add_parser("show", help="PNG: top-down map, start, target, distractors, path, five depth views",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    q.add_argument("episode", help="<split>/<index> or <split>/<episode_id>, e.g. ts/0 (with --episodes: "
                                   "<index> or <episode_id>)")
    own_files(q)
    q.add_argument("--out", required=True, help="PNG file to write")
    q.add_argument("--resolution", type=_resolution, default=64, help="depth view size (square)")
    q.set_defaults(func=cmd_show)
    q = sub.add_parser("export", help="the episode's MJCF and its start-pose depth (npz)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    q.add_argument("episode", help="<split>/<index> or <split>/<episode_id>, e.g. ts/0 (with --episodes: "
                                   "<index> or <episode_id>)")
    own_files(q)
    q.add_argument("--out", required=True, help="MJCF (.xml) file to write")
    q.add_argument("--depth", default=None, help="npz file for the five depth views and their cameras")
    q.add_argument("--resolution", type=_resolution, default=32, help="depth view size (square)")
    q.set_defaults(func=cmd_export)
    q = sub.add_parser("validate", help="every problem of map and episode files at once (exit 2 if any)",
                       description="Check map files (.json), map indexes (index.json) and episode files (.jsonl, "
                                   ".jsonl.gz): format errors, starts and objects inside geoms, reference paths "
                                   "that collide or end out of sight of the target. Every problem is printed; "
                                   "exit 2 if any.")
    q.add_argument("files", nargs="+", metavar="FILE", help="map, map index or episode files (a folder: its index "
                                                         "or map files, and its episode files)")
    q.add_argument("--maps", default=None, metavar="DIR_OR_FILE",
                   help="maps the episode files fly in (besides maps among FILE and the committed ones)")
    q.set_defaults(func=cmd_validate)
    return p


def main(argv=None) -> int:
    """Standalone entry: `main(["list", "ts"])` is `ttsjax scene list ts`."""
    parser = Parser(prog="ttsjax")
    add_scene_commands(parser.add_subparsers(dest="command"))
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(["scene"] + argv)
    return run_command(args.func, args)


if __name__ == "__main__":
    sys.exit(main())
