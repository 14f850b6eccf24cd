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

Results go to ``OUT/gpu_results.json`` and ``OUT/gpu_results.md`` after every measurement, so a part
stopped by its time limit still leaves what it measured; every timed loop is also bounded by
``--seconds``.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import itertools
import json
import sys
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: make `benchmarks` and `conla` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.flops import counted_flops, forward_flops, lam_step_flops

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
GIB = 2**30
FULL_ADAMW_BYTES_PER_PARAM = 2 + 2 + 4 + 4 + 4  # bf16 weight and grad, fp32 master, Adam m and v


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


# ----------------------------------------------------------------------------- stage 1


def attention_audit(preset: str = "debug") -> dict[str, Any]:
    """Does every attention layer of the LAM go through ``F.scaled_dot_product_attention``? Counts its
    calls in one forward (on the meta device: no arithmetic) against the attention layers the config
    implies, and looks for any other attention module."""
    import torch
    import torch.nn.functional as F
    from torch import nn

    from conla.models.lam import LatentActionModel, lam_config

    cfg = lam_config(preset)
    calls = 0
    original = F.scaled_dot_product_attention

    def counting(*args, **kwargs):
        nonlocal calls
        calls += 1
        return original(*args, **kwargs)

    with torch.device("meta"):
        model = LatentActionModel(cfg)
        o_t = torch.rand(2, 3, cfg.image_size, cfg.image_size)
    F.scaled_dot_product_attention = counting
    try:
        model(o_t, o_t, reverse=True)
    finally:
        F.scaled_dot_product_attention = original
    expected = cfg.spatial_layers + cfg.temporal_layers + 2 * cfg.decoder_layers
    other = sum(isinstance(m, nn.MultiheadAttention) for m in model.modules())
    return {
        "preset": preset,
        "sdpa_calls": calls,
        "expected_calls": expected,
        "other_attention_modules": other,
        "uses_sdpa": calls == expected and other == 0,
    }


def _frames(batch: int, size: int) -> dict[str, Any]:
    """One batch as the trainer's data gives it: uint8 frames (N, H, W, 3) and class ids, in host memory."""
    import numpy as np

    rng = np.random.default_rng(0)
    return {
        "frame_t": rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8),
        "frame_tk": rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8),
        "class_id": rng.integers(0, 8, batch),
    }


def _sync(device: str) -> None:
    import torch

    if device == "cuda":
        torch.cuda.synchronize()


def _sdpa_context(kind: str):
    from torch.nn.attention import SDPBackend, sdpa_kernel

    if kind == "flash":
        return sdpa_kernel([SDPBackend.FLASH_ATTENTION])
    return contextlib.nullcontext()


def stage1_loop(preset: str, batch: int, device: str, trainer_syncs: bool):
    """``conla stage1``'s worker loop (conla.train.loop) at world size 1: the DeepSpeed engine of the
    stage's config (bf16 and ZeRO on the GPU, fp32 on CPU), every loss term on from the first step,
    the same batch over and over, no checkpoints and no logging. ``trainer_syncs``: with the loop's
    per-step finiteness check (a device sync); without it, the guard is a no-op."""
    from conla.config import build
    from conla.train.config import Stage1Config
    from conla.train.guards import check_finite
    from conla.train.loop import WorkerLoop, one_process
    from conla.train.stage1 import Stage1Step

    never = 10**9
    cfg = build(
        Stage1Config,
        {
            "model": {"preset": preset},
            "loss": {"warmup_steps": 0},  # the reversed pair encoded and every loss term on
            "optim": {"batch_size": batch, "steps": never},
            "scaling": {"num_workers": 1, "use_gpu": device == "cuda"},
            "log": {"every": never, "images_every": 0},
            "checkpoint": {"every": never},
        },
    )
    guard = check_finite if trainer_syncs else (lambda terms, step: None)
    data = itertools.repeat(_frames(batch, cfg.model.image_size))
    return WorkerLoop(Stage1Step(cfg), one_process(data, device == "cuda", guard))


