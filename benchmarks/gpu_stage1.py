"""Stage 1 on one GPU: ``conla stage1``'s worker loop through DeepSpeed at world size 1 (see gpu_bench.py)."""

from __future__ import annotations

import contextlib
import gc
import itertools
import json
import time
from typing import TYPE_CHECKING, Any

from benchmarks.flops import lam_step_flops

if TYPE_CHECKING:
    from benchmarks.gpu_bench import Results

GIB = 2**30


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


def sync(device: str) -> None:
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
        sync(device)
        first_s = time.perf_counter() - t_compile
        if device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        steps, t0 = 0, time.perf_counter()
        while steps < max_steps and (steps < 3 or time.perf_counter() - t0 < seconds):
            loop.run(loop.step + 1)
            steps += 1
            if steps % 5 == 0 or steps == max_steps:
                sync(device)
        sync(device)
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
        sync(device)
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
