"""The ``conla`` command: one subcommand per job, each a thin door to a library function.

    conla generate-sample OUT [--clips N] [--seed S] [--corrupt N] [--layout ssv2|bridge|both] [--hide-cues]
                                 [--constant-light]
    conla generate-sample OUT --counterfactual GROUPS [--seed S] [--hide-cues] [--constant-light]
    conla prepare  -c CONFIG [key=value ...]
    conla stage1   -c CONFIG [key=value ...]
    conla label-latents -c CONFIG [key=value ...]
    conla stage2   -c CONFIG [key=value ...]
    conla stage3   -c CONFIG [key=value ...]
    conla plan-memory -c CONFIG [key=value ...]
    conla serve    -c CONFIG [key=value ...]
    conla evaluate -c CONFIG [key=value ...]
    conla sweep    -c CONFIG [key=value ...]
    conla simulate -c CONFIG [key=value ...]
    conla sim-demos -c CONFIG [key=value ...]
    conla pipeline [-c CONFIG] [key=value ...]

Every command takes ``--verbose``: Ray's, PyTorch's and DeepSpeed's own output unfiltered (by default
the known-harmless messages listed in :mod:`conla.logs` are dropped where they arise).
Every config job is one entry of :data:`conla.registry.JOBS`, run through :func:`conla.job.run_job`.
``key=value`` overrides are dotted paths into the job's typed config (``pairs.size=128``);
``preset=NAME`` picks a named preset; ``--print-config`` shows the resolved config and exits.
User mistakes (bad config, missing files) print one ``error:`` line and exit with status 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence

from conla import logs
from conla.config import UserError, dump_yaml
from conla.job import Job, run_job
from conla.storage import StoreUnavailable


def _config_job(job: Job) -> Callable[[argparse.Namespace], int]:
    def handler(args: argparse.Namespace) -> int:
        cfg = job.load_config(args.config, args.overrides)
        if args.print_config:
            print(dump_yaml(cfg), end="")
            return 0
        text = job.describe(run_job(job, cfg))
        if text:
            print(text)
        return 0

    return handler


def _generate_sample(args: argparse.Namespace) -> int:
    from conla.data.counterfactual import generate_counterfactuals
    from conla.data.sample import generate_sample

    scene_options = {"hide_cues": args.hide_cues, "constant_light": args.constant_light}
    if args.counterfactual is not None:
        if args.clips is not None or args.corrupt:
            raise UserError("--counterfactual writes groups of 3 clips; leave out --clips and --corrupt")
        if args.counterfactual < 1:
            raise UserError(f"--counterfactual must be >= 1, got {args.counterfactual}")
        info = generate_counterfactuals(args.out, groups=args.counterfactual, seed=args.seed, **scene_options)
        info = {**info, "clips": info["ssv2"]["videos"], "groups": info["ssv2"]["groups"]}
        print(f"wrote a synthetic counterfactual set (SSv2 layout) to {os.path.abspath(args.out)}")
    else:
        clips = 24 if args.clips is None else args.clips
        if clips < 1:
            raise UserError(f"--clips must be >= 1, got {clips}")
        layouts = {"ssv2": args.layout != "bridge", "bridge": args.layout != "ssv2"}
        info = generate_sample(
            args.out, clips=clips, seed=args.seed, corrupt=args.corrupt, **scene_options, **layouts
        )
        print(f"wrote synthetic sample data to {os.path.abspath(args.out)}")
    for key, value in info.items():
        if isinstance(value, str | int | float):
            print(f"  {key}: {value}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from conla.registry import JOBS

    parser = argparse.ArgumentParser(
        prog="conla", description="ConLA: latent action learning from videos on Ray."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--verbose",
        action="store_true",
        help="everything Ray, PyTorch and DeepSpeed print, unfiltered (see conla/logs.py)",
    )

    gen = sub.add_parser(
        "generate-sample",
        help="write synthetic sample data with known motions (SSv2 + Bridge layouts)",
        parents=[common],
    )
    gen.add_argument("out", help="output folder")
    gen.add_argument("--clips", type=int, default=None, help="clips per dataset layout (default 24)")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--corrupt", type=int, default=0, help="also write N intentionally bad entries")
    gen.add_argument(
        "--layout",
        choices=("both", "ssv2", "bridge"),
        default="both",
        help="which dataset layouts to write (default both; ssv2 comes with manifest/, segments of long videos)",
    )
    gen.add_argument(
        "--counterfactual",
        type=int,
        metavar="GROUPS",
        help="instead: GROUPS counterfactual groups in the SSv2 layout (base, same scene with another "
        "motion, same motion in another scene), for the counterfactual measure of conla evaluate",
    )
    gen.add_argument(
        "--hide-cues",
        action="store_true",
        help="SSv2 clips whose first frame does not tell the motion: paths centred at random, sizes "
        "x0.7-1.6, half of the lateral hands pulling (8 classes; docs/ablation.md)",
    )
    gen.add_argument(
        "--constant-light",
        action="store_true",
        help="SSv2 clips with the illumination gain held at 1 (no ramp, no flicker), every other draw "
        "unchanged: a diagnosis of what the latent codes follow (docs/ablation.md)",
    )
    gen.set_defaults(handler=_generate_sample)

    for name, job in JOBS.items():
        p = sub.add_parser(name, help=job.help, description=job.help, parents=[common])
        p.add_argument(
            "-c", "--config", required=job.needs_config, help=f"YAML config (e.g. configs/local/{name}.yaml)"
        )
        p.add_argument(
            "overrides", nargs="*", metavar="key=value", help="dotted overrides, e.g. pairs.size=128"
        )
        p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
        p.set_defaults(handler=_config_job(job))
    return parser


def job_main(name: str, argv: Sequence[str] | None = None) -> int:
    """The entry point of ``jobs/<name>.py`` (``ray job submit ... -- python jobs/<name>.py``)."""
    return main([name, *(sys.argv[1:] if argv is None else argv)])


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logs.set_verbose(args.verbose)
    logs.quiet_driver()
    try:
        return args.handler(args)
    except UserError as err:
        print(f"conla {args.command}: error: {err}", file=sys.stderr)
        return 2
    except StoreUnavailable as err:  # not the user's mistake: the store refused; run again later
        print(f"conla {args.command}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"conla {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
