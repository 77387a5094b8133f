"""`ttsjax scene ...`: look at the world an episode is flown in.

    ttsjax scene list <split>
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

An episode is named `<split>/<index>` (0-based position in the split) or `<split>/<episode_id>`.
User errors (unknown split, index out of range, ...) print one line to stderr and return exit code 2.
"""

from __future__ import annotations

import argparse
import functools
import math
import os
import re
import sys
from pathlib import Path

import numpy as np

MAX_DEPTH = 100.0
FOVY_DEG = 90.0
TARGET_RGBA = (0.85, 0.0, 0.0, 1.0)
DISTRACTOR_RGBA = (1.0, 0.55, 0.0, 1.0)


class SceneCliError(Exception):
    """A user error of a scene command: printed without a traceback, exit code 2."""


# ------------------------------------------------------------------------------------------------ helpers

def _episodes(split: str):
    """The episodes of `split`; a CI split without a committed file is drawn from its committed parent."""
    from ttsjax.world import episodes as E
    from ttsjax.world import splits as splits_lib

    if split not in E.SPLITS:
        raise SceneCliError(f"unknown split {split!r}; valid splits: {', '.join(E.SPLITS)}")
    if E.split_path(split).exists():
        try:
            return E.load_split(split)
        except E.EpisodeFormatError as e:
            raise SceneCliError(str(e)) from None
    parent = E.SPLITS[split].parent
    if parent is not None and E.split_path(parent).exists():
        return splits_lib.generate_split(split, parent=E.load_split(parent))
    have = [n for n in E.SPLITS if E.split_path(n).exists()]
    raise SceneCliError(f"split {split!r} has no episode file ({E.split_path(split)}); build it with "
                        f"`python experiments/build_episodes.py`; splits with files: "
                        f"{', '.join(have) or 'none'}")


def resolve_episode(ref: str):
    """`<split>/<index>` or `<split>/<episode_id>` -> the Episode."""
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


def _setup_jax():
    os.environ.setdefault("JAX_PLATFORMS", "cpu")


@functools.lru_cache(maxsize=None)
def _depth_jit(resolution: int):
    import jax

    from ttsjax.sim import depth

    return jax.jit(lambda g, p, y: depth.cast_depth(g, p, y, resolution, MAX_DEPTH, FOVY_DEG))


def start_depth(geoms, pos, yaw, resolution: int) -> np.ndarray:
    """(5, H, W) float32 depth of `geoms` (scene.Geoms) at pose (pos, yaw), with the JAX caster."""
    import jax.numpy as jnp

    from ttsjax.sim import collision

    dg = collision.to_device_geoms(geoms)
    out = _depth_jit(int(resolution))(dg, jnp.asarray(pos, jnp.float32), jnp.asarray(yaw, jnp.float32))
    return np.asarray(out, np.float32)


def episode_geoms(episode, scene=None):
    """Target + distractor geoms followed by the map's geoms (host `scene.Geoms`)."""
    from ttsjax.world import maps
    from ttsjax.world import scene as sc

    scene = scene or maps.load_map(episode.scene)
    return sc.Geoms.concatenate([episode.object_geoms(), scene.geoms])


# ------------------------------------------------------------------------------------------------ list

def cmd_list(args) -> int:
    eps = _episodes(args.split)
    w_id = max([len(e.episode_id) for e in eps] + [1])
    w_map = max([len(e.scene) for e in eps] + [1])
    w_t = max([len(e.target.type) for e in eps] + [1])
    out = [f"{e.episode_id:<{w_id}}  {e.scene:<{w_map}}  {e.target.type:<{w_t}}  "
           f"{e.reference_length:>6.1f} m  {e.difficulty}" for e in eps]
    sys.stdout.write("\n".join(out) + "\n")
    return 0


# ------------------------------------------------------------------------------------------------ show

