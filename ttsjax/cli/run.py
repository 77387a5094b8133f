"""`ttsjax run`: evaluate episodes (default: the ci subsets, surrogate VLM, Par 3 Ser 2). Its flags are
generated from `RunOptions`; options -> EvalConfig / EvalParams / config.json is `ttsjax.evaluation.runspec`."""

from __future__ import annotations

import argparse
import datetime
import sys
from pathlib import Path

from ttsjax.cli.common import CliError, EpisodesArgument, add_option_arguments, parse_devices, setup_jax
from ttsjax.cli.ray_args import add_ray_arguments, ray_options
from ttsjax.cli.vlm_args import add_vlm_arguments
from ttsjax.evaluation.options import OPTIONS


def add_run_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser("run", help="evaluate episodes (default: the ci subsets, surrogate VLM, Par 3 Ser 2)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    opts = [o for o in OPTIONS.values() if o.cli and o.group is None]
    at = [o.name for o in opts].index("episodes")      # --episodes takes a count or a file: its own action
    add_option_arguments(p, opts[:at])
    p.add_argument("--episodes", action=EpisodesArgument, default=None, metavar="N|FILE",
                   help="N: the first N episodes of each split; FILE: an episode file of your own (.jsonl or "
                        ".jsonl.gz, docs/formats.md, 'Bring your own world'), with --maps for maps of your own; "
                        "give it twice for both (--episodes FILE --episodes N)")
    add_option_arguments(p, opts[at + 1:])
    p.add_argument("--detector-param", action="append", default=[], metavar="NAME=VALUE",
                   help="a knob of the baseline stop detector (repeatable): px50, px_scale, vis_power, sim_power, "
                        "resolution, max_box_w, max_box_h (docs/protocol.md)")
    p.add_argument("--surrogate-params", default=None, metavar="FILE",
                   help="a knob file (the fitted_knobs.json `ttsjax calibrate` writes, docs/calibrate.md) or a "
                        "built-in knob set (paper_single_pass: the baseline protocol's; handset: the built-in "
                        "values) in place of the protocol's: its surrogate and detector knobs replace the "
                        "built-in values; --detect-prob, --false-stop-prob and --detector-param given explicitly "
                        "win over it")
    add_vlm_arguments(p)
    add_ray_arguments(p, "episodes per task (default: the episodes over the cluster's task slots, at most "
                         "--batch-size)")
    p.set_defaults(func=cmd_run)
    return p


def _cell(m: dict, key: str) -> str:
    return "  n/a" if m.get(key) is None else f"{m[key]:5.1f}"


def format_table(metrics: dict, splits, label: str) -> str:
    """The paper's layout: one row, NE / SR / OSR / SPL per split (the episodes' split field). A split without
    metrics raises CliError: a column of n/a would hide that none of its episodes was evaluated."""
    empty = [s for s in splits if not (metrics.get(s.upper()) or metrics.get(s))]
    if empty:
        raise CliError(f"no episode of split {empty[0]!r} was evaluated (metrics group episodes by their field "
                       f"'split'; groups: {', '.join(k for k in metrics if '/' not in k and k != 'all')})")
    head = f"| {'method':<28} |" + "".join(f" {s.upper():>7} NE | {'SR':>5} | {'OSR':>5} | {'SPL':>5} |"
                                            for s in splits)
    rule = "|" + "-" * 30 + "|" + "------------|-------|-------|-------|" * len(splits)
    cells = []
    for s in splits:
        m = metrics.get(s.upper()) or metrics.get(s) or {}
        cells.append(f" {_cell(m, 'NE'):>10} | {_cell(m, 'SR')} | {_cell(m, 'OSR')} | {_cell(m, 'SPL')} |")
    return "\n".join([head, rule, f"| {label:<28} |" + "".join(cells)])


def platform_line(platform: dict) -> str:
    """What a run prints of where it runs: `platform cpu, 2 of 2 devices (cpu)`."""
    return (f"platform {platform['platform']}, {platform['devices']} of {platform['available']} "
            f"device{'s' if platform['available'] > 1 else ''} ({', '.join(platform['device_kinds'])})")


def cmd_run(args) -> int:
    try:
        devices = parse_devices(args.devices)
    except argparse.ArgumentTypeError as e:
        raise CliError(f"--devices: {e}") from None
    platform = setup_jax(args.platform, devices)
    from ttsjax.evaluation import loop as EV
    from ttsjax.evaluation import runspec
    from ttsjax.evaluation.progress import Progress
    from ttsjax.policy import proposers as P
    from ttsjax.sweep import ray_backend  # Ray itself is imported only with --ray

    ray = ray_options(args)
    if ray is not None:
        if args.vlm:
            raise CliError("--ray runs the JAX-native proposers; run a real VLM (--vlm) without --ray")
        ray_backend.import_ray()
        ray_backend.check_address(ray.address)
    splits, eps = runspec.load_episodes(args)
    try:
        config = runspec.eval_config(args, len(eps), devices=platform["devices"])
        EV.sharding_mesh(platform["devices"], config)           # a device count the config cannot use
    except (ValueError, KeyError) as e:
        raise CliError(str(e)) from None
    if platform["platform"] != "cpu" and config.depth_backend != "jax":
        raise CliError(f"--depth-backend {config.depth_backend} is MuJoCo's C ray caster, a host callback: on "
                       f"{platform['platform']} use the JAX caster (--depth-backend jax, the default)")
    problems = runspec.value_problems(args)
    if problems:
        raise CliError(problems[0])

    out = Path(args.out or Path("results") / "runs" / datetime.datetime.now().strftime("%Y%m%d-%H%M%S"))
    from ttsjax.evaluation.results import ConfigMismatchError, RunFolderError, check_target

    try:  # the folder before anything writes into it (a host proposer's record goes there too)
        check_target(out, args.resume, args.overwrite)
    except FileExistsError as e:
        raise CliError(str(e)) from None
    host = None
    if args.vlm:
        from ttsjax.policy.vlm.factory import host_proposer

        try:
            host = host_proposer(args, run_dir=out, episodes=eps)
        except (ValueError, FileNotFoundError, KeyError) as e:
            raise CliError(str(e)) from None
    ev = EV.Evaluator(config, host_proposer=host, devices=platform["devices"])
    params = runspec.eval_params(ev, args)
    run_config = {**runspec.run_config(args, splits, eps, config, ev, host, params, out), "platform": platform}
    if args.resume and (changed := runspec.resume_problems(out, run_config)):
        runspec.close_host(host, out)
        raise CliError(f"refusing to resume {out}: {'; '.join(changed)}")
    if args.vlm == "openai":
        from ttsjax.policy.vlm.proposer import cost_line

        print(cost_line(len(eps), args.par, args.ser, args.max_decisions), file=sys.stderr)
    print(platform_line(platform), file=sys.stderr)
    progress = Progress(len(eps), not args.quiet)
    from ttsjax.policy.vlm.store import ReplayMissing

    try:
        if ray is None:
            records, metrics, timing = EV.evaluate(eps, config, params, out_dir=out, run_config=run_config,
                                                   resume=args.resume, overwrite=args.overwrite, seed=args.seed,
                                                   progress=progress, evaluator=ev)
        else:
            records, metrics, timing = ray_backend.evaluate(eps, config, params, ray, out_dir=out,
                                                            run_config=run_config, resume=args.resume,
                                                            overwrite=args.overwrite, seed=args.seed,
                                                            progress=progress)
    except (ConfigMismatchError, FileExistsError, RunFolderError, ReplayMissing) as e:
        progress.close()
        raise CliError(str(e)) from None
    except KeyboardInterrupt:
        progress.close()
        print(f"\ninterrupted: finished episodes are kept in {out}; continue with --resume", file=sys.stderr)
        return 130
    except P.ProposerUnavailable as e:
        progress.close()
        print(f"\nthe proposer is unavailable ({e}); finished episodes are kept in {out}; "
              "continue with --resume", file=sys.stderr)
        return 3
    except ray_backend.ShardFailed as e:
        progress.close()
        print(f"\n{e}; finished episodes are kept in {out}; continue with --resume", file=sys.stderr)
        return 3
    finally:
        runspec.close_host(host, out)
    progress.close()
    label = f"{host.name if host is not None else args.proposer} (Par {args.par}, Ser {args.ser})"
    print(format_table(metrics, splits, label))
    if host is not None and hasattr(host, "endpoint_lines"):
        print("\n" + "\n".join(host.endpoint_lines()))
    print(f"\n{timing['episodes']} episodes in {timing['wall_s']:.1f} s "
          f"(first decision incl. compile {timing['first_decision_s']:.1f} s); results in {out}/")
    return 0