def stage1_batch(
    preset: str,
    batch: int,
    device: str,
    compile_model: bool,
    seconds: float,
    max_steps: int,
    warmup: int,
    peak: float | None,
    trainer_syncs: bool = False,
    kernels: bool = False,
) -> dict[str, Any]:
    """Train the LAM on one batch size: warm-up steps, then steps until ``seconds`` or ``max_steps``;
    ``kernels``: then one profiled step (``attention_kernels``), under the row's ``kernels``."""
    import torch

    torch.manual_seed(0)
    gc.collect()
    if device == "cuda":
        torch.cuda.empty_cache()  # the previous batch size's engine is gone
    loop = stage1_loop(preset, batch, device, trainer_syncs)
    if compile_model:
        loop.engine.compile()
    attention, refused = "flash", None
    t_compile = time.perf_counter()
    try:
        with _sdpa_context("flash"):
            loop.run(1)
    except RuntimeError as err:  # no flash kernel for some call: say so, and measure the default choice
        if "out of memory" in str(err).lower():
            raise
        attention, refused = "default (flash refused)", str(err).splitlines()[0][:200]
    with _sdpa_context(attention):
        loop.run(1 + warmup)
        _sync(device)
        first_s = time.perf_counter() - t_compile
        if device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        steps, t0 = 0, time.perf_counter()
        while steps < max_steps and (steps < 3 or time.perf_counter() - t0 < seconds):
            loop.run(loop.step + 1)
            steps += 1
            if steps % 5 == 0 or steps == max_steps:
                _sync(device)
        _sync(device)
        elapsed = time.perf_counter() - t0
    step_s = elapsed / steps
    flops = lam_step_flops(loop.engine.module.cfg, batch, reverse=True)
    achieved = flops / step_s / 1e12
    result = {
        "batch": batch,
        "compile": compile_model,
        "variant": ("compiled" if compile_model else "eager")
        + (" + trainer's syncs" if trainer_syncs else ""),
        "attention": attention,
        "engine": type(loop.engine).__name__,
        "zero_stage": loop.engine.zero_optimization_stage(),
        "bf16": loop.engine.bfloat16_enabled(),
        "steps": steps,
        "step_s": step_s,
        "samples_per_s": batch / step_s,
        "step_tflop": flops / 1e12,
        "achieved_tflops": achieved,
        "mfu": achieved / peak if peak else None,
        "warmup_s": first_s,
    }
    if refused:
        result["flash_refused"] = refused
    if device == "cuda":
        result["peak_gib"] = torch.cuda.max_memory_allocated() / GIB
    if kernels:
        result["kernels"] = attention_kernels(loop, device)
    return result


def attention_kernels(loop, device: str) -> dict[str, Any]:
    """The kernels of one training step of ``loop`` (torch.profiler): which attention kernels ran, and
    the 8 that took the most time (GPU time on cuda, CPU self time on cpu)."""
    from torch.profiler import ProfilerActivity, profile

    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device == "cuda" else [])
    with _sdpa_context("flash"), profile(activities=activities) as prof:
        loop.run(loop.step + 1)
        _sync(device)
    attr = "device_time_total" if device == "cuda" else "self_cpu_time_total"
    events = sorted(
        (e for e in prof.key_averages() if getattr(e, attr) > 0 and not e.key.startswith("ProfilerStep")),
        key=lambda e: -getattr(e, attr),
    )
    if device == "cuda":  # kernels only, not the aten ops that launched them
        events = [e for e in events if not e.key.startswith("aten::")]
    words = ("flash", "fmha", "attention", "sdpa")
    total = sum(getattr(e, attr) for e in events) or 1
    return {
        "attention": sorted({e.key[:90] for e in events if any(w in e.key.lower() for w in words)}),
        "top": [{"kernel": e.key[:100], "share": round(getattr(e, attr) / total, 4)} for e in events[:8]],
    }


