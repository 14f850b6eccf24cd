"""``conla stage2`` and ``conla stage3``: the vision-language policy, trained with Ray Train + DeepSpeed.

Stage 2 (latent action pretraining) reads a ``conla label-latents`` output and trains the policy to
predict the 4 latent tokens of each frame and instruction. Stage 3 (action finetuning) reads a
``conla prepare`` output with robot actions (Bridge), fits per-dimension bin edges on the training
clips' actions, replaces the latent head with an action head, and trains on the binned actions; it
starts from a stage-2 export (``init.from``) or from nothing (the paper's SCRATCH baseline).

Both share one worker loop: cross-entropy over the K head tokens (``policy.decoding=autoregressive``,
the default: teacher-forced, the ground-truth tokens fed back in one pass; ``parallel``: the K query
slots in one pass), the vision tower frozen, the
language model trained, ZeRO-3 by default, checkpoints through ``ray.train.report`` (rerunning the
same job resumes it in the same MLflow run). At the end the driver consolidates the weights into
``export/`` (loads with ``ConLAPolicy.from_pretrained``, no DeepSpeed or Ray) and evaluates it on the
held-out clips: token accuracy, and for stage 3 the L1 error of the decoded actions.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from conla import storage
from conla.config import ConfigError, build
from conla.data.tables import LATENTS_SUMMARY_FILE, read_column
from conla.job import Job, JobContext, run_job
from conla.tracking import Run
from conla.train.driver import finish_stage, fit_stage
from conla.train.loop import MicroStep, StageStep
from conla.train.policy_config import Stage2Config, Stage3Config
from conla.train.policy_data import load_rows, policy_dataset, split_clips, table_path


@dataclasses.dataclass
class PolicyResult:
    stage: int
    output_dir: Path | str  # the object-store URI of output.dir when it is one
    export_dir: Path | str
    checkpoint: str
    step: int
    metrics: dict[str, float]
    evaluation: dict[str, Any]
    run: str
    decoding: str = "autoregressive"
    model: str | None = None  # the logged MLflow model, when there is one

    def describe(self) -> str:
        m = self.metrics
        lines = [
            f"stage {self.stage} trained to step {self.step} ({self.decoding} decoding) -> {self.output_dir}",
            f"  last step: cross-entropy {m.get('loss/ce', float('nan')):.4g}, token accuracy {m.get('token_accuracy', float('nan')):.3f}",
        ]
        for split, ev in self.evaluation.items():
            if not isinstance(ev, dict):
                continue
            text = f"  {split} ({ev['rows']} rows): token accuracy {ev['token_accuracy']:.3f}"
            if "l1" in ev:
                text += f", action L1 {ev['l1']:.4f} (predicting the median: {ev['l1_median']:.4f}, bin round trip: {ev['l1_floor']:.4f}), gripper accuracy {ev['gripper_accuracy']:.3f}"
            lines.append(text)
        lines += [
            f"  checkpoint {self.checkpoint}",
            f"  export {self.export_dir} (loads with conla.models.policy.ConLAPolicy.from_pretrained)",
            *([f"  {self.model}"] if self.model else []),
            f"  {self.run}",
        ]
        return "\n".join(lines)


# ----------------------------------------------------------------------------- the model


def make_policy(cfg: Stage2Config, init: str | None, bins_edges=None, vocab: int = 8, num_tokens: int = 4):
    """The policy a run starts from: an export (``init``), a local pretrained VLM, or a random preset;
    for stage 3 with the action head over the fitted bins; decoding as ``policy.decoding`` says (an
    export trained with the other decoding is switched: fresh fed-back embeddings, or none). Seeded,
    so every worker builds the same."""
    import torch

    from conla.models.actions import ActionBins
    from conla.models.policy import ConLAPolicy

    torch.manual_seed(cfg.model.seed)
    if init:
        policy = ConLAPolicy.from_pretrained(init)
        policy.train()
        policy.set_decoding(cfg.policy.decoding)
    else:
        policy = ConLAPolicy.build(
            cfg.model.preset,
            pretrained=cfg.model.pretrained,
            image_size=cfg.model.image_size,
            prompt=cfg.model.prompt,
            max_prompt_tokens=cfg.model.max_prompt_tokens,
            num_tokens=num_tokens,
            vocab=vocab,
            decoding=cfg.policy.decoding,
        )
    if cfg.STAGE == 3 and policy.spec.head != "action":
        policy.set_action_head(
            ActionBins(np.asarray(bins_edges), cfg.actions.method, cfg.actions.gripper_threshold)
        )
    if cfg.model.freeze_vision:
        policy.freeze_vision()
    return policy


# ----------------------------------------------------------------------------- worker side


def policy_loop(config: dict[str, Any]) -> None:
    """Runs on every Ray Train worker (stage 2 and stage 3)."""
    from conla.train.loop import WorkerLoop, ray_train_worker

    cfg = build(Stage3Config if config["stage"] == 3 else Stage2Config, config["cfg"])
    step = PolicyStep(cfg, config["init"], config["edges"], config["vocab"], config["num_tokens"])
    WorkerLoop(step, ray_train_worker(config)).run()


class PolicyStep(StageStep):
    """Stages 2 and 3 in the worker loop: cross-entropy of the policy's head over its K target tokens
    (latent codes, or binned actions: the data and ``make_policy`` say which) and token accuracy.
    ``init``, ``edges``, ``vocab``, ``num_tokens``: as ``make_policy`` takes them."""

    TIMING = ("lr", "samples_per_s", "time/data_fraction")  # of the loop's timing, what is logged

    def __init__(self, cfg: Stage2Config, init: str | None, edges, vocab: int, num_tokens: int):
        self.cfg, self.init, self.edges, self.vocab, self.num_tokens = cfg, init, edges, vocab, num_tokens
        self.label = f"stage {cfg.STAGE}"

    def build_model(self, ds_config, worker):
        cfg = self.cfg
        if ds_config["zero_optimization"]["stage"] == 3 and (cfg.model.pretrained or self.init):
            # ZeRO-3 partitions the pretrained weights while they load instead of holding a full copy
            # (zero.Init needs DeepSpeed's view of the process group that Ray Train set up).
            import deepspeed
            from transformers.integrations import HfDeepSpeedConfig

            deepspeed.init_distributed(dist_backend="nccl" if cfg.scaling.use_gpu else "gloo")
            self.hf_ds = HfDeepSpeedConfig(ds_config)  # must stay alive while the model loads
        self.rank = worker.rank
        return make_policy(cfg, self.init, self.edges, self.vocab, self.num_tokens)

    def start(self, engine, state):
        import torch

        self.module = engine.module
        # data.shift's offsets: their own stream on each rank, another one after a resume.
        step = int(state.get("step", 0)) if state else 0
        self.shift_gen = torch.Generator().manual_seed(
            self.cfg.data.seed * 1_000_003 + self.rank * 10_007 + step
        )

    def prepare(self, batch, device):
        import torch

        from conla.data.frames import random_shift

        inputs = self.module.inputs(batch["frame"], list(batch["instruction"]), device)
        if self.cfg.data.shift:  # the offsets drawn on the host, the crop done where the pixels are
            inputs["pixel_values"] = random_shift(inputs["pixel_values"], self.cfg.data.shift, self.shift_gen)
        return inputs, torch.from_numpy(np.ascontiguousarray(batch["target"])).to(device)

    def forward(self, engine, inputs, step, micro_step):
        import torch.nn.functional as F

        inputs, targets = inputs
        # Teacher forcing (autoregressive): the ground-truth tokens are fed back; parallel ignores them.
        logits = engine(**inputs, targets=targets)
        loss = F.cross_entropy(logits.float().reshape(-1, logits.shape[-1]), targets.reshape(-1))
        accuracy = (logits.detach().argmax(-1) == targets).float().mean()
        return MicroStep(loss, {"ce": loss}, {"loss/ce": loss, "token_accuracy": accuracy})

    def metrics(self, logged, timing):
        return {**logged, **{k: timing[k] for k in self.TIMING}}

    def line(self, step, m):
        return (
            f"stage {self.cfg.STAGE} step {step}/{self.cfg.optim.steps}: cross-entropy {m['loss/ce']:.4f}, "
            f"token accuracy {m['token_accuracy']:.3f}, {m['samples_per_s']:.1f} samples/s"
        )


# ----------------------------------------------------------------------------- driver side


def check_policy_stage(cfg: Stage2Config) -> dict[str, Any]:
    """Everything that can be checked before Ray starts: data, init, the split, the bins."""
    from conla.models.actions import ActionBins
    from conla.models.policy import PolicyLoadError, read_policy_spec

    path = table_path(cfg)
    clip_ids = [str(c) for c in read_column(path, "clip_id")]
    info: dict[str, Any] = {"path": path, "rows": len(clip_ids), "clips": len(set(clip_ids))}
    init = cfg.init.from_
    if init:
        try:
            spec = read_policy_spec(init)["spec"]
        except PolicyLoadError as err:
            raise ConfigError(f"init.from: {err}") from None
        if cfg.STAGE == 2 and spec["head"] != "latent":
            raise ConfigError(
                f"init.from: {init} is a stage-3 (action head) export; stage 2 continues a stage-2 export"
            )
    if not init and cfg.model.pretrained and not (Path(cfg.model.pretrained) / "config.json").is_file():
        raise ConfigError(
            f"model.pretrained: {cfg.model.pretrained!r} has no config.json; give a local Hugging Face LLaVA checkpoint folder"
        )
    val = split_clips(clip_ids, cfg.data.val_fraction, cfg.data.seed)
    train_rows = sum(c not in val for c in clip_ids)
    info.update({"val_clips": val, "train_rows": train_rows, "val_rows": len(clip_ids) - train_rows})
    if train_rows // cfg.scaling.num_workers < cfg.micro_batch():
        raise ConfigError(
            f"data.dir has {train_rows} training rows: fewer than one micro-batch ({cfg.micro_batch()}) per worker ({cfg.scaling.num_workers})"
        )
    if cfg.STAGE == 2:
        tokens = np.array(read_column(path, "latent"), dtype=np.int64)
        summary = storage.join(cfg.data.dir, LATENTS_SUMMARY_FILE)
        vocab = (
            len(json.loads(storage.read_text(summary))["per_position"][0])
            if storage.exists(summary)
            else int(tokens.max()) + 1
        )
        info.update({"vocab": vocab, "num_tokens": int(tokens.shape[1]), "edges": None})
        if init and (spec["vocab"], spec["num_tokens"]) != (vocab, tokens.shape[1]):
            raise ConfigError(
                f"init.from: its latent head predicts {spec['num_tokens']} tokens of {spec['vocab']} codes, the data has {tokens.shape[1]} of {vocab}"
            )
        return info
    actions = read_column(path, "action")
    have = [a is not None for a in actions]
    if not any(have):
        raise ConfigError(
            f"data.dir: {cfg.data.dir} has no robot actions (its 'action' column is empty); stage 3 finetunes on a dataset "
            "with actions, e.g. the Bridge raw layout prepared with `conla prepare` (dataset.format=bridge)"
        )
    if not all(have):
        raise ConfigError(
            f"data.dir: {sum(not h for h in have)} of {len(have)} rows have no action; prepare a dataset where every clip has actions"
        )
    train_actions = np.array(
        [a for a, c in zip(actions, clip_ids, strict=True) if c not in val], dtype=np.float64
    )
    bins = ActionBins.fit(train_actions, cfg.actions.bins, cfg.actions.method, cfg.actions.gripper_threshold)
    if init and spec["head"] == "action":
        bins = ActionBins.load(init)  # continuing a stage-3 export keeps its bins
    info.update({"vocab": bins.bins, "num_tokens": bins.dims, "edges": bins.edges.tolist(), "bins": bins})
    info["median_action"] = np.median(train_actions, axis=0)
    return info


def policy_body(ctx: JobContext) -> PolicyResult:
    """Train stage 2 or 3, write ``export/`` from the last checkpoint, evaluate it on the held-out clips."""
    from conla.train.checkpoint import consolidated_state_dict

    cfg, info, out, run = ctx.cfg, ctx.info, ctx.out, ctx.run
    stage = cfg.STAGE
    run.log_params(
        {
            "data.rows": info["rows"],
            "data.clips": info["clips"],
            "data.train_rows": info["train_rows"],
            "data.val_rows": info["val_rows"],
            "head.tokens": info["num_tokens"],
            "head.vocab": info["vocab"],
            "head.decoding": cfg.policy.decoding,
        }
    )
    init = str(Path(cfg.init.from_).resolve()) if cfg.init.from_ else None
    head = {"edges": info["edges"], "vocab": info["vocab"], "num_tokens": info["num_tokens"]}
    trained = fit_stage(
        ctx,
        policy_loop,
        {"stage": stage, "init": init, **head},
        policy_dataset(info["path"], stage, info["val_clips"], info["edges"]),
        f"stage {stage}",
    )
    policy = make_policy(cfg, init, info["edges"], info["vocab"], info["num_tokens"])
    policy.load_state_dict(consolidated_state_dict(trained.checkpoint))
    export_dir = out / "export"
    policy.save_pretrained(
        export_dir,
        {
            "stage": stage,
            "step": trained.step,
            "checkpoint": trained.location,
            "data": cfg.data.dir,
            "init": init,
        },
    )
    evaluation: dict[str, Any] = {}
    if cfg.eval.enabled:
        evaluation = evaluate_export(export_dir, info, cfg)
        (out / "eval.json").write_text(json.dumps(evaluation, indent=2))
        run.log_metrics(
            {
                f"eval/{split}/{k}": v
                for split, ev in evaluation.items()
                for k, v in ev.items()
                if isinstance(v, float)
            }
        )
        run.log_artifact(out / "eval.json")
        if stage == 3 and evaluation.get("val"):
            run.log_artifact(plot_actions(evaluation["val"], out / "val_actions.png"))
    artifacts = [export_dir / "policy.json"] + ([export_dir / "action_bins.json"] if stage == 3 else [])
    from conla.models.mlflow_models import POLICY_MODEL

    logged = finish_stage(ctx, trained, export_dir, artifacts, POLICY_MODEL)
    remote = storage.is_remote(ctx.dest)  # then out is the staging folder, uploaded after the body
    return PolicyResult(
        stage,
        ctx.dest if remote else out,
        storage.join(ctx.dest, "export") if remote else export_dir,
        trained.location,
        trained.step,
        trained.metrics,
        evaluation,
        run.describe(),
        policy.spec.decoding,
        logged.describe() if logged else None,
    )


def _policy_job(stage: int, config: type[Stage2Config], help_text: str) -> Job:
    return Job(
        name=f"stage{stage}",
        config=config,
        check=check_policy_stage,
        body=policy_body,
        help=help_text,
        # Ray Train's checkpoints (ray/) are not replaced: running the job again resumes from them.
        outputs=("export", "result.json", "eval.json", "val_actions.png"),
        holds="a trained policy",
    )


STAGE2 = _policy_job(2, Stage2Config, "latent action pretraining of the policy (Ray Train + ZeRO-3)")
STAGE3 = _policy_job(3, Stage3Config, "action finetuning of the policy on robot actions")


def run_stage2(cfg: Stage2Config, parent: Run | None = None) -> PolicyResult:
    return run_job(STAGE2, cfg, parent=parent)


def run_stage3(cfg: Stage3Config, parent: Run | None = None) -> PolicyResult:
    return run_job(STAGE3, cfg, parent=parent)


# ----------------------------------------------------------------------------- evaluation


def evaluate_export(export_dir: Path, info: dict[str, Any], cfg: Stage2Config) -> dict[str, Any]:
    """Token accuracy of the exported policy on the training rows and the held-out clips; for stage 3
    also the L1 error of its decoded actions, next to two references: predicting the training median
    for every frame, and the error the bins alone cause (encode then decode the true action)."""
    import torch

    from conla.models.policy import ConLAPolicy

    # On the driver: the GPU when it has one (a 7B policy on CPU takes hours), in bf16 there.
    on_gpu = torch.cuda.is_available()
    policy = ConLAPolicy.from_pretrained(
        export_dir, device="cuda" if on_gpu else "cpu", dtype=torch.bfloat16 if on_gpu else None
    )
    target = "latent" if cfg.STAGE == 2 else "action"
    splits = {"train": (None, info["val_clips"])}
    if info["val_clips"]:
        splits["val"] = (info["val_clips"], set())
    report: dict[str, Any] = {}
    for split, (clips, exclude) in splits.items():
        rows = load_rows(info["path"], clips, exclude, target, cfg.eval.max_rows)
        n = len(rows["instruction"])
        predicted = np.concatenate(
            [
                policy.predict_tokens(
                    rows["frame"][i : i + cfg.eval.batch_size],
                    rows["instruction"][i : i + cfg.eval.batch_size],
                )
                for i in range(0, n, cfg.eval.batch_size)
            ]
        )
        truth = rows["target"].astype(np.int64) if cfg.STAGE == 2 else policy.bins.encode(rows["target"])
        ev: dict[str, Any] = {
            "rows": n,
            "clips": len(set(rows["clip_id"])),
            "token_accuracy": float((predicted == truth).mean()),
            "per_token_accuracy": (predicted == truth).mean(axis=0).tolist(),
        }
        if cfg.STAGE == 3:
            actions = rows["target"].astype(np.float64)
            decoded = policy.bins.decode(predicted)
            floor = policy.bins.decode(truth)
            ev.update(
                {
                    "l1": float(np.abs(decoded[:, :-1] - actions[:, :-1]).mean()),
                    "l1_per_dim": np.abs(decoded[:, :-1] - actions[:, :-1]).mean(axis=0).tolist(),
                    "l1_median": float(np.abs(info["median_action"][None, :-1] - actions[:, :-1]).mean()),
                    "l1_floor": float(np.abs(floor[:, :-1] - actions[:, :-1]).mean()),
                    "gripper_accuracy": float((decoded[:, -1] == truth[:, -1]).mean()),
                    "predicted": decoded.tolist(),
                    "true": actions.tolist(),
                }
            )
        report[split] = ev
    return report


def plot_actions(ev: dict[str, Any], path: Path) -> Path:
    """Predicted against true action, one panel per dimension, on the held-out clips."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pred, true = np.asarray(ev["predicted"]), np.asarray(ev["true"])
    names = ["x", "y", "z", "roll", "pitch", "yaw", "gripper"]
    fig, axes = plt.subplots(1, pred.shape[1], figsize=(2.2 * pred.shape[1], 2.4))
    for d, ax in enumerate(axes):
        ax.scatter(true[:, d], pred[:, d], s=6, alpha=0.6)
        lo, hi = (
            float(min(true[:, d].min(), pred[:, d].min())),
            float(max(true[:, d].max(), pred[:, d].max())),
        )
        ax.plot([lo, hi], [lo, hi], color="grey", lw=0.8)
        ax.set_title(names[d] if d < len(names) else f"dim {d}", fontsize=8)
        ax.tick_params(labelsize=6)
    axes[0].set_ylabel("predicted")
    fig.suptitle(f"held-out actions: true (x) vs predicted (y), L1 {ev['l1']:.4f}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
