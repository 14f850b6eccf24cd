"""The GPU path: stage-1 training throughput and MFU at the paper LAM, and one stage-2 step of a 7B policy.

    bash benchmarks/gpu.sh [OUT]                              # every part, each with its own time limit
    python benchmarks/gpu_bench.py --dry-run                  # CPU: shapes, FLOP counts, the plan; no GPU
    python benchmarks/gpu_bench.py --part stage1 [--compile] [--batches 12 48 96] [--out DIR]
    python benchmarks/gpu_bench.py --part stage2 [--stage2-train-layers 4] [--stage2-batch 8]

Part ``stage1``: ``conla stage1``'s worker loop (``conla.train.loop`` with ``Stage1Step``) on
``LatentActionModel(lam_config("paper"))`` at world size 1, through the DeepSpeed engine that stage's
config builds (bf16 and ZeRO on the GPU, DeepSpeed's fused AdamW, gradient clipping), after warm-up (the
reversed pair encoded too, every loss term on), on random frames in host memory that each step copies to
the GPU as the trainer's batches are; scaled-dot-product attention restricted to the flash kernel (the
run says so if it had to fall back), and ``torch.compile`` (``engine.compile()``) with ``--compile``.
MFU = ``benchmarks.flops.lam_step_flops`` (matmul FLOPs from the model's shapes, 3 x forward) / step
time / the GPU's peak dense bf16 rate (H100 SXM: 989.4 TFLOP/s; see PEAK_TFLOPS, or ``--peak-tflops``).

Part ``stage2``: ``ConLAPolicy.build("llava-7b")`` (7.06 B parameters) built directly on the GPU in bf16,
one training step on a micro-batch of random 336 px frames and instructions. Full AdamW over the 6.76 B
trainable parameters needs about 108 GB of weights, gradients and states (more than one 80 GB GPU), so
this step trains the last ``--stage2-train-layers`` decoder layers of the language model, its final norm
and the latent head (fp32 master weights, fused AdamW, bf16 autocast); everything below runs frozen in
bf16. It measures the step time and the peak GPU memory.

The parts are ``benchmarks/gpu_stage1.py`` and ``benchmarks/gpu_stage2.py``; this module is the command,
the dry run and the results file. Results go to ``OUT/gpu_results.json`` and ``OUT/gpu_results.md`` after every measurement, so a part
stopped by its time limit still leaves what it measured; every timed loop is also bounded by
``--seconds``.
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make `benchmarks` and `conla` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.flops import counted_flops, forward_flops, lam_step_flops
from benchmarks.gpu_stage1 import attention_audit, part_stage1
from benchmarks.gpu_stage2 import part_stage2, stage2_plan

# Dense (no sparsity) bf16 tensor-core peaks from NVIDIA's data sheets, TFLOP/s, by device-name substring.
PEAK_TFLOPS = (
    ("H100 PCIe", 756.0),
    ("H100 NVL", 835.0),
    ("H100", 989.4),  # SXM5 (the "H100 80GB HBM3" of a DGX/HGX)
    ("H200", 989.4),
    ("GH200", 989.4),
    ("A100", 312.0),
)
RESULTS_JSON, RESULTS_MD = "gpu_results.json", "gpu_results.md"


# ----------------------------------------------------------------------------- results file


class Results:
    """The JSON file every part adds to, rewritten (atomically) after each measurement."""

    def __init__(self, out: Path):
        self.out = out
        out.mkdir(parents=True, exist_ok=True)
        path = out / RESULTS_JSON
        self.data: dict[str, Any] = json.loads(path.read_text()) if path.exists() else {}

    def update(self, key: str, value: Any) -> None:
        self.data[key] = value
        self.save()

    def save(self) -> None:
        tmp = self.out / (RESULTS_JSON + ".tmp")
        tmp.write_text(json.dumps(self.data, indent=2, default=str))
        tmp.replace(self.out / RESULTS_JSON)
        (self.out / RESULTS_MD).write_text(render(self.data))


def _f(value: Any, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def render(data: dict[str, Any]) -> str:
    env = data.get("environment", {})
    lines = [
        "# GPU benchmark results",
        "",
        f"Device: {env.get('device', '?')}; peak dense bf16 used for MFU: {_f(env.get('peak_tflops'), '.1f')} TFLOP/s "
        f"({env.get('peak_source', '?')}); torch {env.get('torch', '?')}, CUDA {env.get('cuda', '?')}, "
        f"transformers {env.get('transformers', '?')}; {env.get('date', '')}.",
        "",
    ]
    audit = data.get("attention_audit")
    if audit:
        lines += [
            f"LAM attention: {audit['sdpa_calls']} `scaled_dot_product_attention` calls per forward for "
            f"{audit['expected_calls']} attention layers, {audit['other_attention_modules']} other attention modules: "
            f"{'uses SDPA throughout' if audit['uses_sdpa'] else '**not all attention goes through SDPA**'}.",
            "",
        ]
    stage1 = data.get("stage1", [])
    if stage1:
        lines += [
            f"## Stage 1: the {data.get('stage1_preset', 'paper')} LAM",
            "",
            "| batch | variant | attention kernels | samples/s | step (ms) | TFLOP / step | achieved TFLOP/s | MFU | peak GPU memory (GiB) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in stage1:
            if "error" in r:
                lines.append(f"| {r['batch']} | {r.get('variant', '')} | - | {r['error']} | | | | | |")
                continue
            lines.append(
                f"| {r['batch']} | {r['variant']} | {r['attention']} | {r['samples_per_s']:.1f} | "
                f"{1000 * r['step_s']:.1f} | {r['step_tflop']:.2f} | {r['achieved_tflops']:.1f} | "
                f"{_f(r['mfu'], '.1%')} | {_f(r.get('peak_gib'), '.1f')} |"
            )
        lines.append("")
        kernels = data.get("stage1_kernels")
        if kernels:
            lines += [
                f"Attention kernels seen in one profiled step: {', '.join(kernels['attention']) or 'none'}.",
                "",
            ]
    stage2 = data.get("stage2")
    if stage2:
        lines += [f"## Stage 2: one training step of the {stage2.get('preset', '?')} policy", ""]
        if "error" in stage2:
            lines += [f"Failed: {stage2['error']}", ""]
        lines += [f"- {k}: {v}" for k, v in stage2.items() if k != "error"]
        lines.append("")
    notes = data.get("notes", [])
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def environment(device: str, peak_override: float | None) -> dict[str, Any]:
    import torch

    env: dict[str, Any] = {
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
    }
    try:
        import transformers

        env["transformers"] = transformers.__version__
    except ImportError:
        env["transformers"] = None
    name = torch.cuda.get_device_name(0) if device == "cuda" else "cpu"
    env["device"] = name
    peak, source = peak_override, "--peak-tflops" if peak_override else None
    if peak is None:
        for key, value in PEAK_TFLOPS:
            if key in name:
                peak, source = value, f"data-sheet dense bf16 for '{key}'"
                break
    env["peak_tflops"], env["peak_source"] = peak, source or "unknown device: no MFU (give --peak-tflops)"
    return env


# ----------------------------------------------------------------------------- dry run and main


def dry_run(args) -> dict[str, Any]:
    """Everything that needs no GPU: FLOP counts from the shapes (cross-checked with FlopCounterMode on
    the meta device), the attention audit, the 7B's counts and memory, and the plan of each part."""
    from conla.models.lam import lam_config

    cfg = lam_config(args.lam_preset)
    per_batch = {}
    for batch in args.batches:
        parts = forward_flops(cfg, batch, reverse=True, detail=True)
        per_batch[str(batch)] = {
            "forward_tflop": parts["total"] / 1e12,
            "step_tflop": lam_step_flops(cfg, batch) / 1e12,
            "by_part_gflop": {k: v / 1e9 for k, v in parts.items() if k != "total"},
        }
    b = min(args.batches)
    counted = counted_flops(cfg, b, reverse=True, device="meta")
    mine = forward_flops(cfg, b, reverse=True, losses=False)
    plan = {
        "lam_preset": args.lam_preset,
        "lam_params": sum(p.numel() for p in _meta_lam(cfg).parameters()),
        "flops": per_batch,
        "flop_check": {
            "batch": b,
            "forward_flops_formula": mine,
            "forward_flops_FlopCounterMode_meta": counted,
            "agree": abs(mine - counted) <= 1e-6 * counted,
        },
        "attention_audit": attention_audit(args.lam_preset),
        "stage2": stage2_plan(args.policy_preset, args.stage2_train_layers, args.stage2_batch),
        "steps": [
            f"stage1: batches {args.batches}, compile={args.compile}: {args.warmup} warm-up steps, then up to "
            f"{args.max_steps} steps or {args.seconds:.0f} s per batch; one profiled step lists the attention kernels; "
            f"batch {min(args.batches)} again with the worker loop's per-step finiteness check (a device sync)",
            f"stage2: {args.policy_preset} in bf16 on the GPU, train the last {args.stage2_train_layers} decoder layers + "
            f"norm + head, batch {args.stage2_batch}: 1 warm-up step, then up to {args.stage2_steps} steps or {args.seconds:.0f} s",
        ],
    }
    return plan


