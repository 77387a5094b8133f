"""Where a sweep stands and what it will run: each configuration's status in the sweep folder (new / partial /
done, refusing a folder the grid no longer describes or that is not a sweep's), the groups of configurations
that share one compiled program and one seed, and the --dry-run description. Writes nothing.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from ttsjax.evaluation import runspec
from ttsjax.sweep.errors import SweepMismatchError
from ttsjax.sweep.spec import Sweep, fmt_value, role_of


@dataclasses.dataclass
class Group:
    """Configurations that share one compiled program and one seed: one `run_many` call."""

    id: str
    configs: list
    config: Any                  # EvalConfig
    seed: int
    host: bool
    static: dict

    def describe(self) -> dict:
        return {"id": self.id, "configurations": [c.name for c in self.configs], "static": self.static,
                "seed": self.seed, "host_proposer": self.host, "p_max": self.config.p_max,
                "s_max": self.config.s_max, "batch_size": self.config.batch_size,
                "eval": dataclasses.asdict(self.config)}


def done_ids(folder: Path) -> set[str]:
    """Ids of the episodes committed in a configuration's folder (`results.committed_ids`)."""
    from ttsjax.evaluation import results as R

    return R.committed_ids(folder)


def default_out(name: str) -> Path:
    return Path("results") / "sweeps" / name


def plan(sweep: Sweep, out=None, overwrite: bool = False) -> Sweep:
    """Where each configuration stands in `out` (new / partial / done), refusals of a changed grid or of a
    folder that is not a sweep's (SweepMismatchError) or not writable (RunFolderError), and the groups.
    Writes nothing."""
    from ttsjax.evaluation import results as R

    sweep.out = Path(out) if out is not None else default_out(sweep.name)
    sweep.overwrite = overwrite
    old_path = sweep.out / "sweep.json"
    sweep.old = json.loads(old_path.read_text()) if old_path.exists() else None
    sweep.renames = {}
    R.check_writable(sweep.out)
    if sweep.old is None and sweep.out.is_dir():  # a folder that is not a sweep's, with --overwrite too
        if (sweep.out / "config.json").exists():
            raise SweepMismatchError(f"{sweep.out} holds a `ttsjax run` results folder, not a sweep; "
                                     "choose another --out")
        foreign = sorted(e.name for e in sweep.out.iterdir())
        if foreign:
            raise SweepMismatchError(f"{sweep.out} is not empty and holds no sweep ({foreign[0]} is not a "
                                     "sweep's: it has no sweep.json); choose another --out")
    if not overwrite:
        problems = []
        ident = lambda settings: json.dumps(R.jsonable(settings), sort_keys=True)  # noqa: E731
        by_settings = {ident(c.settings): c for c in sweep.configs}
        # an existing configuration is found by its settings: one whose name changed (values inserted in a
        # list, a new varied key) keeps its results under the new name; one the grid lost is refused
        for old in (sweep.old or {}).get("configurations", []):
            if not (sweep.out / old["name"]).is_dir():
                continue
            new = by_settings.get(ident(old["settings"]))
            if new is None:
                varied = old.get("varied", {})        # sweep.json is written with sorted keys
                shown = ", ".join(f"{k}={fmt_value(varied[k])}" for k in sweep.old.get("varied_keys", varied)
                                  if k in varied)
                problems.append(f"{old['name']}{f' ({shown})' if shown else ''} is no longer in the grid")
            elif new.name != old["name"]:
                sweep.renames[old["name"]] = new.name
        source = {v: k for k, v in sweep.renames.items()}
        for c in sweep.configs:
            if c.name not in source and c.name in sweep.renames:
                continue                      # this folder holds another configuration, which moves away
            folder = sweep.out / source.get(c.name, c.name)
            if c.name in source and (sweep.out / c.name).exists() and c.name not in sweep.renames:
                problems.append(f"{c.name} exists and {folder.name} holds the same configuration")
                continue
            try:
                if not R.holds_run(folder):
                    continue
            except R.RunFolderError as e:
                problems.append(str(e))
                continue
            cfg_path = folder / "config.json"
            stored = json.loads(cfg_path.read_text())
            if "settings" not in stored:
                problems.append(f"{folder} holds a run that is not part of a sweep")
                continue
            diff = R.config_differences(stored["settings"], c.settings, ())
            if diff:
                problems.append(f"{folder.name} holds other settings than the grid's {c.name}: " + ", ".join(
                    f"{k}={fmt_value(c.settings.get(k))} (was {fmt_value(stored['settings'].get(k))})"
                    for k in diff))
                continue
            ids = {e.episode_id for e in c.episodes}
            done = done_ids(folder) & ids
            c.done = len(done)
            mpath = folder / "metrics.json"
            metrics_ok = mpath.exists() and json.loads(mpath.read_text()).get("all", {}).get("n") == len(ids)
            c.status = "done" if done == ids and metrics_ok else "partial" if done else "new"
            if c.status == "partial":
                c.stored_max = (stored["eval"]["p_max"], stored["eval"]["s_max"])
        if problems:
            raise SweepMismatchError(
                f"{sweep.out} holds a sweep the grid no longer describes:\n" + "\n".join(f"  - {p}" for p in problems)
                + "\nrun the original grid, choose another --out, or pass --overwrite to replace it")
    sweep.groups = make_groups(sweep.configs)
    return sweep


