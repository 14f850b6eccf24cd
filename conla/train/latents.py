"""``conla label-latents``: the stage-1 encoder over a prepared dataset, as Ray Data batch inference.

An actor pool loads the stage-1 export once per actor and turns every pair ``(O_t, O_{t+k})`` into its
4 latent action token ids. The output, ``latents/*.parquet``, holds the clip id, frame index, the
current frame (bytes, as prepared), the instruction, the class and the token ids; it is what stage 2
trains on, and both ``ray.data.read_parquet`` and ``datasets.load_dataset("parquet")`` read it.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from conla import storage
from conla.config import ConfigError, UserError
from conla.data.tables import (
    LATENT_COLUMN,
    LATENT_KEPT_COLUMNS,
    LATENTS_DIR,
    LATENTS_SUMMARY_FILE,
    describe_pairs,
    latents_schema,
    pairs_path,
    parquet_files,
    read_parquet_blocks,
)
from conla.job import Job, JobContext, run_job
from conla.tracking import Run
from conla.train.config import LabelLatentsConfig


class LatentLabeler:
    """Ray Data actor: the stage-1 model, loaded once, applied to batches of prepared pairs."""

    def __init__(self, export: str, use_gpu: bool, fetched: dict[str, str] | None = None):
        import torch

        from conla.models.io import load_lam

        storage.node_copies(fetched)  # an export from an object store, on this actor's node too
        torch.set_num_threads(1)
        self.device = torch.device("cuda" if use_gpu else "cpu")
        self.model = load_lam(export).to(self.device)

    def __call__(self, batch: dict[str, np.ndarray]):
        import pyarrow as pa

        from conla.data.frames import decode_pairs, pair_tensors

        o_t, o_tk, _ = pair_tensors(decode_pairs(batch), self.device)
        tokens = self.model.latent_actions(o_t, o_tk).cpu().tolist()
        # Typed as Arrow infers them, as `latents_schema` documents.
        columns = {k: pa.array(list(batch[k])) for k in LATENT_KEPT_COLUMNS if k in batch}
        columns[LATENT_COLUMN] = pa.array(tokens, type=latents_schema().field(LATENT_COLUMN).type)
        return pa.table(columns)


def check_label_latents(cfg: LabelLatentsConfig) -> dict[str, Any]:
    from conla.models.io import ExportError, read_lam

    if not cfg.init.from_:
        raise ConfigError("init.from: give the stage-1 export folder (<stage1 output.dir>/export)")
    try:
        payload = read_lam(cfg.init.from_)
    except ExportError as err:
        raise ConfigError(f"init.from: {err}") from None
    if payload["config"].get("quantizer") == "none":
        raise ConfigError(
            f"init.from: {payload['file']} was trained with model.quantizer=none, a diagnostic whose decoder "
            "read the continuous latent, not the codes; label with an export trained with vq or nsvq"
        )
    info = describe_pairs(cfg.data.dir)
    size = payload["config"]["image_size"]
    if info["size"] != size:
        raise ConfigError(
            f"data.dir holds {info['size']} px pairs but the stage-1 model takes {size} px; prepare with pairs.size={size}"
        )
    return {**info, "lam": payload["config"], "codebook": codebook_state(payload)}


def codebook_state(payload: dict[str, Any]) -> dict[str, Any]:
    """How much of an export's codebook was live at the end of training: codes whose usage EMA (a
    buffer of the weights) is at least the model's dead-code threshold."""
    config, weights = payload["config"], payload["state_dict"]
    size = int(config["codebook_size"])
    usage = weights.get("quantizer.usage_ema")
    if usage is None:
        return {"codebook_size": size}
    threshold = float(config.get("dead_code_threshold", 0.03))
    return {"codebook_size": size, "live_codes": int((usage >= threshold).sum()), "usage_ema": usage.tolist()}


class SingleSequenceError(UserError):
    """Latent labeling gave every pair the same latent action: nothing for stage 2 to learn."""


def single_sequence(tokens: np.ndarray, cfg: LabelLatentsConfig, codebook: dict[str, Any]) -> str | None:
    """Why the labels must not go to stage 2 when more than one pair got one and the same sequence, else None."""
    if len(tokens) < 2 or (tokens != tokens[0]).any():
        return None
    live = codebook.get("live_codes")
    usage = (
        f"its codebook had {live} of {codebook['codebook_size']} codes live at the end of training"
        if live is not None
        else f"its codebook has {codebook['codebook_size']} codes"
    )
    return (
        f"label-latents: the stage-1 export {cfg.init.from_} gives all {len(tokens)} pairs of "
        f"{cfg.data.dir} the same latent action ({' '.join(str(int(t)) for t in tokens[0])}; {usage}): "
        "stage 2 would learn a constant. The stage-1 codebook collapsed; retrain stage 1 (its log "
        "warns when codes die) instead of labeling with this export"
    )