def _meta_lam(cfg):
    import torch

    from conla.models.lam import LatentActionModel

    with torch.device("meta"):
        return LatentActionModel(cfg)


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--part", choices=["stage1", "stage2", "all"], default="all")
    parser.add_argument(
        "--dry-run", action="store_true", help="CPU only: shapes, FLOPs and the plan, then exit"
    )
    parser.add_argument("--render", action="store_true", help="rewrite the Markdown from the JSON and exit")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "gpu_results")
    parser.add_argument(
        "--device", default="cuda", help="cuda (default); cpu runs the same code on tiny presets"
    )
    parser.add_argument("--lam-preset", default="paper")
    parser.add_argument("--policy-preset", default="llava-7b")
    parser.add_argument(
        "--batches",
        type=int,
        nargs="+",
        default=[12, 48, 96, 192],
        help="stage-1 batch sizes (12: the paper's per GPU)",
    )
    parser.add_argument("--compile", action="store_true", help="stage 1 through torch.compile")
    parser.add_argument("--warmup", type=int, default=3, help="stage-1 warm-up steps per batch size")
    parser.add_argument(
        "--max-steps", type=int, default=30, help="stage-1 timed steps per batch size, at most"
    )
    parser.add_argument("--seconds", type=float, default=15.0, help="time limit of each timed loop")
    parser.add_argument("--peak-tflops", type=float, default=None, help="peak dense bf16 TFLOP/s for MFU")
    parser.add_argument("--stage2-train-layers", type=int, default=4)
    parser.add_argument("--stage2-batch", type=int, default=8, help="micro-batch (configs/stage2_7b.yaml: 8)")
    parser.add_argument("--stage2-steps", type=int, default=5)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    if args.render:
        results = Results(args.out)
        results.save()
        print((args.out / RESULTS_MD).read_text())
        return 0
    if args.dry_run:
        plan = dry_run(args)
        text = json.dumps(plan, indent=2)
        print(text)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "gpu_plan.json").write_text(text)
        return 0
    import torch

    if args.device == "cuda" and not torch.cuda.is_available():
        print("no CUDA device: run with --dry-run on a CPU machine", file=sys.stderr)
        return 2
    results = Results(args.out)
    results.data["environment"] = environment(args.device, args.peak_tflops)
    results.data["attention_audit"] = attention_audit(args.lam_preset)
    results.data.setdefault("notes", [])
    note = (
        f"stage 2 trains the last {args.stage2_train_layers} decoder layers, the final norm and the head: full AdamW "
        "over a 7B does not fit one 80 GB GPU (see stage2.full_adamw_model_states_gib)"
    )
    if note not in results.data["notes"]:
        results.data["notes"].append(note)
    results.save()
    status = 0
    for part, fn in (("stage1", part_stage1), ("stage2", part_stage2)):
        if args.part not in (part, "all"):
            continue
        try:
            fn(args, results)
        except KeyboardInterrupt:  # the time limit of gpu.sh: keep what was measured
            results.data.setdefault("interrupted", []).append(part)
            results.save()
            return 130
        except Exception as err:  # record and go on to the next part
            key = "stage2" if part == "stage2" else "stage1_error"
            current = results.data.get(key) if isinstance(results.data.get(key), dict) else {}
            results.update(key, {**current, "error": f"{type(err).__name__}: {str(err)[:500]}"})
            status = 1
    print((args.out / RESULTS_MD).read_text())
    return status


if __name__ == "__main__":
    sys.exit(main())
