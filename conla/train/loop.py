"""The one worker loop of every training stage: stage 1, stages 2 and 3, and the GPU benchmark.

The loop owns what every stage does alike: the device and threads, the DeepSpeed engine around the
model the stage builds, the restore from the last checkpoint, the batches, gradient accumulation,
data/compute timing, the logging and checkpoint cadence, and the non-finite guard. What a stage does
its own way lives in its ``StageStep`` (``Stage1Step`` in stage1.py, ``PolicyStep`` in
policy_train.py): the model, a micro-step's forward and losses, what follows an optimizer step, what
is logged and printed.

Where the loop runs is injected as a ``Worker``: on a Ray Train worker (``ray_train_worker``) its
rank, dataset shard and checkpoint reports; in the GPU benchmark one process with batches from memory
and no checkpoints.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from conla.train.guards import check_finite


@dataclasses.dataclass
class MicroStep:
    """What one micro-step's forward gives the loop."""

    loss: Any  # the scalar tensor backward takes
    terms: dict[str, Any]  # checked for NaN/inf before backward; the guard's message names them
    logged: dict[str, Any]  # averaged over the accumulation; logged under these names


class StageStep:
    """A stage's part of the loop. ``cfg``: the stage config (``optim``, ``data``, ``scaling``,
    ``deepspeed``, ``log``, ``checkpoint`` sections and ``micro_batch()``)."""

    cfg: Any
    sampler = "random"  # how worker_batches draws micro-batches from the shard
    sampler_seed: int | None = None  # the seed of the batch order; None: cfg.data.seed
    classes_per_batch = 1
    images_every = 0  # steps between images (0: none)
    label = "training"  # the progress bar's name

    def build_model(self, ds_config: dict[str, Any], worker: Worker):
        """The pure-PyTorch model DeepSpeed wraps, the same on every rank."""
        raise NotImplementedError

    def start(self, engine, state: dict[str, Any]) -> None:
        """After the engine is built and restored; ``state``: the checkpoint's (empty when fresh)."""

    def prepare(self, batch: dict[str, Any], device) -> Any:
        """A numpy batch as the forward's inputs on ``device`` (timed as data)."""
        raise NotImplementedError

    def forward(self, engine, inputs: Any, step: int, micro_step: int) -> MicroStep:
        """``step``: the optimizer steps done before this one."""
        raise NotImplementedError

    def after_step(self, engine, step: int) -> None:
        """After optimizer step ``step`` (counted from 1), on every rank."""

    def metrics(self, logged: dict[str, float], timing: dict[str, float]) -> dict[str, float]:
        """What is logged at a logging step: the averaged ``logged`` terms and the loop's ``timing``."""
        raise NotImplementedError

    def line(self, step: int, metrics: dict[str, float]) -> str:
        """The progress line rank 0 prints at a logging step."""
        raise NotImplementedError

    def log_images(self, log, step: int) -> None:
        """Rank 0, every ``images_every`` steps."""


@dataclasses.dataclass
class Worker:
    """Where the loop runs: this process's rank among ``world``, its data (a Ray Data shard, or
    ``batches`` already drawn), and how it restores and saves checkpoints (``save=None``: never)."""

    rank: int = 0
    world: int = 1
    shard: Any = None
    batches: Iterator[dict[str, Any]] | None = None
    restore: Callable[[Any], dict[str, Any] | None] = lambda engine: None
    save: Callable[[Any, int, dict[str, float]], None] | None = None
    run_id: str | None = None
    tracking_uri: str | None = None
    # The driver's output is a terminal: rank 0 shows a progress bar (a worker's own stdout never is).
    interactive: bool = False
    # The non-finite guard; the GPU benchmark swaps it for a no-op to measure what its device sync costs.
    guard: Callable[[dict[str, Any], int], None] = check_finite


def ray_train_worker(config: dict[str, Any]) -> Worker:
    """This Ray Train worker: its rank, its shard of the ``train`` dataset, checkpoints reported to
    Ray Train (with the MLflow run id in state.json), and the driver's MLflow run."""
    import ray.train

    from conla import storage
    from conla.train.checkpoint import restore, save_and_report

    storage.node_copies(config.get("fetched"))  # init.from / model.pretrained from an object store
    ctx = ray.train.get_context()
    run_id = config["run_id"]
    return Worker(
        rank=ctx.get_world_rank(),
        world=ctx.get_world_size(),
        shard=ray.train.get_dataset_shard("train"),
        restore=restore,
        save=lambda engine, step, metrics: save_and_report(engine, step, metrics, {"run_id": run_id}),
        run_id=run_id,
        tracking_uri=config["tracking_uri"],
        interactive=bool(config.get("interactive", False)),
    )


