"""`ttsjax episodes generate`: episodes for any map, by the generator of the built-in splits.

    ttsjax episodes generate --map NAME_OR_FILE [--maps DIR_OR_FILE] --n N --split-name S --seed K
                             [--objects seen|unseen|all] --out FILE.jsonl[.gz] [--overwrite]

Each episode has a start in the air, a target and 2-4 look-alike distractors on open ground, the baseline's
instruction and a reference path from the planner, checked for clearance and line of sight
(`ttsjax.world.splits.generate_episodes`). Ids are `<S>-<index:05d>`; episode i is drawn from its own random
stream (K, S, i), so the same arguments give the same bytes. `.gz` files are gzip-compressed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ttsjax.cli.common import CliError, positive_int


def _resolve_map(text: str, maps_option: str | None):
    """The scene of `--map`: a map file, else a name among `--maps` and the committed maps."""
    from ttsjax.world import maps

    path = Path(text)
    if path.suffix == ".json" and path.is_file():
        if maps_option is not None:
            raise CliError("--map names a file: leave --maps out (or name the map: --map NAME --maps DIR)")
        return maps.load_map_file(path)
    source = maps.combined(maps.open_maps(maps_option) if maps_option else None)
    if text not in source:
        raise maps.unknown_map(text, source.names())
    return source.load(text)


def cmd_generate(args) -> int:
    from ttsjax.world import episodes as E
    from ttsjax.world import splits

    out = Path(args.out)
    if not (out.name.endswith(".jsonl") or out.name.endswith(".jsonl.gz")):
        raise CliError(f"--out {out}: an episode file ends in .jsonl or .jsonl.gz")
    if out.exists() and not args.overwrite:
        raise CliError(f"{out} exists; pass --overwrite to replace it")
    if not args.split_name or "/" in args.split_name or args.split_name in E.RESERVED_SPLIT_NAMES:
        raise CliError(f"--split-name {args.split_name!r}: a non-empty name without '/', not 'all'")
    if not 0 <= args.seed < 2**32:
        raise CliError(f"--seed must be in [0, 4294967295], got {args.seed}")
    scene = _resolve_map(args.map, args.maps)

    def progress(i):
        if not args.quiet:
            print(f"\r{i + 1}/{args.n} episodes", end="", file=sys.stderr, flush=True)

    try:
        eps = splits.generate_episodes(scene, args.n, args.split_name, args.seed, args.objects, progress=progress)
    except RuntimeError as e:
        raise CliError(f"{e}: the map may be too small or too crowded for the generator (open ground for the "
                       "objects, free space at 6-20 m, paths of 50-500 m; docs/formats.md)") from None
    finally:
        if not args.quiet:
            print(file=sys.stderr)
    if out.name.endswith(".gz"):
        E.save_episodes(out, eps)
    else:
        save_plain(out, eps)
    easy = sum(e.difficulty == "easy" for e in eps)
    print(f"wrote {out}: {len(eps)} episodes of split {args.split_name!r} on map {scene.name!r} "
          f"({easy} easy, {len(eps) - easy} hard)")
    return 0


def save_plain(path: Path, eps) -> None:
    """Episodes as plain JSON lines (the format of `episodes.save_episodes`, uncompressed), atomically."""
    import json

    from ttsjax.world import files

    path.parent.mkdir(parents=True, exist_ok=True)
    files.atomic_write_text(path, "".join(json.dumps(e.to_dict(), separators=(",", ":")) + "\n" for e in eps))


def add_episodes_commands(subparsers) -> argparse.ArgumentParser:
    """Register `episodes` (with `generate`)."""
    p = subparsers.add_parser("episodes", help="make episode files: generate",
                              description="Make episode files for maps of your own.")
    sub = p.add_subparsers(dest="episodes_command", metavar="{generate}")

    def usage(args):
        p.print_help(sys.stderr)
        return 2

    p.set_defaults(func=usage)
    q = sub.add_parser("generate", help="episodes for any map, by the built-in splits' generator",
                       description=__doc__.split("\n\n")[2].strip().replace("\n", " "),
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    q.add_argument("--map", required=True, metavar="NAME_OR_FILE",
                   help="the map: a map file (.json), or a name among --maps and the committed maps")
    q.add_argument("--maps", default=None, metavar="DIR_OR_FILE",
                   help="maps of your own to look --map up in: a folder (with or without index.json) or a file")
    q.add_argument("--n", type=positive_int, required=True, help="number of episodes")
    q.add_argument("--split-name", required=True, help="the episodes' split field (and id prefix)")
    q.add_argument("--seed", type=int, required=True, help="random seed, 0 .. 2**32-1")
    q.add_argument("--objects", choices=("seen", "unseen", "all"), default="seen",
                   help="target types: the seen split's, the unseen split's, or both")
    q.add_argument("--out", required=True, help="episode file to write (.jsonl or .jsonl.gz)")
    q.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    q.add_argument("--quiet", action="store_true", help="no progress on stderr")
    q.set_defaults(func=cmd_generate)
    return p
