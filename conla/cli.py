"""The ``conla`` command: one subcommand per job, each a thin door to a library function.

    conla generate-sample OUT [--clips N] [--seed S] [--corrupt N]
    conla prepare  -c CONFIG [key=value ...]
    conla stage1   -c CONFIG [key=value ...]
    conla label-latents -c CONFIG [key=value ...]
    conla stage2   -c CONFIG [key=value ...]
    conla stage3   -c CONFIG [key=value ...]
    conla plan-memory -c CONFIG [key=value ...]
    conla serve    -c CONFIG [key=value ...]
    conla evaluate -c CONFIG [key=value ...]
    conla sweep    -c CONFIG [key=value ...]
    conla pipeline [-c CONFIG] [key=value ...]

``key=value`` overrides are dotted paths into the job's typed config (``pairs.size=128``);
``preset=NAME`` picks a named preset; ``--print-config`` shows the resolved config and exits.
User mistakes (bad config, missing files) print one ``error:`` line and exit with status 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

from conla.config import Section, UserError, dump_yaml, load_config


def _config_job(cls: type[Section], run: Callable[[Any], Any]) -> Callable[[argparse.Namespace], int]:
    def handler(args: argparse.Namespace) -> int:
        cfg = load_config(cls, args.config, args.overrides)
        if args.print_config:
            print(dump_yaml(cfg), end="")
            return 0
        run(cfg)
        return 0

    return handler


def _prepare(cfg) -> None:
    from conla.data.prepare import prepare

    print(prepare(cfg).describe())


def _stage1(cfg) -> None:
    from conla.train.stage1 import run_stage1

    print(run_stage1(cfg).describe())


def _label_latents(cfg) -> None:
    from conla.data.latents import describe, label_latents

    print(describe(label_latents(cfg)))


def _stage2(cfg) -> None:
    from conla.train.policy_train import run_stage2

    print(run_stage2(cfg).describe())


def _stage3(cfg) -> None:
    from conla.train.policy_train import run_stage3

    print(run_stage3(cfg).describe())


def _plan_memory(cfg) -> None:
    from conla.plan import format_plan, run_plan_memory

    print(format_plan(run_plan_memory(cfg)), end="")


def _serve(cfg) -> None:
    from conla.serve.app import serve_policy

    serve_policy(cfg)  # checks, prints the URL and a curl example, blocks until Ctrl-C


def _evaluate(cfg) -> None:
    from conla.eval import run_evaluate

    print(run_evaluate(cfg).describe())


def _sweep(cfg) -> None:
    from conla.tune import run_sweep

    print(run_sweep(cfg).describe())


def _pipeline(cfg) -> None:
    from conla.pipeline import run_pipeline

    run_pipeline(cfg)


def _generate_sample(args: argparse.Namespace) -> int:
    from conla.data.sample import generate_sample

    if args.clips < 1:
        raise UserError(f"--clips must be >= 1, got {args.clips}")
    info = generate_sample(args.out, clips=args.clips, seed=args.seed, corrupt=args.corrupt)
    print(f"wrote synthetic sample data to {os.path.abspath(args.out)}")
    for key, value in info.items():
        if isinstance(value, str | int | float):
            print(f"  {key}: {value}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from conla.data.config import PrepareConfig
    from conla.data.latents import LabelLatentsConfig
    from conla.eval.config import EvaluateConfig
    from conla.pipeline import PipelineConfig
    from conla.serve.app import ServeConfig
    from conla.train.config import Stage1Config
    from conla.train.policy_config import Stage2Config, Stage3Config
    from conla.tune import SweepConfig

    parser = argparse.ArgumentParser(
        prog="conla", description="ConLA: latent action learning from videos on Ray."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    gen = sub.add_parser(
        "generate-sample", help="write synthetic sample data with known motions (SSv2 + Bridge layouts)"
    )
    gen.add_argument("out", help="output folder")
    gen.add_argument("--clips", type=int, default=24, help="clips per dataset layout (default 24)")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--corrupt", type=int, default=0, help="also write N intentionally bad entries")
    gen.set_defaults(handler=_generate_sample)

    jobs = {
        "prepare": (
            PrepareConfig,
            _prepare,
            "Ray Data: decode, pair and label a dataset -> Parquet + rejects",
            True,
        ),
        "stage1": (Stage1Config, _stage1, "latent action model: Ray Train + DeepSpeed ZeRO", True),
        "label-latents": (
            LabelLatentsConfig,
            _label_latents,
            "stage-1 encoder over a dataset -> latent action tokens",
            True,
        ),
        "stage2": (
            Stage2Config,
            _stage2,
            "latent action pretraining of the policy (Ray Train + ZeRO-3)",
            True,
        ),
        "stage3": (Stage3Config, _stage3, "action finetuning of the policy on robot actions", True),
        "plan-memory": (
            Stage2Config,
            _plan_memory,
            "per-GPU memory of the policy under ZeRO-2/3 for 1-64 GPUs (no GPU or weights needed)",
            True,
        ),
        "serve": (
            ServeConfig,
            _serve,
            "the stage-3 policy over HTTP (Ray Serve), 127.0.0.1 by default",
            True,
        ),
        "evaluate": (
            EvaluateConfig,
            _evaluate,
            "latent-action quality: codebook, NMI/purity, probes, transplant, t-SNE",
            True,
        ),
        "sweep": (
            SweepConfig,
            _sweep,
            "Ray Tune sweeps over stage-1 keys (each trial a Ray Train run)",
            True,
        ),
        "pipeline": (PipelineConfig, _pipeline, "every stage in order; the default needs no data", False),
    }
    for name, (cls, run, help_text, needs_config) in jobs.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.add_argument(
            "-c", "--config", required=needs_config, help=f"YAML config (e.g. configs/local/{name}.yaml)"
        )
        p.add_argument(
            "overrides", nargs="*", metavar="key=value", help="dotted overrides, e.g. pairs.size=128"
        )
        p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
        p.set_defaults(handler=_config_job(cls, run))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.handler(args)
    except UserError as err:
        print(f"conla {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"conla {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
