"""Top-down maps of an episode: geom footprints coloured by category, start pose, reference path, target and
distractors; the `ttsjax scene show` figure with the five start-pose depth views."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ttsjax.sim.export import FOVY_DEG, MAX_DEPTH, episode_geoms, start_depth
from ttsjax.world import scene as sc

TARGET_RGBA = (0.85, 0.0, 0.0, 1.0)
DISTRACTOR_RGBA = (1.0, 0.55, 0.0, 1.0)


def convex_hull(pts: np.ndarray) -> np.ndarray:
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
        if t == sc.BOX:
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * s
            w = p + corners @ r.T
            patches.append(Polygon(convex_hull(w[:, :2]), closed=True))
            tops.append(w[:, 2].max())
        elif t == sc.SPHERE:
            patches.append(Circle(p[:2], s[0]))
            tops.append(p[2] + s[0])
        else:  # cylinder or capsule: axis = local z, half-length s[1]
            axis = r[:, 2]
            lateral = math.hypot(axis[0], axis[1])
            tops.append(p[2] + abs(axis[2]) * s[1] + (s[0] if t == sc.CAPSULE else s[0] * lateral))
            if lateral < 1e-3:
                patches.append(Circle(p[:2], s[0]))
            else:
                if t == sc.CAPSULE:  # stadium: discs of radius r about both projected ends
                    ends = [p + sg * s[1] * axis for sg in (-1, 1)]
                    pts = np.concatenate([e[:2] + s[0] * ring[:, :2] for e in ends])
                else:
                    pts = np.concatenate([(p + sg * s[1] * axis + s[0] * ring @ r.T)[:, :2]
                                          for sg in (-1, 1)])
                patches.append(Polygon(convex_hull(pts), closed=True))
    return patches, np.asarray(tops)


def draw_map(ax, geoms, episode, extent, title, close_up: bool):
    from matplotlib.collections import PatchCollection

    from ttsjax.world import objects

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

    scene = maps.episode_map(episode)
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
    draw_map(ax_map, geoms, episode, scene.extent,
              f"map {episode.scene} ({scene.style}), {len(scene.geoms)} geoms", close_up=False)
    # close-up of the target and its distractors (and the path's end)
    pts = np.stack([episode.target_position, episode.reference_path[-1]]
                   + [d.pos for d in episode.distractors])[:, :2]
    c = 0.5 * (pts.min(0) + pts.max(0))
    half = max(0.5 * (pts.max(0) - pts.min(0)).max() + 6.0, 15.0)
    draw_map(ax_zoom, geoms, episode, (c[0] - half, c[1] - half, c[0] + half, c[1] + half),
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
