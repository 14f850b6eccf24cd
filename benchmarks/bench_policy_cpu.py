"""The 7B policy's stage-2 step on CPU, per sample: measured on shortened copies, extrapolated by layer.

    python benchmarks/bench_policy_cpu.py [--batch 1] [--steps 3] [--threads 2]

LLaVA-1.5-7B in fp32 with AdamW states needs over 100 GiB, more than this machine holds, so the step
is timed on the 7B's shapes with fewer layers: the language model (Llama-2-7B width, 4096 wide, MLP
11008, vocabulary 32064) and the vision tower (CLIP ViT-L/14 at 336 px) each with 1 or 2 of their 32
and 24 layers. The step is stage 2's as ``conla stage2`` runs it: vision tower frozen, teacher-forced
latent tokens, cross-entropy, backward, gradient clipping and a fused AdamW step, one 336 px frame and
the prompt a sample. With ``t(L, V) = a + b L + c V`` fit from the shapes (1, 1), (2, 1) and (1, 2),
the full model's step is ``a + 32 b + 24 c``: the fixed part (embeddings, projector, head, the
optimizer over them) once, each layer's cost as measured. Every time is the median of ``--steps``
steps after a warm-up one; CPU time of the process (so a loaded machine changes wall time, not it) is
reported beside wall time.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

LM_LAYERS, VISION_LAYERS = 32, 24
SHAPES = ((1, 1), (2, 1), (1, 2))


def build(text_layers: int, vision_layers: int):
    from transformers import LlavaForConditionalGeneration

    from conla.models.policy import ConLAPolicy, vlm_config

    config = vlm_config("llava-7b")
    config.text_config.num_hidden_layers = text_layers
    config.vision_config.num_hidden_layers = vision_layers
    torch.manual_seed(0)
    debug = ConLAPolicy.build("debug")  # its prompt spec and tokenizer, on the 7B-shaped VLM below
    spec = dataclasses.replace(debug.spec, image_token_id=int(config.image_token_id))
    policy = ConLAPolicy(LlavaForConditionalGeneration(config), spec, debug.tokenizer)
    policy.freeze_vision()  # stage 2's default (model.freeze_vision)
    return policy


def time_steps(text_layers: int, vision_layers: int, batch: int, steps: int) -> dict:
    policy = build(text_layers, vision_layers).train()
    trained = [p for p in policy.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(trained, lr=2e-5, fused=True)
    rng = np.random.default_rng(0)
    size = policy.image_size
    frames = rng.integers(0, 256, (batch, size, size, 3), dtype=np.uint8)
    inputs = policy.inputs(
        frames, ["put the spoon in the pot to the left of the stove"] * batch, torch.device("cpu")
    )
    targets = torch.from_numpy(rng.integers(0, policy.spec.vocab, (batch, policy.spec.num_tokens)))
    wall, cpu = [], []
    for i in range(steps + 1):
        w0, c0 = time.perf_counter(), time.process_time()
        logits = policy(**inputs, targets=targets)
        loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), targets.reshape(-1))
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trained, 1.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
        if i:  # the first step is a warm-up
            wall.append(time.perf_counter() - w0)
            cpu.append(time.process_time() - c0)
    return {
        "text_layers": text_layers,
        "vision_layers": vision_layers,
        "sequence": int(inputs["input_ids"].shape[1]),
        "params": sum(p.numel() for p in policy.parameters()),
        "trained_params": sum(p.numel() for p in trained),
        "wall_s": statistics.median(wall),
        "cpu_s": statistics.median(cpu),
    }


def extrapolate(rows: list[dict], key: str) -> dict:
    t = {(r["text_layers"], r["vision_layers"]): r[key] for r in rows}
    per_text = t[(2, 1)] - t[(1, 1)]
    per_vision = t[(1, 2)] - t[(1, 1)]
    fixed = t[(1, 1)] - per_text - per_vision
    return {
        "fixed": fixed,
        "per_text_layer": per_text,
        "per_vision_layer": per_vision,
        "full_step": fixed + LM_LAYERS * per_text + VISION_LAYERS * per_vision,
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", help="write the result as JSON here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    rows = []
    for text_layers, vision_layers in SHAPES:
        rows.append(time_steps(text_layers, vision_layers, args.batch, args.steps))
        r = rows[-1]
        print(
            f"{text_layers} text + {vision_layers} vision layers ({r['params'] / 1e6:.0f} M params, "
            f"{r['trained_params'] / 1e6:.0f} M trained, {r['sequence']} tokens): "
            f"{r['wall_s']:.2f} s wall, {r['cpu_s']:.2f} s CPU a step of batch {args.batch}",
            flush=True,
        )
    result = {"batch": args.batch, "threads": args.threads, "rows": rows}
    for key in ("wall_s", "cpu_s"):
        e = result[key] = extrapolate(rows, key)
        print(
            f"{key}: fixed {e['fixed']:.2f}, per text layer {e['per_text_layer']:.2f}, per vision layer "
            f"{e['per_vision_layer']:.2f}; the full 7B step {e['full_step']:.1f} s "
            f"({e['full_step'] / args.batch:.1f} s a sample, {args.batch / e['full_step']:.4f} samples/s)"
        )
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