def _hull(pts: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of 2-D points, Andrew's monotone chain."""
    pts = np.unique(np.round(pts, 6), axis=0)
    if len(pts) < 3:
        return pts

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def half(points):
        h = []
        for p in points:
            while len(h) >= 2 and cross(h[-2], h[-1], p) <= 0:
                h.pop()
            h.append(p)
        return h[:-1]

    return np.array(half(pts) + half(pts[::-1]))


def footprint_patches(geoms):
    """(patches, top heights): one matplotlib patch per geom's top-down footprint. Boxes: rotated polygons
    (hull of the projected corners); vertical cylinders/capsules and spheres: circles; tilted cylinders and
    capsules: hull of their sampled outline."""
    from matplotlib.patches import Circle, Polygon

    mats = geoms.rotation_matrices()
    patches, tops = [], []
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    ring = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], -1)
    for i in range(len(geoms)):
        t, p, r, s = int(geoms.type[i]), geoms.pos[i], mats[i], geoms.size[i]
        if t == 6:
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * s
            w = p + corners @ r.T
            patches.append(Polygon(_hull(w[:, :2]), closed=True))
            tops.append(w[:, 2].max())
        elif t == 2:
            patches.append(Circle(p[:2], s[0]))
            tops.append(p[2] + s[0])
        else:  # cylinder (5) or capsule (3): axis = local z, half-length s[1]
            axis = r[:, 2]
            lateral = math.hypot(axis[0], axis[1])
            tops.append(p[2] + abs(axis[2]) * s[1] + (s[0] if t == 3 else s[0] * lateral))
            if lateral < 1e-3:
                patches.append(Circle(p[:2], s[0]))
            else:
                if t == 3:  # stadium: discs of radius r about both projected ends
                    ends = [p + sg * s[1] * axis for sg in (-1, 1)]
                    pts = np.concatenate([e[:2] + s[0] * ring[:, :2] for e in ends])
                else:
                    pts = np.concatenate([(p + sg * s[1] * axis + s[0] * ring @ r.T)[:, :2]
                                          for sg in (-1, 1)])
                patches.append(Polygon(_hull(pts), closed=True))
    return patches, np.asarray(tops)


def _draw_map(ax, geoms, episode, extent, title, close_up: bool):
    from matplotlib.collections import PatchCollection

    from ttsjax.world import objects
    from ttsjax.world import scene as sc

    patches, tops = footprint_patches(geoms)
    order = np.argsort(tops, kind="stable")  # taller geoms drawn last (on top)
    colours = np.array([sc.CATEGORY_RGBA[sc.CATEGORIES[int(c)]] for c in geoms.category])
    colours[geoms.category == sc.CATEGORIES.index("target")] = TARGET_RGBA
    colours[geoms.category == sc.CATEGORIES.index("distractor")] = DISTRACTOR_RGBA
    coll = PatchCollection([patches[i] for i in order], facecolors=colours[order], edgecolors="0.15",
                           linewidths=0.3, zorder=2)
    ax.add_collection(coll)
    path = np.asarray(episode.reference_path)
    ax.plot(path[:, 0], path[:, 1], "-", color="#1f77ff", lw=1.8, zorder=4, label="reference path")
    ax.plot(path[-1, 0], path[-1, 1], "s", ms=5, mfc="white", mec="#1f77ff", zorder=5, label="path end")
    s = episode.start_pos
    ax.plot(s[0], s[1], "o", ms=9, mfc="#00c000", mec="black", zorder=6, label="start")
    x0, y0, x1, y1 = extent
    arrow = (0.25 if close_up else 0.08) * max(x1 - x0, y1 - y0)
    tip = (s[0] + arrow * math.cos(episode.start_yaw), s[1] + arrow * math.sin(episode.start_yaw))
    if x0 <= s[0] <= x1 and y0 <= s[1] <= y1:  # drawn even where the tip leaves the axes
        ax.annotate("", xy=tip, xytext=(s[0], s[1]), arrowprops=dict(arrowstyle="-|>", color="#00a000", lw=2),
                    zorder=6, annotation_clip=False)
    t = episode.target_position
    # in the close-up the object markers are hollow so that the objects' own footprints show through
    ax.plot(t[0], t[1], "*", ms=22 if close_up else 16, mfc="none" if close_up else "red",
            mec="darkred" if close_up else "black", mew=1.5 if close_up else 1.0, zorder=7,
            label=f"target: {episode.target.type}")
    markers = ["X", "D", "P", "v", "^", "<", ">", "h"]
    for k, d in enumerate(episode.distractors):
        c = objects.object_centre(d.type, d.pos)
        ax.plot(c[0], c[1], markers[k % len(markers)], ms=16 if close_up else 9,
                mfc="none" if close_up else "orange", mec="saddlebrown" if close_up else "black",
                mew=1.5 if close_up else 1.0, zorder=7,
                label=f"distractor {k + 1}: {d.type}")
        if close_up:
            ax.annotate(f"{k + 1}", (c[0], c[1]), xytext=(9, 9), textcoords="offset points", fontsize=10,
                        weight="bold", zorder=8)
    if close_up:
        ax.annotate("T", (t[0], t[1]), xytext=(10, -14), textcoords="offset points", fontsize=10,
                    weight="bold", color="darkred", zorder=8)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=10)
    ax.set_facecolor("#e8eee4")