def make_groups(configs) -> list[Group]:
    """Configurations with equal static settings and seed share a group (a host proposer's run alone);
    p_max / s_max are the group's largest par / ser unless set. A partly finished configuration keeps the
    maxima it started with (its decisions table stays one shape)."""
    keyed: dict[tuple, list] = {}
    for c in configs:
        s = c.settings
        static = tuple((k, json.dumps(s[k])) for k in s if role_of(k) in ("static", "unclassified", "host"))
        key = (static, s["seed"], c.index if s.get("vlm") is not None else None)
        keyed.setdefault(key, []).append(c)
    subgroups: list[tuple[list, int, int]] = []
    for members in keyed.values():
        s0 = members[0].settings
        p_max = s0["p_max"] or max(c.settings["par"] for c in members)
        s_max = s0["s_max"] or max(c.settings["ser"] for c in members)
        by_max: dict[tuple, list] = {}
        for c in members:
            by_max.setdefault(c.stored_max or (p_max, s_max), []).append(c)
        subgroups += [(m, pm, sm) for (pm, sm), m in by_max.items()]
    subgroups.sort(key=lambda g: g[0][0].index)
    groups = []
    for i, (members, p_max, s_max) in enumerate(subgroups):
        s0 = members[0].settings
        n_items = sum(len(c.episodes) for c in members)
        config = runspec.eval_config(members[0].args(), n_items, p_max, s_max)
        static = {k: s0[k] for k in s0 if role_of(k) in ("static", "unclassified")}
        group = Group(f"g{i}", members, config, int(s0["seed"]), s0.get("vlm") is not None, static)
        for c in members:
            c.group = group.id
        groups.append(group)
    return groups


def describe(sweep: Sweep) -> str:
    """The expanded configurations and groups (what --dry-run prints)."""
    lines = [f"sweep {sweep.name}: {len(sweep.configs)} configurations in {len(sweep.groups)} groups "
             f"-> {sweep.out}/" + (" (replacing what is there)" if sweep.overwrite else "")]
    header = ["configuration"] + sweep.varied_keys + ["episodes", "group", "status"]
    rows = [[c.name] + [fmt_value(c.varied[k]) for k in sweep.varied_keys] +
            [str(len(c.episodes)), c.group, c.status if c.status != "partial" else f"partial {c.done}"]
            for c in sweep.configs]
    widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]
    lines += ["  " + "  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in [header] + rows]
    lines += [f"  (the folder {old} becomes {new})" for old, new in sweep.renames.items()]
    lines.append("groups (one compiled program and one run_many call each):")
    varied_static = [k for k in sweep.varied_keys if role_of(k) in ("static", "unclassified", "run", "host")]
    for g in sweep.groups:
        todo = sum(len(c.episodes) - c.done for c in g.configs if c.status != "done")
        what = ", ".join(f"{k}={fmt_value(g.configs[0].settings[k])}" for k in varied_static)
        lines.append(f"  {g.id}: {what + ', ' if what else ''}p_max={g.config.p_max}, s_max={g.config.s_max}, "
                     f"batch {g.config.batch_size}, seed {g.seed}{', host proposer' if g.host else ''}: "
                     f"{len(g.configs)} configurations, {todo} episodes to run")
    return "\n".join(lines)