def part_stage1(args, results: Results) -> None:
    import torch

    device = args.device
    if device == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    peak = results.data["environment"]["peak_tflops"]
    results.data["stage1_preset"] = args.lam_preset
    rows = [r for r in results.data.get("stage1", []) if r.get("compile") != args.compile]
    timing = (args.seconds, args.max_steps, args.warmup, peak)
    for batch in args.batches:
        try:
            rows.append(stage1_batch(args.lam_preset, batch, device, args.compile, *timing))
        except torch.cuda.OutOfMemoryError:
            variant = "compiled" if args.compile else "eager"
            rows.append(
                {"batch": batch, "compile": args.compile, "variant": variant, "error": "out of GPU memory"}
            )
            torch.cuda.empty_cache()
            results.update("stage1", rows)
            break
        results.update("stage1", rows)
        print(json.dumps(rows[-1]), flush=True)
    if not args.compile:
        # What the worker loop's per-step reads of the losses cost, at the paper's batch per GPU, and
        # the kernels of one of its steps.
        rows.append(
            stage1_batch(args.lam_preset, min(args.batches), device, False, *timing, True, kernels=True)
        )
        results.data["stage1_kernels"] = rows[-1].pop("kernels")
        results.update("stage1", rows)


# ----------------------------------------------------------------------------- stage 2


def build_policy(preset: str, device: str):
    """The policy in bf16, built where it will run (a 7B on the GPU: no fp32 copy on the host)."""
    import torch

    from conla.models.policy import ConLAPolicy

    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.bfloat16)
    try:
        with torch.device(device):
            policy = ConLAPolicy.build(preset)
    finally:
        torch.set_default_dtype(previous)
    return policy


def freeze_plan(policy, train_layers: int) -> dict[str, int]:
    """Freeze all but the last ``train_layers`` decoder layers, the final norm and the head; return counts."""
    policy.requires_grad_(False)
    lm = policy.language_model
    trained = [*list(lm.layers)[-train_layers:], lm.norm, policy.head] if train_layers else [policy.head]
    for module in trained:
        module.requires_grad_(True)
    total = sum(p.numel() for p in policy.parameters())
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)
    full = total - sum(p.numel() for p in policy.vision_tower.parameters())
    return {"total": total, "trainable": trainable, "full_trainable": full, "layers": len(lm.layers)}


