"""The Ray flags of `ttsjax run` and `ttsjax sweep` (`--ray ADDRESS`, what each task declares, the shard size);
the launcher they select is `ttsjax.sweep.ray_backend` (docs/scale_ray.md)."""

from __future__ import annotations

import argparse

from ttsjax.cli.common import positive_int


def non_negative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return v


def add_ray_arguments(parser: argparse.ArgumentParser, shard_help: str) -> None:
    group = parser.add_argument_group("Ray (the optional extra [ray], docs/scale_ray.md)")
    group.add_argument("--ray", default=None, metavar="ADDRESS",
                       help="run the episodes as Ray tasks: local (start an in-process cluster), auto (the "
                            "cluster this machine is part of) or HOST:PORT (a head node); this process alone "
                            "writes the results")
    group.add_argument("--ray-cpus", type=non_negative, default=1.0, metavar="N", help="CPUs each task declares")
    group.add_argument("--ray-gpus", type=non_negative, default=0.0, metavar="N", help="GPUs each task declares")
    group.add_argument("--ray-shard", type=positive_int, default=None, metavar="N", help=shard_help)
    group.add_argument("--ray-retries", type=int, default=3, metavar="N",
                       help="how often Ray reruns a task whose worker died (max_retries)")


def ray_options(args):
    """The `RayOptions` of the parsed flags, None without --ray."""
    if not getattr(args, "ray", None):
        return None
    from ttsjax.sweep.ray_backend import RayOptions

    return RayOptions(address=args.ray, num_cpus=args.ray_cpus, num_gpus=args.ray_gpus, shard=args.ray_shard,
                      max_retries=max(0, args.ray_retries))