def label_latents_body(ctx: JobContext) -> dict[str, Any]:
    import pyarrow.parquet as pq
    import ray

    cfg, out, run = ctx.cfg, ctx.out, ctx.run
    target = storage.join(ctx.dest, LATENTS_DIR)  # written by Ray Data, in the object store or not
    inf = cfg.inference
    ds = read_parquet_blocks(str(pairs_path(cfg.data.dir)))
    ds = ds.map_batches(
        LatentLabeler,
        fn_constructor_kwargs={
            "export": str(Path(cfg.init.from_).resolve()),
            "use_gpu": inf.use_gpu,
            "fetched": ctx.fetched,
        },
        batch_size=inf.batch_size,
        batch_format="numpy",
        compute=ray.data.ActorPoolStrategy(size=inf.workers),
        num_cpus=inf.cpus_per_worker,
        num_gpus=1 if inf.use_gpu else 0,
    )
    fs = storage.filesystem(target)
    ds.write_parquet(storage.resolve(target)[1] if fs else target, filesystem=fs)
    tokens = np.concatenate(
        [
            np.stack(t.column(LATENT_COLUMN).to_pylist())
            for t in (pq.read_table(f, columns=[LATENT_COLUMN]) for f in parquet_files(target))
        ]
    )
    summary = token_summary(tokens, ctx.info["lam"]["codebook_size"])
    summary.update(
        {
            "pairs": int(len(tokens)),
            "seconds": time.perf_counter() - ctx.started,
            "data": cfg.data.dir,
            "export": cfg.init.from_,
        }
    )
    problem = single_sequence(tokens, cfg, ctx.info["codebook"])
    if problem:
        storage.delete(target)  # not handed on to stage 2
        raise SingleSequenceError(problem)
    (out / LATENTS_SUMMARY_FILE).write_text(json.dumps(summary, indent=2))
    histogram = plot_tokens(summary, out / "latent_histogram.png")
    run.log_metrics({k: summary[k] for k in ("pairs", "distinct_sequences", "code_entropy_bits", "seconds")})
    run.log_artifact(out / LATENTS_SUMMARY_FILE)
    run.log_artifact(histogram)
    return {"output_dir": ctx.dest, **summary, "run": run.describe()}


def token_summary(tokens: np.ndarray, codebook_size: int) -> dict[str, Any]:
    """Per-position code histogram, distinct 4-token sequences, and the code entropy in bits."""
    per_position = [
        np.bincount(tokens[:, p], minlength=codebook_size).tolist() for p in range(tokens.shape[1])
    ]
    counts = np.bincount(tokens.reshape(-1), minlength=codebook_size).astype(float)
    probs = counts / max(counts.sum(), 1.0)
    entropy = float(-(probs[probs > 0] * np.log2(probs[probs > 0])).sum())
    sequences = Counter(tuple(row) for row in tokens.tolist())
    return {
        "per_position": per_position,
        "distinct_sequences": len(sequences),
        "top_sequences": [[list(s), n] for s, n in sequences.most_common(10)],
        "code_entropy_bits": entropy,
        "max_entropy_bits": math.log2(codebook_size),
    }


def describe(result: dict[str, Any]) -> str:
    rows = [
        "position " + str(p) + ": " + " ".join(f"{n:>5}" for n in counts)
        for p, counts in enumerate(result["per_position"])
    ]
    return "\n".join(
        [
            f"labeled {result['pairs']} pairs with latent actions -> {result['output_dir']}/latents",
            "  code counts per token position (codes 0..K-1):",
            *("    " + r for r in rows),
            f"  distinct 4-token sequences {result['distinct_sequences']}, code entropy {result['code_entropy_bits']:.2f} of {result['max_entropy_bits']:.2f} bits",
            f"  {result['run']}",
        ]
    )


LABEL_LATENTS = Job(
    name="label-latents",
    config=LabelLatentsConfig,
    check=check_label_latents,
    body=label_latents_body,
    help="stage-1 encoder over a dataset -> latent action tokens",
    outputs=("latents", "summary.json", "latent_histogram.png"),
    holds="latents",
    describe=describe,
)


def label_latents(cfg: LabelLatentsConfig, parent: Run | None = None) -> dict[str, Any]:
    """Label every prepared pair with its latent action tokens (see the module docstring)."""
    return run_job(LABEL_LATENTS, cfg, parent=parent)


def plot_tokens(summary: dict[str, Any], path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = np.array(summary["per_position"])
    fig, ax = plt.subplots(figsize=(6, 3))
    width = 0.8 / counts.shape[0]
    for p in range(counts.shape[0]):
        ax.bar(np.arange(counts.shape[1]) + p * width, counts[p], width=width, label=f"token {p}")
    ax.set_xlabel("code")
    ax.set_ylabel("pairs")
    ax.set_title(f"latent action codes ({summary['distinct_sequences']} distinct sequences)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
