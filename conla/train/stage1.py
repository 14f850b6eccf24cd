"""``conla stage1``: the contrastive latent action model, trained with Ray Train + DeepSpeed ZeRO.

The driver checks the config and the data, finds (or creates) the MLflow run by its stable name,
and fits a ``TorchTrainer`` whose run name is the same, so running the same job again resumes from
its last checkpoint at the same step, in the same MLflow run. Each worker builds the pure-PyTorch
model, wraps it in a DeepSpeed engine, and trains on its shard of the prepared pairs; rank 0 logs.
At the end the driver writes ``export/`` (config + fp32 weights) that loads without DeepSpeed or Ray.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from conla import storage
from conla.config import ConfigError, build
from conla.job import Job, JobContext, run_job
from conla.tracking import Run
from conla.train.config import Stage1Config
from conla.train.driver import finish_stage, fit_stage
from conla.train.lam_init import check_part_shapes, check_parts, in_parts, start_from
from conla.train.loop import MicroStep, StageStep


@dataclasses.dataclass
class Stage1Result:
    output_dir: Path | str  # the object-store URI of output.dir when it is one
    export_dir: Path | str
    checkpoint: str
    step: int
    metrics: dict[str, float]
    run: str
    warning: str | None = None  # a collapsed codebook at the last step (see codebook_warning)
    model: str | None = None  # the logged MLflow model, when there is one

    def describe(self) -> str:
        m = self.metrics
        shown = ", ".join(
            f"{k} {m[k]:.4g}"
            for k in (
                "loss/mse",
                "loss/total",
                "codebook/usage",
                "codebook/perplexity",
                "codebook/live_codes",
            )
            if k in m
        )
        lines = [
            f"stage 1 trained to step {self.step} -> {self.output_dir}",
            f"  {shown}",
            f"  checkpoint {self.checkpoint}",
            f"  export {self.export_dir} (loads with conla.models.io.load_lam)",
            *([f"  {self.model}"] if self.model else []),
            f"  {self.run}",
        ]
        if self.warning:
            lines.append(f"WARNING: {self.warning}")
        return "\n".join(lines)


# ----------------------------------------------------------------------------- worker side

DEAD_CODE_EVERY = 10  # steps between dead-code checks


def _dead_code_step(model, z_e=None, batch: int = 0) -> int:
    """Replace dead codes (identically on every rank, through the injected broadcast), and write the
    new codes into DeepSpeed's fp32 master copy too, which would otherwise overwrite them at the
    next optimizer step. ``z_e``: batch vectors to draw from (``ema``); without it, LAPA's rule
    (copies of used codes, against the ``batch`` pairs of one forward over all ranks)."""
    from deepspeed.utils import safe_set_full_fp32_param

    if z_e is None:
        replaced = model.quantizer.replace_unused_codes(batch)
    else:
        replaced = model.replace_dead_codes(z_e.detach())
    if replaced:
        codebook = model.quantizer.codebook
        safe_set_full_fp32_param(codebook, codebook.data.clone().float())
    return replaced


def train_loop(config: dict[str, Any]) -> None:
    """Runs on every Ray Train worker."""
    from conla.train.loop import WorkerLoop, ray_train_worker

    step = Stage1Step(
        build(Stage1Config, config["cfg"]), config.get("init_state"), config.get("uncertain_id")
    )
    WorkerLoop(step, ray_train_worker(config)).run()


class Stage1Step(StageStep):
    """Stage 1 in the worker loop: the LAM and its losses, the first-batch codebook initialisation, the
    dead-code replacement (every few steps, or LAPA's schedule), the codebook-collapse warning and the reconstruction grids.

    ``init_state``: a stage-1 export to start from (``init.from``: its folder or weights file);
    ``uncertain_id``: the class of unlabeled instructions, for the supervised contrastive loss."""

    label = "stage 1"

    def __init__(self, cfg: Stage1Config, init_state: str | None = None, uncertain_id: int | None = None):
        self.cfg, self.init_state = cfg, init_state
        self.sampler, self.classes_per_batch = cfg.data.sampler, cfg.data.classes_per_batch
        self.seeds = cfg.seeds()
        self.sampler_seed = self.seeds["sampler"]
        self.images_every = cfg.log.images_every
        self.weights = self._loss_weights(uncertain_id)
        self.replaced = 0
        self.last: tuple[Any, Any, Any] | None = None  # the last micro-step's frames and output

    def _loss_weights(self, uncertain_id: int | None):
        from conla.models.losses import LossWeights

        loss = self.cfg.loss
        action, visual = loss.weights()
        return LossWeights(
            action=action,
            visual=visual,
            temperature=loss.temperature,
            warmup_steps=loss.warmup_steps,
            uncertain_id=uncertain_id,
            uncertain_as_class=loss.uncertain_as_class,
            change_weight=loss.change_weight,
            center=loss.center,
        )

    def build_model(self, ds_config, worker):
        import torch

        from conla.models.lam import LatentActionModel
        from conla.train.distributed import gather_fn, quantizer_collectives

        cfg = self.cfg
        torch.manual_seed(self.seeds["model"])
        model = LatentActionModel(cfg.model)
        model.set_collectives(*quantizer_collectives(worker.world))
        start_from(model, self.init_state, cfg.init)
        self.rank = worker.rank
        self.global_batch = cfg.micro_batch() * worker.world  # the pairs of one forward over all ranks
        # The contrastive losses over the global batch: every rank gathers every rank's embeddings.
        self.gather = gather_fn(worker.world) if cfg.loss.global_batch else None
        self.needs_visual = self.weights.visual > 0 and model.cfg.disentangle
        # LAPA starts from its random codebook and relies on its replacement schedule alone.
        self.lapa_codes = model.cfg.code_replacement == "lapa"
        return model

    def start(self, engine, state):
        import torch

        # An export's codebook is used as it is; without one (or with init.parts leaving the quantizer
        # out) the codes start on the first batch's encoder outputs.
        codebook_loaded = self.init_state is not None and (
            self.cfg.init.parts is None or in_parts("quantizer.codebook", self.cfg.init.parts)
        )
        self.codebook_ready = bool(state) or codebook_loaded or self.lapa_codes
        self.quantizer = engine.module.quantizer
        self.warned: set[str] = set()  # the warnings whose condition held at the last logging step
        self.module = engine.module
        self.dtype = torch.bfloat16 if engine.bfloat16_enabled() else torch.float32

    def prepare(self, batch, device):
        from conla.data.frames import pair_tensors

        return pair_tensors(batch, device)

    def forward(self, engine, inputs, step, micro_step):
        from conla.models.losses import stage1_losses

        cfg = self.cfg
        o_t, o_tk, labels = inputs
        o_t, o_tk = o_t.to(self.dtype), o_tk.to(self.dtype)
        # The visual positive is only encoded once the contrastive terms are on (after warm-up).
        visual_on = self.needs_visual and step >= cfg.loss.warmup_steps
        second = None
        if visual_on and cfg.loss.visual_positive == "second_view":
            second = jitter_pair(o_t, o_tk, jitter_generator(cfg.data.seed, step, self.rank, micro_step))
        out = engine(
            o_t, o_tk, reverse=visual_on and cfg.loss.visual_positive == "reverse", second_view=second
        )
        if not self.codebook_ready:
            # Data-dependent codebook initialisation: every code starts on an encoder output of
            # the first batch (random codes far from the data collapse onto one code).
            engine.module.quantizer.usage_ema.zero_()
            _dead_code_step(engine.module, out.quant.z_e)
            out = engine(o_t, o_tk, reverse=False, second_view=None)
            self.codebook_ready = True
        losses = stage1_losses(out, labels, step, self.weights, self.gather)
        self.last = (o_t, o_tk, out)
        return MicroStep(losses["total"], losses, {f"loss/{k}": v for k, v in losses.items()})

    def after_step(self, engine, step):
        from conla.models.quantizer import lapa_replacement_due

        self.replaced = 0
        if self.lapa_codes:
            if lapa_replacement_due(step):
                self.replaced = _dead_code_step(engine.module, batch=self.global_batch)
        elif self._revives(step) and step % DEAD_CODE_EVERY == 0:
            self.replaced = _dead_code_step(engine.module, self.last[2].quant.z_e)

    def _revives(self, step: int) -> bool:
        """Whether dead codes are re-drawn after optimizer step ``step`` (``ema`` replacement)."""
        return self.cfg.loss.dead_codes == "always" or step < self.cfg.loss.warmup_steps

    def metrics(self, logged, timing):
        quant = self.last[2].quant
        live = live_codes(self.quantizer)
        metrics = {
            **logged,
            **latent_diagnostics(self.module, *self.last),
            "codebook/usage": float(quant.usage),
            "codebook/perplexity": float(quant.perplexity),
            "codebook/live_codes": live,
            **timing,
        }
        if self.replaced:
            metrics["codebook/replaced"] = self.replaced
        return metrics

    def line(self, step, m):
        text = (
            f"step {step}/{self.cfg.optim.steps}: mse {m['loss/mse']:.4f}, total {m['loss/total']:.4f}, "
            f"codebook usage {m['codebook/usage']:.2f} ({m['codebook/live_codes']} live codes), "
            f"{m['samples_per_s']:.1f} samples/s, {1000 * m['time/step_s']:.0f} ms a step "
            f"({100 * m['time/data_fraction']:.0f}% waiting for data)"
        )
        if "loss/mse_other_latent" in m:
            text += f", mse with another pair's latent {m['loss/mse_other_latent']:.4f}"
        # Each warning once when its condition starts, again only after it has cleared.
        for name, warning in (
            ("codebook", codebook_warning(m, self.cfg)),
            ("embedding", embedding_warning(m, self.cfg, step)),
        ):
            if warning is None:
                self.warned.discard(name)
            elif name not in self.warned:
                text += f"\nWARNING: step {step}: {warning}"
                self.warned.add(name)
        return text

    def log_images(self, log, step):
        from conla.data.frames import reconstruction_grid

        o_t, o_tk, out = self.last
        log.image(
            reconstruction_grid(o_t.float(), o_tk.float(), out.pred.float(), self.cfg.log.images),
            "reconstruction",
            step,
        )


def live_codes(quantizer) -> int:
    """Codes whose usage EMA is at least the dead-code threshold (the same on every rank)."""
    return int((quantizer.usage_ema >= quantizer.dead_code_threshold).sum())


def codebook_warning(metrics: dict[str, float], cfg: Stage1Config) -> str | None:
    """What to warn about when fewer than ``log.min_live_codes`` of the codebook is live, else None."""
    live, size = metrics.get("codebook/live_codes"), cfg.model.codebook_size
    if live is None or live >= cfg.log.min_live_codes * size:
        return None
    return (
        f"codebook collapse: {int(live)} of {size} codes live (usage EMA >= "
        f"{cfg.model.dead_code_threshold}), fewer than log.min_live_codes={cfg.log.min_live_codes}; "
        "latent labels from this model distinguish few actions"
    )


def latent_diagnostics(model, o_t, o_tk, out) -> dict[str, float]:
    """Two signs, on one micro-batch, that the latent carries nothing (docs/ablation.md, "Why the
    contrastive decoders ignore their latent"):

    - ``latent/z_a_cosine``: the mean cosine similarity between the flattened ``Z_a`` of two
      different pairs, as the supervised contrastive loss compares them. Near 1 every pair has the
      same action embedding and the action loss sits at its no-information value ``log(B - 1)``;
    - ``loss/mse_other_latent``: the reconstruction MSE with each pair decoded from the quantized
      tokens of the pair half a batch away (another class under the class-aware sampler). Equal to
      ``loss/mse``, the decoder does not read its latent.
    - ``latent/z_a_norm`` and ``latent/z_a_spread``: the mean norm of the flattened ``Z_a`` and of
      its distance from the batch's mean ``Z_a``. A spread far below the norm is a common part shared
      by every pair, which the cosine of the contrastive losses cannot tell apart.

    Empty for a batch of one pair."""
    import torch
    import torch.nn.functional as F

    from conla.models.losses import reconstruction_loss

    n = o_t.shape[0]
    if n < 2:
        return {}
    with torch.no_grad():
        z_a = out.z_a.detach().float().flatten(1)
        zn = F.normalize(z_a, dim=1)
        cos = zn @ zn.t()
        other = model.decode(o_t, out.quant.quantized.detach().roll(n // 2, 0), o_tk)
        return {
            "latent/z_a_cosine": float((cos.sum() - cos.diagonal().sum()) / (n * (n - 1))),
            "loss/mse_other_latent": float(reconstruction_loss(other, o_tk)),
            "latent/z_a_norm": float(z_a.norm(dim=1).mean()),
            "latent/z_a_spread": float((z_a - z_a.mean(0)).norm(dim=1).mean()),
        }


def embedding_warning(metrics: dict[str, float], cfg: Stage1Config, step: int) -> str | None:
    """What to warn about when, with the action loss on, the action embeddings of a batch have
    collapsed onto one direction (``latent/z_a_cosine`` at least ``log.max_z_a_cosine``), else None."""
    cosine = metrics.get("latent/z_a_cosine")
    on = cfg.model.disentangle and cfg.loss.weights()[0] > 0 and step >= cfg.loss.warmup_steps
    if not on or cosine is None or cosine < cfg.log.max_z_a_cosine:
        return None
    return (
        f"action embedding collapse: the pairs' Z_a have a mean cosine similarity of {cosine:.3f} "
        f"(log.max_z_a_cosine={cfg.log.max_z_a_cosine}), so the action loss cannot tell classes apart; "
        "where loss/mse_other_latent equals loss/mse the decoder ignores its latent too (docs/ablation.md)"
    )


def jitter_generator(seed: int, step: int, rank: int, micro_step: int = 0):
    """The CPU generator of one micro-batch's jitter, from (data seed, step, rank, micro-step): each
    rank and step gets its own draws, and a resumed run draws what an uninterrupted one would."""
    import numpy as np
    import torch

    state = np.random.SeedSequence([seed, step, rank, micro_step]).generate_state(1)[0]
    return torch.Generator().manual_seed(int(state))


def jitter_pair(o_t, o_tk, gen):
    """The second forward view of the ``action_visual_noinv`` ablation: per pair one draw of a gain
    in [0.8, 1.2], a bias in [-0.05, 0.05] and a horizontal shift (wrapping) of -2..2 pixels, applied
    to both frames alike, so the view changes appearance but not the motion between the frames (a
    separate draw per frame would add motion the encoder could read). Pairs differ in their draws."""
    import torch

    b, width = o_t.shape[0], o_t.shape[-1]
    gain = 0.8 + 0.4 * torch.rand(b, 1, 1, 1, generator=gen)
    bias = 0.1 * (torch.rand(b, 1, 1, 1, generator=gen) - 0.5)
    shift = torch.randint(-2, 3, (b, 1), generator=gen)
    # torch.roll per sample, as one gather: out[..., x] = frames[..., (x - shift) % width].
    source = ((torch.arange(width)[None, :] - shift) % width).to(o_t.device)

    def view(frames):
        rolled = frames.gather(3, source[:, None, None, :].expand_as(frames))
        return (rolled * gain.to(frames) + bias.to(frames)).clamp(0, 1)

    return view(o_t), view(o_tk)


# ----------------------------------------------------------------------------- driver side


def check_stage1(cfg: Stage1Config) -> dict[str, Any]:
    """Everything that can be checked before Ray starts."""
    from conla.data.tables import describe_pairs

    info = describe_pairs(cfg.data.dir)
    lam = cfg.model
    if info["size"] != lam.image_size:
        raise ConfigError(
            f"data.dir holds {info['size']} px pairs but the model takes {lam.image_size} px "
            f"(model.preset={cfg.model.preset}); prepare with pairs.size={lam.image_size} or set model.image_size={info['size']}"
        )
    check_parts(cfg)
    if cfg.init.from_:
        from conla.models.io import read_lam

        try:
            payload = read_lam(cfg.init.from_)
        except ValueError as err:
            raise ConfigError(f"init.from: {err}") from None
        if cfg.init.parts is not None:
            check_part_shapes(cfg, payload)
        else:
            differ = sorted(k for k, v in lam.to_dict().items() if payload["config"].get(k) != v)
            if differ:
                raise ConfigError(
                    f"init.from: the export's model differs from model.* in {', '.join(differ)}; use the same model settings"
                )
    world_rows = info["pairs"] // cfg.scaling.num_workers
    if world_rows < cfg.micro_batch():
        raise ConfigError(
            f"data.dir has {info['pairs']} pairs: fewer than one micro-batch ({cfg.micro_batch()}) per worker ({cfg.scaling.num_workers})"
        )
    return info


def worker_options(cfg: Stage1Config, info: dict[str, Any]) -> dict[str, Any]:
    """What each worker's :class:`Stage1Step` gets beside the config."""
    return {
        # The workers run in Ray's working folder: a relative init.from is resolved here.
        "init_state": str(Path(cfg.init.from_).resolve()) if cfg.init.from_ else None,
        # The class of unlabeled instructions, for the supervised contrastive loss.
        "uncertain_id": info["classes"].get("uncertain_id"),
    }


def stage1_body(ctx: JobContext) -> Stage1Result:
    """Train, then write ``export/`` from the last checkpoint. ``ctx.options["callbacks"]``: Ray Train
    ``UserCallback``s for the trainer (a sweep trial passes Tune's, so every checkpoint reaches Tune)."""
    from conla.data.tables import pairs_dataset
    from conla.models.io import LAM_KIND, save_export
    from conla.models.mlflow_models import LAM_MODEL
    from conla.train.checkpoint import consolidated_state_dict

    cfg, info, out, run = ctx.cfg, ctx.info, ctx.out, ctx.run
    seeds = cfg.seeds()
    run.log_params(
        {
            "data.pairs": info["pairs"],
            "data.num_classes": info["num_classes"],
            # The resolved seeds (model.seed and data.sampler_seed may be null: data.seed).
            "seed.data": seeds["data"],
            "seed.model": seeds["model"],
            "seed.sampler": seeds["sampler"],
        }
    )
    trained = fit_stage(
        ctx,
        train_loop,
        worker_options(cfg, info),
        pairs_dataset(cfg.data.dir),
        "stage 1",
        ctx.options.get("callbacks"),
    )
    export_dir = out / "export"
    save_export(
        export_dir,
        LAM_KIND,
        cfg.model,
        consolidated_state_dict(trained.checkpoint),
        {
            "step": trained.step,
            "checkpoint": trained.location,
            "data": cfg.data.dir,
            "classes": info["num_classes"],
        },
    )
    logged = finish_stage(ctx, trained, export_dir, [export_dir / "export.json"], LAM_MODEL)
    warning = codebook_warning(trained.metrics, cfg)
    if warning:
        run.set_tags({"warning": warning})
    remote = storage.is_remote(ctx.dest)  # then out is the staging folder, uploaded after the body
    return Stage1Result(
        ctx.dest if remote else out,
        storage.join(ctx.dest, "export") if remote else export_dir,
        trained.location,
        trained.step,
        trained.metrics,
        run.describe(),
        warning,
        logged.describe() if logged else None,
    )


STAGE1 = Job(
    name="stage1",
    config=Stage1Config,
    check=check_stage1,
    body=stage1_body,
    help="latent action model: Ray Train + DeepSpeed ZeRO",
    # Ray Train's checkpoints (ray/) are not replaced: running the job again resumes from them.
    outputs=("export", "result.json"),
    holds="a trained latent action model",
)


def run_stage1(
    cfg: Stage1Config, parent: Run | None = None, callbacks: list[Any] | None = None
) -> Stage1Result:
    """Train stage 1. ``parent``: the MLflow run this one is a child of (a pipeline or sweep run).
    ``callbacks``: Ray Train ``UserCallback``s for the trainer's ``RunConfig``."""
    return run_job(STAGE1, cfg, parent=parent, callbacks=callbacks)