def one_process(batches: Iterator[dict[str, Any]], use_gpu: bool, guard=check_finite) -> Worker:
    """A world of one outside Ray Train (the GPU benchmark): ``batches`` from memory, no checkpoints,
    no MLflow. Starts the one-rank process group that DeepSpeed expects Ray Train to have set up."""
    import socket

    import torch.distributed as dist

    if not dist.is_initialized():
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        # What a launcher sets (DeepSpeed reads LOCAL_RANK itself).
        for key, value in {
            "RANK": 0,
            "LOCAL_RANK": 0,
            "WORLD_SIZE": 1,
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": port,
        }.items():
            os.environ[key] = str(value)
        dist.init_process_group("nccl" if use_gpu else "gloo")
    return Worker(batches=batches, guard=guard)


def extensions_dir(prefix: str = sys.prefix) -> str:
    """Where DeepSpeed builds its just-in-time ops (on CPU, the shared-memory collective, built when
    a worker first starts): one folder per Python environment. torch's default is one folder per
    Python version, shared by every environment on the machine; since the op's build command names
    the environment's include paths, two checkouts training in turn rebuild it every time (1.5 to 3.5
    minutes of a 2-core machine each). ``TORCH_EXTENSIONS_DIR``, when set, wins."""
    digest = hashlib.sha256(prefix.encode()).hexdigest()[:12]
    return str(Path.home() / ".cache" / "torch_extensions" / f"env-{digest}")


def skip_identity_allreduce(engine, world: int) -> bool:
    """At world size 1 without ZeRO, turn off the engine's gradient all-reduce, and say whether it did.

    DeepSpeed runs it after every backward even for one rank: it flattens every gradient into one
    buffer, all-reduces it over the one-rank group, divides by 1 and copies it back, which changes no
    value and cost 17% of a paper-preset step on CPU (docs/performance.md). ZeRO (the bf16 path, or
    ZeRO at several ranks) reduces its partitions in the same call, so it is left on there."""
    if world != 1 or engine.zero_optimization_stage() != 0:
        return False
    engine.enable_backward_allreduce = False
    return True


def foreach_clipping(engine) -> bool:
    """Where DeepSpeed clips fp32 gradients itself (no ZeRO, fp16 or bf16 optimizer, no model
    parallelism, no experts), clip them with torch's foreach kernels instead, and say whether it did.

    DeepSpeed's ``clip_grad_norm_`` takes each gradient's norm in a Python loop, all-reduces the
    total over the data-parallel group (where, without ZeRO, every rank already holds the same
    averaged gradients) and scales each gradient in another loop: 3-5% of a debug-preset step on one
    CPU core (``benchmarks/bench_allreduce.py --clipping``, docs/performance.md). torch's takes the
    same norm (with the same ``1e-6`` guard and the same scale, at most 1) in a few fused calls. The norm is kept as the engine's global gradient
    norm, which this path otherwise never sets, so ``optim/grad_norm`` is logged here too."""
    from deepspeed.utils import groups

    if engine.gradient_clipping() <= 0 or engine.zero_optimization():
        return False
    if engine.fp16_enabled() or engine.bfloat16_enabled() or engine.mpu is not None:
        return False
    if getattr(groups, "_EXPERT_PARALLEL_GROUP", None):
        return False
    import torch

    params = list(engine.module.parameters())  # once: listing them walks every module each step

    def clip() -> None:
        engine._global_grad_norm = torch.nn.utils.clip_grad_norm_(
            [p for p in params if p.grad is not None], engine.gradient_clipping(), foreach=True
        )

    engine.clip_fp32_gradients = clip
    return True


def stale_build_lock(folder: str, older_than_s: float = 900) -> str | None:
    """A warning when DeepSpeed's CPU op build lock in ``folder`` is older than any build takes (a run
    killed while it built leaves it, and torch then waits on it forever without a word), else None."""
    lock = Path(folder) / "deepspeed_shm_comm" / "lock"
    try:
        age = time.time() - lock.stat().st_mtime
    except FileNotFoundError:
        return None
    if age < older_than_s:
        return None
    return (
        f"warning: {lock} is {age / 60:.0f} min old: an interrupted build of DeepSpeed's CPU op left it, and "
        "this worker will wait for it forever; remove the file if no build is running"
    )