def stage2_step_flops(policy, batch: int, sequence: int) -> int:
    """Approximate matmul FLOPs of the stage-2 step: 2 x weights x tokens for every linear layer that
    runs forward (vision tower on its patches, projector on the image tokens, language model on the whole
    sequence), plus 2 x that again for the trained layers' backward; attention products left out."""
    import torch

    vision = policy.vlm.config.vision_config
    patches = (vision.image_size // vision.patch_size) ** 2 + 1  # + the class token
    image_tokens = int(policy.vlm.config.image_seq_length)

    def weights(module) -> int:
        return sum(m.weight.numel() for m in module.modules() if isinstance(m, torch.nn.Linear))

    def trained(module) -> int:
        return sum(
            m.weight.numel()
            for m in module.modules()
            if isinstance(m, torch.nn.Linear) and m.weight.requires_grad
        )

    lm = policy.language_model
    forward = (
        2 * weights(policy.vision_tower) * patches
        + 2 * weights(policy.vlm.model.multi_modal_projector) * image_tokens
        + 2 * weights(lm) * sequence
        + 2 * policy.head.weight.numel() * policy.spec.num_tokens
    )
    backward = 4 * trained(lm) * sequence + 4 * policy.head.weight.numel() * policy.spec.num_tokens
    return batch * (forward + backward)


def stage2_plan(preset: str, train_layers: int, batch: int) -> dict[str, Any]:
    """Parameter counts and memory of the stage-2 step, from the policy built on the meta device."""
    policy = build_policy(preset, "meta")
    counts = freeze_plan(policy, train_layers)
    weights = counts["total"] * 2
    states = counts["trainable"] * (4 + 4 + 4 + 4)  # fp32 master weight, grad, Adam m and v
    return {
        "preset": preset,
        "params_total": counts["total"],
        "params_trained": counts["trainable"],
        "train_layers": f"last {train_layers} of {counts['layers']} decoder layers + final norm + latent head",
        "batch": batch,
        "image_tokens": int(policy.vlm.config.image_seq_length),
        "planned_bf16_weights_gib": weights / GIB,
        "planned_trained_states_gib": states / GIB,
        "full_adamw_model_states_gib": (
            counts["total"] * 2 + counts["full_trainable"] * (FULL_ADAMW_BYTES_PER_PARAM - 2)
        )
        / GIB,
    }


def part_stage2(args, results: Results) -> None:
    import numpy as np
    import torch
    import torch.nn.functional as F

    device = args.device
    plan = stage2_plan(args.policy_preset, args.stage2_train_layers, args.stage2_batch)
    info: dict[str, Any] = {**plan, "status": "building"}
    results.update("stage2", info)
    t0 = time.perf_counter()
    policy = build_policy(args.policy_preset, device)
    freeze_plan(policy, args.stage2_train_layers)
    trained = [p for p in policy.parameters() if p.requires_grad]
    for p in trained:  # fp32 master weights for what trains; the frozen rest stays bf16
        p.data = p.data.float()
    policy.train()
    info["build_s"] = time.perf_counter() - t0
    info["attn_implementation"] = getattr(policy.vlm.config.text_config, "_attn_implementation", None)
    if device == "cuda":
        info["weights_gib"] = torch.cuda.memory_allocated() / GIB
    results.update("stage2", info)
    opt = torch.optim.AdamW(trained, lr=2e-5, betas=(0.9, 0.95), weight_decay=0.0, fused=True)
    rng = np.random.default_rng(0)
    size = policy.image_size
    frames = rng.integers(0, 256, (args.stage2_batch, size, size, 3), dtype=np.uint8)
    texts = ["put the spoon in the pot to the left of the stove"] * args.stage2_batch
    inputs = policy.inputs(frames, texts, torch.device(device))
    targets = torch.from_numpy(
        rng.integers(0, policy.spec.vocab, (args.stage2_batch, policy.spec.num_tokens))
    ).to(device)
    info["sequence_length"] = int(inputs["input_ids"].shape[1])
    info["approx_step_tflop"] = stage2_step_flops(policy, args.stage2_batch, info["sequence_length"]) / 1e12

    def step() -> float:
        with torch.autocast(device_type=device, dtype=torch.bfloat16):
            logits = policy(**inputs, targets=targets)  # teacher forcing, as the training step
        loss = F.cross_entropy(logits.float().reshape(-1, logits.shape[-1]), targets.reshape(-1))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trained, 1.0, foreach=True)
        opt.step()
        opt.zero_grad(set_to_none=True)
        return loss

    info["status"] = "warm-up"
    results.update("stage2", info)
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    step()
    _sync(device)
    info["first_step_s"] = time.perf_counter() - t0
    if device == "cuda":
        info["peak_allocated_gib"] = torch.cuda.max_memory_allocated() / GIB
        info["peak_reserved_gib"] = torch.cuda.max_memory_reserved() / GIB
    results.update("stage2", info)
    times = []
    t_start = time.perf_counter()
    while len(times) < args.stage2_steps and (not times or time.perf_counter() - t_start < args.seconds):
        t0 = time.perf_counter()
        loss = step()
        _sync(device)
        times.append(time.perf_counter() - t0)
        info.update(
            {
                "status": "done" if len(times) >= args.stage2_steps else "timing",
                "steps_timed": len(times),
                "step_s_median": float(np.median(times)),
                "step_s_min": min(times),
                "samples_per_s": args.stage2_batch / float(np.median(times)),
                "tokens_per_s": args.stage2_batch * info["sequence_length"] / float(np.median(times)),
                "loss": float(loss),
            }
        )
        peak = results.data["environment"]["peak_tflops"]
        achieved = info["approx_step_tflop"] / info["step_s_median"]
        info["approx_achieved_tflops"] = achieved
        info["approx_mfu"] = achieved / peak if peak else None
        if device == "cuda":
            info["peak_allocated_gib"] = torch.cuda.max_memory_allocated() / GIB
            info["peak_reserved_gib"] = torch.cuda.max_memory_reserved() / GIB
        results.update("stage2", info)
    info["status"] = "done"
    results.update("stage2", info)
    print(json.dumps(info), flush=True)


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
