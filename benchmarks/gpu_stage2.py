"""Stage 2 on one GPU: the 7B policy's step with the last decoder layers trained (see gpu_bench.py)."""

from __future__ import annotations

import json
import time
from typing import TYPE_CHECKING, Any

from benchmarks.gpu_stage1 import GIB, sync

if TYPE_CHECKING:
    from benchmarks.gpu_bench import Results

FULL_ADAMW_BYTES_PER_PARAM = 2 + 2 + 4 + 4 + 4  # bf16 weight and grad, fp32 master, Adam m and v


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
    sync(device)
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
        sync(device)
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