class WorkerLoop:
    """The engine, restored, and the batches of one worker; ``run`` trains it on."""

    def __init__(self, stage: StageStep, worker: Worker):
        cfg = stage.cfg
        os.environ.setdefault("DS_ACCELERATOR", "cuda" if cfg.scaling.use_gpu else "cpu")
        os.environ.setdefault("TORCH_EXTENSIONS_DIR", extensions_dir())
        stale = stale_build_lock(os.environ["TORCH_EXTENSIONS_DIR"])
        if stale:
            print(stale, flush=True)
        import deepspeed
        import torch

        from conla.train.data import worker_batches
        from conla.train.ds_config import stage_deepspeed_config
        from conla.train.rank0 import Progress, RankZeroLogger

        self.stage, self.worker, self.cfg = stage, worker, cfg
        if not cfg.scaling.use_gpu:  # as many intra-op threads as the CPUs Ray gave this worker
            torch.set_num_threads(max(1, int(cfg.scaling.cpus_per_worker)))
        self.device = (
            torch.device("cuda", torch.cuda.current_device()) if cfg.scaling.use_gpu else torch.device("cpu")
        )
        ds_config = stage_deepspeed_config(cfg, worker.world)
        from conla.logs import DEEPSPEED_INIT_LINES, drop_lines

        with drop_lines(*DEEPSPEED_INIT_LINES):  # build_model may start DeepSpeed's process group
            model = stage.build_model(ds_config, worker)
            self.engine, *_ = deepspeed.initialize(
                model=model,
                model_parameters=[p for p in model.parameters() if p.requires_grad],
                config=ds_config,
            )
        skip_identity_allreduce(self.engine, worker.world)
        foreach_clipping(self.engine)
        state = worker.restore(self.engine) or {}
        self.step = int(state.get("step", 0))
        stage.start(self.engine, state)
        self.log = (
            RankZeroLogger(worker.tracking_uri, worker.run_id)
            if worker.rank == 0
            else RankZeroLogger(None, None)
        )
        self.progress = (
            Progress(
                stage.label,
                self.step,
                cfg.optim.steps,
                bar=worker.interactive,
                print_every=getattr(cfg.log, "print_every", 0),
            )
            if worker.rank == 0
            else None
        )
        self.micro = cfg.micro_batch()
        self.accumulation = cfg.optim.batch_size // (self.micro * worker.world)
        self.batches = worker.batches
        if self.batches is None:
            self.batches = worker_batches(
                worker.shard,
                self.micro,
                stage.sampler,
                stage.classes_per_batch,
                cfg.data.buffer_size,
                (cfg.data.seed if stage.sampler_seed is None else stage.sampler_seed)
                + 1000 * worker.rank
                + self.step,
            )
        self.last: dict[str, float] = {}  # the metrics of the last logging step
        self.data_s = self.compute_s = 0.0

    def run(self, until: int | None = None) -> None:
        """Train to optimizer step ``until`` (default and at most ``optim.steps``)."""
        end = self.cfg.optim.steps if until is None else min(until, self.cfg.optim.steps)
        while self.step < end:
            self._one_step()
        if self.progress is not None and self.step >= self.cfg.optim.steps:
            self.progress.close()

    def _one_step(self) -> None:
        from conla.train.rank0 import host_floats

        cfg, stage, engine, worker = self.cfg, self.stage, self.engine, self.worker
        step, steps = self.step, cfg.optim.steps
        sums: dict[str, Any] = {}  # device tensors, read on the host only when logged (no sync a step)
        for micro_step in range(self.accumulation):
            t_data = time.perf_counter()
            inputs = stage.prepare(next(self.batches), self.device)
            t_compute = time.perf_counter()
            self.data_s += t_compute - t_data
            out = stage.forward(engine, inputs, step, micro_step)
            worker.guard(out.terms, step + 1)
            engine.backward(out.loss)
            engine.step()
            for k, v in out.logged.items():
                sums[k] = sums.get(k, 0.0) + v.detach().float() / self.accumulation
            self.compute_s += time.perf_counter() - t_compute
        step = self.step = step + 1
        if self.progress is not None:
            self.progress.advance()
        self.log.count(self.micro * self.accumulation * worker.world)
        stage.after_step(engine, step)
        if step % cfg.log.every == 0 or step == steps:
            busy = self.data_s + self.compute_s
            timing = {
                "lr": engine.get_lr()[0],
                "samples_per_s": self.log.throughput(),
                "time/data_fraction": self.data_s / max(busy, 1e-9),
                "time/step_s": busy / (cfg.log.every * self.accumulation),
            }
            norm = engine.get_global_grad_norm()  # of this step's gradients, before clipping
            if norm is not None:
                timing["optim/grad_norm"] = float(norm)
            self.data_s = self.compute_s = 0.0
            self.last = stage.metrics(host_floats(sums), timing)
            self.log.metrics(self.last, step)
            if self.progress is not None:
                text = self.progress.line(step, stage.line(step, self.last))
                if text:
                    print(text, flush=True)
        if worker.rank == 0 and stage.images_every and (step % stage.images_every == 0 or step == steps):
            stage.log_images(self.log, step)
        if worker.save is not None and (step % cfg.checkpoint.every == 0 or step == steps):
            worker.save(engine, step, self.last or host_floats(sums))