def render_episode_figure(episode, out, resolution: int = 64):
    """Write the `scene show` PNG of one episode; returns the (5, H, W) depth it shows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.gridspec import GridSpec
    from matplotlib.patches import Patch

    from ttsjax.sim import depth
    from ttsjax.world import maps
    from ttsjax.world import scene as sc

    scene = maps.load_map(episode.scene)
    geoms = episode_geoms(episode, scene)
    dep = start_depth(geoms, episode.start_pos, episode.start_yaw, resolution)

    fig = plt.figure(figsize=(16, 10.5))
    outer = GridSpec(2, 1, figure=fig, height_ratios=[2.3, 1], hspace=0.16, left=0.05, right=0.95, top=0.93,
                     bottom=0.06)
    top = outer[0].subgridspec(1, 3, width_ratios=[1, 1, 0.42], wspace=0.18)
    ax_map = fig.add_subplot(top[0])
    ax_zoom = fig.add_subplot(top[1])
    ax_leg = fig.add_subplot(top[2])
    ax_leg.axis("off")
    _draw_map(ax_map, geoms, episode, scene.extent,
              f"map {episode.scene} ({scene.style}), {len(scene.geoms)} geoms", close_up=False)
    # close-up of the target and its distractors (and the path's end)
    pts = np.stack([episode.target_position, episode.reference_path[-1]]
                   + [d.pos for d in episode.distractors])[:, :2]
    c = 0.5 * (pts.min(0) + pts.max(0))
    half = max(0.5 * (pts.max(0) - pts.min(0)).max() + 6.0, 15.0)
    _draw_map(ax_zoom, geoms, episode, (c[0] - half, c[1] - half, c[0] + half, c[1] + half),
              "close-up: target (T) and distractors (1, 2, ...)", close_up=True)
    handles, labels = ax_map.get_legend_handles_labels()
    used = [sc.CATEGORIES[k] for k in sorted(set(int(k) for k in geoms.category))]
    cat_handles = [Patch(facecolor=sc.CATEGORY_RGBA[c], edgecolor="0.15", label=c)
                   for c in used if c not in ("target", "distractor")]
    cat_handles += [Patch(facecolor=TARGET_RGBA, edgecolor="0.15", label="target geoms"),
                    Patch(facecolor=DISTRACTOR_RGBA, edgecolor="0.15", label="distractor geoms")]
    ax_leg.legend(handles + cat_handles, labels + [h.get_label() for h in cat_handles], loc="center left",
                  fontsize=9, framealpha=0.95, title="legend", borderaxespad=0.0)

    bottom = outer[1].subgridspec(1, 6, width_ratios=[1, 1, 1, 1, 1, 0.06], wspace=0.12)
    im = None
    axes_d = []
    for v, name in enumerate(depth.VIEW_NAMES):
        ax = fig.add_subplot(bottom[v])
        im = ax.imshow(dep[v], cmap="viridis", vmin=0.0, vmax=MAX_DEPTH, interpolation="nearest")
        ax.set_title(f"{name}  (min {dep[v].min():.1f} m)", fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
        axes_d.append(ax)
    cb = fig.colorbar(im, cax=fig.add_subplot(bottom[5]))
    cb.set_label("depth (m)")
    s = episode.start_pos
    fig.suptitle(f"{episode.episode_id}  |  map {episode.scene}  |  target {episode.target.type}  |  "
                 f"reference {episode.reference_length:.1f} m ({episode.difficulty})  |  start "
                 f"({s[0]:.1f}, {s[1]:.1f}, {s[2]:.1f}) m, yaw {math.degrees(episode.start_yaw):.0f} deg  |  "
                 f"depth {resolution}x{resolution}, fovy {FOVY_DEG:.0f} deg",
                 fontsize=11)
    fig.text(0.5, 0.012, episode.instruction, ha="center", fontsize=8.5, wrap=True)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return dep


def cmd_show(args) -> int:
    episode = resolve_episode(args.episode)
    _setup_jax()
    render_episode_figure(episode, args.out, args.resolution)
    print(f"wrote {args.out}")
    return 0


# ------------------------------------------------------------------------------------------------ export

def episode_mjcf(episode, scene=None, max_depth: float = MAX_DEPTH) -> str:
    """The episode's MJCF: map, target and distractors, the UAV body `uav` (free joint) at the start position
    and yaw, and its rotor actuators. The ground plane reaches `max_depth` beyond the map's extent so that
    every ground hit of a start-pose depth ray lies on it."""
    from ttsjax.sim import quadrotor
    from ttsjax.world import maps
    from ttsjax.world import scene as sc

    scene = scene or maps.load_map(episode.scene)
    x0, y0, x1, y1 = scene.extent
    pos = [float(v) for v in episode.start_pos]
    uav = quadrotor.uav_body_xml(quadrotor.QuadParams(), pos=pos)
    quat = [float(v) for v in sc.yaw_quat(float(episode.start_yaw))]

    def f(a):  # full precision
        return " ".join(repr(v) for v in a)

    new_tag = f'<body name="uav" pos="{f(pos)}" quat="{f(quat)}">'
    uav, n = re.subn(r'<body name="uav"[^>]*>', new_tag, uav, count=1)
    if n != 1:  # pragma: no cover - guards a change of uav_body_xml
        raise RuntimeError("uav_body_xml no longer produces <body name=\"uav\" ...>")
    xml = sc.scene_to_mjcf(scene, extra=episode.object_geoms(), uav_xml=uav,
                           ground_size=0.5 * max(x1 - x0, y1 - y0) + max_depth + 20.0,
                           model_name=episode.episode_id)
    act = quadrotor.uav_actuator_xml(quadrotor.QuadParams())
    return xml.replace("</mujoco>", act + "\n</mujoco>", 1)


def model_obstacle_geoms(model):
    """The exported model's obstacle geoms (all primitives except the ground plane and the uav body's),
    as compiled: `scene.Geoms` in model order."""
    import mujoco

    from ttsjax.world import scene as sc

    uav = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "uav")
    keep = np.flatnonzero(np.isin(model.geom_type, list(sc.GEOM_NAMES)) & (model.geom_bodyid != uav))
    n = len(keep)
    return sc.Geoms(type=model.geom_type[keep].astype(np.int32), pos=model.geom_pos[keep].copy(),
                    quat=model.geom_quat[keep].copy(), size=model.geom_size[keep].copy(),
                    rgba=model.geom_rgba[keep].astype(float), category=np.full(n, sc.CATEGORIES.index("misc"),
                                                                               np.int32))


def export_episode(episode, out_xml, out_npz=None, resolution: int = 32) -> dict:
    """Write the episode's MJCF (and, with `out_npz`, its start-pose depth and cameras); returns the npz
    arrays ({} without `out_npz`)."""
    import mujoco

    from ttsjax.sim import depth

    xml = episode_mjcf(episode)
    model = mujoco.MjModel.from_xml_string(xml)  # the exported XML must compile
    out_xml = Path(out_xml)
    out_xml.parent.mkdir(parents=True, exist_ok=True)
    out_xml.write_text(xml)
    arrays = {}
    if out_npz is not None:
        # cast on the geoms as the exported model holds them (MJCF text rounds to 6 significant digits)
        geoms = model_obstacle_geoms(model)
        dep = start_depth(geoms, episode.start_pos, episode.start_yaw, resolution)
        cam_pos, cam_mat = depth.camera_frames(np.asarray(episode.start_pos, float), float(episode.start_yaw),
                                               xp=np)
        arrays = dict(depth=dep.astype(np.float32), cam_pos=np.array(cam_pos, np.float64),
                      cam_mat=np.array(cam_mat, np.float64), fovy=np.full(5, FOVY_DEG),
                      resolution=np.int64(resolution), max_depth=np.float64(MAX_DEPTH),
                      view_names=np.array(depth.VIEW_NAMES))
        out_npz = Path(out_npz)
        out_npz.parent.mkdir(parents=True, exist_ok=True)
        with open(out_npz, "wb") as f:
            np.savez_compressed(f, **arrays)
    return arrays


def cmd_export(args) -> int:
    episode = resolve_episode(args.episode)
    _setup_jax()
    export_episode(episode, args.out, args.depth, args.resolution)
    print(f"wrote {args.out}" + (f" and {args.depth}" if args.depth else ""))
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


def _guarded(fn):
    @functools.wraps(fn)
    def run(args):
        try:
            return fn(args)
        except SceneCliError as e:
            print(f"ttsjax scene: error: {e}", file=sys.stderr)
            return 2
    return run


def add_scene_commands(subparsers) -> argparse.ArgumentParser:
    """Register `scene` (with `list`, `show`, `export`) on an argparse subparsers object; each leaf sets
    `func(args) -> exit code` (user errors are printed and give 2)."""
    p = subparsers.add_parser("scene", help="look at the episodes' scenes: list, show, export",
                              description="Look at the episodes' scenes.")
    sub = p.add_subparsers(dest="scene_command", metavar="{list,show,export}")

    def usage(args):
        p.print_help(sys.stderr)
        return 2

    p.set_defaults(func=usage)
    q = sub.add_parser("list", help="one line per episode of a split",
                       description="One line per episode: id, map, target type, reference length (m), "
                                   "difficulty.")
    q.add_argument("split", help="split name, e.g. ts, uo, um, ci_ts")
    q.set_defaults(func=_guarded(cmd_list))
    q = sub.add_parser("show", help="PNG: top-down map, start, target, distractors, path, five depth views",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    q.add_argument("episode", help="<split>/<index> or <split>/<episode_id>, e.g. ts/0")
    q.add_argument("--out", required=True, help="PNG file to write")
    q.add_argument("--resolution", type=_resolution, default=64, help="depth view size (square)")
    q.set_defaults(func=_guarded(cmd_show))
    q = sub.add_parser("export", help="the episode's MJCF and its start-pose depth (npz)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    q.add_argument("episode", help="<split>/<index> or <split>/<episode_id>, e.g. ts/0")
    q.add_argument("--out", required=True, help="MJCF (.xml) file to write")
    q.add_argument("--depth", default=None, help="npz file for the five depth views and their cameras")
    q.add_argument("--resolution", type=_resolution, default=32, help="depth view size (square)")
    q.set_defaults(func=_guarded(cmd_export))
    return p


def main(argv=None) -> int:
    """Standalone entry: `main(["list", "ts"])` is `ttsjax scene list ts`."""
    parser = argparse.ArgumentParser(prog="ttsjax")
    add_scene_commands(parser.add_subparsers(dest="command"))
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(["scene"] + argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
