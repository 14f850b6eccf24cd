"""Per-GPU memory of the stage-2/3 policy under DeepSpeed ZeRO, planned without a GPU or weights.

    conla plan-memory -c configs/stage2_7b.yaml
    conla plan-memory -c configs/stage3_7b.yaml

``load_plan_config`` reads either stage's config; stage 3's plan counts the action head and its
fed-back action-token table where stage 2's counts the latent ones.

The policy is built on the meta device (shapes, no storage: seconds for the 7B), from the config's
checkpoint folder's ``config.json`` when that folder is on this machine, else from the preset's
shape. Its parameter counts go into DeepSpeed's own estimators (the functions that
``estimate_zero{2,3}_model_states_mem_needs_all_cold`` print a table of), for 1-64 GPUs and five
ZeRO setups. Those estimators count every parameter as trained; beside them is our estimate that
counts only the trainable ones (the frozen vision tower and the unused ``lm_head`` keep a 16-bit
copy and nothing else). Both are model states only: weights, gradients, optimizer states. Not
activations, communication buffers, the CUDA context or fragmentation (see docs/memory.md).

DeepSpeed's ``..._all_live(model)`` variants cannot be used here: they dedupe shared weights by
``data_ptr()``, which is 0 for every meta tensor, so they count one tensor instead of 7 B.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from conla.config import ConfigError, UserError, load_config, parse_overrides, read_yaml
from conla.job import Job
from conla.train.policy_config import Stage2Config, Stage3Config

GIB = 2**30  # DeepSpeed's estimators print bytes / 2**30 and call it "GB"
BUFFER_FACTOR = 1.5  # DeepSpeed's default additional_buffer_factor (CPU memory only)
PLAN_MD, PLAN_JSON = "memory_plan.md", "memory_plan.json"
SETUPS = {
    "zero2": "ZeRO-2",
    "zero2_offload": "ZeRO-2 + offload optimizer",
    "zero3": "ZeRO-3",
    "zero3_offload": "ZeRO-3 + offload optimizer",
    "zero3_offload_all": "ZeRO-3 + offload optimizer, params",
}
DEFAULT_GPUS = (1, 2, 4, 8, 16, 32, 64)


@dataclasses.dataclass(frozen=True)
class Estimate:
    """One ZeRO setup on ``gpus`` GPUs: model-state bytes per GPU and per node's CPU memory."""

    setup: str  # a key of SETUPS
    gpus: int
    nodes: int
    gpus_per_node: int
    gpu_bytes: int  # DeepSpeed's estimator: every parameter trained
    cpu_bytes: int  # DeepSpeed's estimator, per node
    trainable_gpu_bytes: int  # ours: only trainable parameters carry gradients and Adam states
    trainable_cpu_bytes: int  # ours, per node: the states offloaded to CPU (0 without offload)


@dataclasses.dataclass
class MemoryPlan:
    source: str  # where the shapes came from: a preset or a config.json
    stage: int
    parameters: dict[str, int]  # count_parameters(): vision_tower, projector, ..., total
    trainable_params: int
    frozen: dict[str, int]  # the parts that are not trained, by name
    largest_layer: str
    largest_layer_params: int
    gpus_per_node: int
    estimates: list[Estimate]
    configured: Estimate | None  # the config's own ZeRO stage, offload and num_workers
    notes: list[str]
    gpu_memory_gib: float = 80.0  # an H100 80 GB
    headroom_gib: float = 10.0  # left for activations, buffers and fragmentation

    @property
    def total_params(self) -> int:
        return self.parameters["total"]

    @property
    def gpus(self) -> list[int]:
        return sorted({e.gpus for e in self.estimates})

    def get(self, setup: str, gpus: int) -> Estimate:
        for e in self.estimates:
            if e.setup == setup and e.gpus == gpus:
                return e
        raise KeyError(f"no estimate for {setup} on {gpus} GPUs")

    def fits(self, gpu_bytes: int) -> bool:
        return gpu_bytes <= (self.gpu_memory_gib - self.headroom_gib) * GIB

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        for row in data["estimates"] + ([data["configured"]] if data["configured"] else []):
            row["fits"] = self.fits(row["gpu_bytes"])
        return data


# ----------------------------------------------------------------------------- the config


def load_plan_config(path: str | Path | None, overrides: Sequence[str] = ()) -> Stage2Config | Stage3Config:
    """The config ``conla plan-memory -c PATH key=value ...`` plans: a Stage3Config when the YAML
    file or the overrides have an ``actions`` section (``actions.bins=256`` counts), else a
    Stage2Config. ``actions`` is the one section stage 3 adds to stage 2 (every other key is shared),
    so it is what marks a stage-3 file: every stage-3 config under configs/ sets it, and a stage-2
    config given it would be refused as an unknown key anyway."""
    from conla.train.policy_config import Stage2Config, Stage3Config

    file_data = read_yaml(path) if path is not None else {}
    stage3 = "actions" in file_data or "actions" in parse_overrides(overrides)
    return load_config(Stage3Config if stage3 else Stage2Config, path, overrides)


# ----------------------------------------------------------------------------- the model, on meta


def _vlm_folder(cfg) -> tuple[str, Path | None, list[str]]:
    """The checkpoint folder whose config.json gives the shapes (``init.from`` wins over
    ``model.pretrained``, as in training), or None for the preset. A folder that is not on this
    machine falls back with a note, so a cluster config can be planned on a laptop."""
    notes: list[str] = []
    candidates = []
    if getattr(cfg.init, "from_", None):
        candidates.append(("init.from", Path(cfg.init.from_)))
    if cfg.model.pretrained:
        candidates.append(("model.pretrained", Path(cfg.model.pretrained)))
    for key, folder in candidates:
        if not folder.exists():
            notes.append(f"{key} {folder} is not on this machine")
        elif key == "init.from":
            if not (folder / "vlm" / "config.json").is_file():
                raise ConfigError(
                    f"init.from: {folder} is not a policy export (no vlm/config.json); "
                    "give the export/ folder of `conla stage2` or `conla stage3`"
                )
            return key, folder / "vlm", notes
        else:
            return key, folder, notes
    if notes:
        notes.append(
            f"planned from the shape of preset {cfg.model.preset!r} instead; run where the folder is "
            "to plan from its config.json"
        )
    return "model.preset", None, notes


def _meta_vlm(key: str, folder: Path):
    """LlavaForConditionalGeneration from a folder's config.json alone; call under the meta device."""
    from transformers import LlavaConfig, LlavaForConditionalGeneration

    config_file = folder / "config.json"
    if not config_file.is_file():
        raise ConfigError(
            f"{key}: {folder} has no config.json; give a local Hugging Face LLaVA checkpoint folder"
        )
    try:
        model_type = json.loads(config_file.read_text(encoding="utf-8")).get("model_type")
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError) as err:
        raise ConfigError(f"{key}: {config_file} is not a JSON object ({err})") from None
    if model_type != "llava":
        raise ConfigError(
            f"{key}: {config_file} has model_type {model_type!r}; the policy needs a LLaVA checkpoint (model_type 'llava')"
        )
    return LlavaForConditionalGeneration(LlavaConfig.from_pretrained(str(folder), local_files_only=True))


def meta_policy(cfg: Stage2Config | Stage3Config):
    """The policy ``conla stage2``/``stage3`` trains for ``cfg``, on the meta device (no weights
    read), frozen as training freezes it. Returns (policy, source, notes)."""
    import numpy as np
    import torch

    from conla.models.actions import ACTION_DIMS, ActionBins
    from conla.models.policy import ConLAPolicy, PolicySpec

    key, folder, notes = _vlm_folder(cfg)
    decoding = cfg.policy.decoding  # autoregressive decoding adds the fed-back token embeddings
    with torch.device("meta"):
        if folder is None:
            policy = ConLAPolicy.build(cfg.model.preset, image_size=cfg.model.image_size, decoding=decoding)
            source = f"preset {cfg.model.preset}"
        else:
            # Shapes only: no tokenizer is needed to count parameters.
            policy = ConLAPolicy(_meta_vlm(key, folder), PolicySpec(decoding=decoding), tokenizer=None)
            source = f"{folder / 'config.json'} ({key})"
            if cfg.model.image_size:
                notes.append("model.image_size is ignored: a checkpoint's vision tower keeps its own size")
        if getattr(cfg, "STAGE", 2) == 3:
            policy.set_action_head(ActionBins(np.zeros((ACTION_DIMS - 1, cfg.actions.bins + 1))))
    if cfg.model.freeze_vision:
        policy.freeze_vision()
    return policy, source, notes


def largest_layer(module) -> tuple[str, int]:
    """The module with the most parameters of its own (not its children's), as DeepSpeed's
    ``estimate_zero3_model_states_mem_needs_all_live`` finds it: ZeRO-3 gathers it whole."""
    name, most = "", 0
    for sub_name, sub in module.named_modules():
        n = sum(p.numel() for p in sub.parameters(recurse=False))
        if n > most:
            name, most = sub_name, n
    return name, most


# ----------------------------------------------------------------------------- the estimates


def _deepspeed_estimators():
    """DeepSpeed's estimators that return numbers (``..._all_cold`` only prints them). Without a GPU,
    importing deepspeed logs "Setting accelerator to CPU" to stdout; a filter on its logger keeps
    that out of the plan (redirecting stdout would bind DeepSpeed's log handler to the redirect)."""
    ds_logger = logging.getLogger("DeepSpeed")

    def quiet(record: logging.LogRecord) -> bool:
        return record.levelno >= logging.ERROR

    ds_logger.addFilter(quiet)
    try:
        from deepspeed.runtime.zero.stage3 import estimate_zero3_model_states_mem_needs
        from deepspeed.runtime.zero.stage_1_and_2 import estimate_zero2_model_states_mem_needs
    finally:
        ds_logger.removeFilter(quiet)
    return estimate_zero2_model_states_mem_needs, estimate_zero3_model_states_mem_needs


def trainable_only_bytes(
    setup: str, total: int, trainable: int, largest: int, gpus: int, gpus_per_node: int
) -> tuple[int, int]:
    """(per GPU, per node CPU) bytes of mixed-precision Adam: a 16-bit copy of every parameter;
    a 16-bit gradient and 12 bytes of fp32 master weight, momentum and variance per trainable one.
    ZeRO-2 partitions gradients and states, ZeRO-3 everything plus one gathered layer (DeepSpeed's
    4 bytes per parameter of the largest layer). Offloading the optimizer moves its states and the
    gradient partitions it steps on to the CPU, as DeepSpeed's estimators assume."""
    world = gpus
    local = min(gpus, gpus_per_node)
    weights, grads, states, gathered = 2 * total, 2 * trainable, 12 * trainable, 4 * largest
    gpu, cpu = {
        "zero2": (weights + (grads + states) / world, 0),
        "zero2_offload": (weights, (grads + states) * local / world),
        "zero3": ((weights + grads + states) / world + gathered, 0),
        "zero3_offload": (weights / world + gathered, (grads + states) * local / world),
        "zero3_offload_all": (gathered, (weights + grads + states) * local / world),
    }[setup]
    return int(gpu), int(cpu)


def _check_gpus(gpus: int, gpus_per_node: int) -> None:
    if gpus < 1 or gpus_per_node < 1:
        raise UserError(f"GPU counts must be >= 1, got {gpus} GPUs and {gpus_per_node} per node")
    if gpus > gpus_per_node and gpus % gpus_per_node:
        raise UserError(
            f"{gpus} GPUs do not fill whole nodes of {gpus_per_node}; give a multiple of {gpus_per_node}"
        )


def estimate(setup: str, gpus: int, gpus_per_node: int, total: int, trainable: int, largest: int) -> Estimate:
    """One setup (a key of SETUPS) on ``gpus`` GPUs, ``gpus_per_node`` to a node."""
    zero2, zero3 = _deepspeed_estimators()
    _check_gpus(gpus, gpus_per_node)
    nodes, local = math.ceil(gpus / gpus_per_node), min(gpus, gpus_per_node)
    common = {"num_gpus_per_node": local, "num_nodes": nodes, "additional_buffer_factor": BUFFER_FACTOR}
    if setup.startswith("zero2"):
        cpu, gpu = zero2(total, cpu_offload=setup == "zero2_offload", **common)
    else:
        cpu, gpu, _ = zero3(
            total,
            largest,
            cpu_offload=setup != "zero3",
            cpu_offload_params=setup == "zero3_offload_all",
            zero_init=True,  # ZeRO-3 loading under HfDeepSpeedConfig partitions while it loads
            **common,
        )
    ours_gpu, ours_cpu = trainable_only_bytes(setup, total, trainable, largest, gpus, gpus_per_node)
    return Estimate(setup, gpus, nodes, local, int(gpu), int(cpu), ours_gpu, ours_cpu)


def _configured_setup(cfg) -> str | None:
    stage, offload = cfg.deepspeed.zero_stage, cfg.deepspeed.offload_optimizer
    if stage == 2:
        return "zero2_offload" if offload else "zero2"
    if stage == 3:
        return "zero3_offload" if offload else "zero3"
    return None


def plan_memory(
    cfg: Stage2Config | Stage3Config, gpus: Sequence[int] = DEFAULT_GPUS, gpus_per_node: int = 8
) -> MemoryPlan:
    """The memory plan of ``cfg``'s policy (a Stage2Config or Stage3Config) for each GPU count."""
    from conla.models.policy import count_parameters

    for g in gpus:
        _check_gpus(g, gpus_per_node)
    policy, source, notes = meta_policy(cfg)
    parameters = count_parameters(policy)
    trainable = sum(p.numel() for p in policy.parameters() if p.requires_grad)  # shared ones once
    frozen = {
        name: parameters[name]
        for name, part in (("vision_tower", policy.vision_tower), ("lm_head", policy.vlm.lm_head))
        if not any(p.requires_grad for p in part.parameters())
    }
    layer, largest = largest_layer(policy)
    total = parameters["total"]
    rows = [estimate(s, g, gpus_per_node, total, trainable, largest) for g in gpus for s in SETUPS]

    configured = None
    setup = _configured_setup(cfg)
    workers = cfg.scaling.num_workers
    if setup is None:
        notes.append(
            f"deepspeed.zero_stage={cfg.deepspeed.zero_stage}: DeepSpeed estimates ZeRO-2 and ZeRO-3 only"
        )
    elif workers > gpus_per_node and workers % gpus_per_node:
        notes.append(
            f"scaling.num_workers={workers} does not fill nodes of {gpus_per_node} GPUs: not estimated"
        )
    else:
        configured = estimate(setup, workers, gpus_per_node, total, trainable, largest)
    if not cfg.scaling.use_gpu:
        notes.append("scaling.use_gpu is false: this config trains on CPU; the figures are for GPUs")
    if cfg.deepspeed.precision == "fp32":
        notes.append(
            "deepspeed.precision=fp32: the estimates assume bf16 weights and gradients; fp32 needs more"
        )
    return MemoryPlan(
        source=source,
        stage=getattr(cfg, "STAGE", 2),
        parameters=parameters,
        trainable_params=trainable,
        frozen=frozen,
        largest_layer=layer,
        largest_layer_params=largest,
        gpus_per_node=gpus_per_node,
        estimates=rows,
        configured=configured,
        notes=notes,
    )


def run_plan_memory(cfg: Stage2Config | Stage3Config, out: str | Path | None = None) -> MemoryPlan:
    """``conla plan-memory``: the plan of ``cfg``, saved into ``out`` when given. Prints nothing."""
    plan = plan_memory(cfg)
    if out is not None:
        save_plan(plan, out)
    return plan


# ----------------------------------------------------------------------------- reports

_WHY_FROZEN = {
    "vision_tower": "frozen (model.freeze_vision)",
    "lm_head": "frozen (unused: the policy reads hidden states)",
}


def _gib(n: int) -> float:
    return n / GIB


def _parameter_rows(plan: MemoryPlan) -> list[tuple[str, int, str]]:
    rows = [(k, v, _WHY_FROZEN.get(k, "") if k in plan.frozen else "") for k, v in plan.parameters.items()]
    rows[-1] = ("total", plan.total_params, f"{plan.total_params / 1e9:.2f} B")
    rows.append(("trainable", plan.trainable_params, f"{plan.trainable_params / 1e9:.2f} B"))
    rows.append(
        ("largest layer", plan.largest_layer_params, f"{plan.largest_layer} (ZeRO-3 gathers it whole)")
    )
    return rows


def _tables(plan: MemoryPlan) -> list[tuple[str, str, bool]]:
    """(title, Estimate field, judged against the GPU limit)."""
    return [
        (
            "GPU memory per GPU, DeepSpeed's estimators (every parameter counted as trained)",
            "gpu_bytes",
            True,
        ),
        (
            "GPU memory per GPU, trainable only (16 B per trainable parameter, 2 B per frozen one)",
            "trainable_gpu_bytes",
            True,
        ),
        (
            f"CPU memory per node, DeepSpeed's estimators ({BUFFER_FACTOR}x buffer factor; ZeRO-3 with zero.Init)",
            "cpu_bytes",
            False,
        ),
        (
            "CPU memory per node, trainable only (the offloaded states; -: nothing offloaded)",
            "trainable_cpu_bytes",
            False,
        ),
    ]


def _cell(plan: MemoryPlan, n: int, judged: bool, mark: str) -> str:
    if n == 0:
        return "-"
    return f"{_gib(n):.1f}" + (mark if judged and not plan.fits(n) else "")


def _configured_line(plan: MemoryPlan) -> str | None:
    c = plan.configured
    if c is None:
        return None
    verdict = "fits" if plan.fits(c.gpu_bytes) else "does not fit"
    return (
        f"configured: {SETUPS[c.setup]} on {c.gpus} GPUs ({c.nodes} node{'s' if c.nodes > 1 else ''}): "
        f"{_gib(c.gpu_bytes):.1f} GiB per GPU (DeepSpeed), {_gib(c.trainable_gpu_bytes):.1f} GiB trainable only, "
        f"{_gib(c.cpu_bytes):.1f} GiB CPU per node: {verdict} an {plan.gpu_memory_gib:.0f} GB H100 "
        f"with {plan.headroom_gib:.0f} GiB headroom"
    )


def _header(plan: MemoryPlan) -> list[str]:
    return [
        f"Memory plan of the stage-{plan.stage} policy, from {plan.source}",
        f"Model states only (weights, gradients, Adam states), GiB = 2^30 bytes; {plan.gpus_per_node} GPUs per node.",
    ]


def _legend(plan: MemoryPlan, mark: str) -> str:
    limit = plan.gpu_memory_gib - plan.headroom_gib
    return (
        f"{mark} over {limit:.0f} GiB: does not fit an {plan.gpu_memory_gib:.0f} GB H100 with "
        f"{plan.headroom_gib:.0f} GiB left for activations, buffers and fragmentation"
    )


def format_plan(plan: MemoryPlan) -> str:
    """A fixed-width report: the parameter breakdown, then setups x GPU counts in GiB."""
    lines = [*_header(plan), "", "parameters"]
    rows = _parameter_rows(plan)
    left = max(15, *(len(name) + 1 for name, _, _ in rows))
    for name, n, note in rows:
        lines.append(f"  {name:<{left}}{n:>15,}   {note}".rstrip())
    width = max(len(label) for label in SETUPS.values()) + 2
    for title, field, judged in _tables(plan):
        lines += ["", title, "GPUs".ljust(width) + "".join(f"{g:>8}" for g in plan.gpus)]
        for setup, label in SETUPS.items():
            cells = [_cell(plan, getattr(plan.get(setup, g), field), judged, "*") for g in plan.gpus]
            lines.append(label.ljust(width) + "".join(f"{c:>8}" for c in cells))
    lines += ["", _legend(plan, "*")]
    if configured := _configured_line(plan):
        lines.append(configured)
    lines += [f"note: {n}" for n in plan.notes]
    return "\n".join(lines) + "\n"


def plan_markdown(plan: MemoryPlan) -> str:
    """The same report as Markdown tables."""
    title, subtitle = _header(plan)
    lines = [f"# {title}", "", subtitle, "", "| part | parameters | |", "|---|---:|---|"]
    lines += [f"| {name} | {n:,} | {note} |" for name, n, note in _parameter_rows(plan)]
    for heading, field, judged in _tables(plan):
        lines += [
            "",
            f"## {heading}",
            "",
            "| setup | " + " | ".join(f"{g} GPU{'s' if g > 1 else ''}" for g in plan.gpus) + " |",
        ]
        lines.append("|---|" + "---:|" * len(plan.gpus))
        for setup, label in SETUPS.items():
            cells = [_cell(plan, getattr(plan.get(setup, g), field), judged, "\\*") for g in plan.gpus]
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += ["", _legend(plan, "\\*") + "."]
    if configured := _configured_line(plan):
        lines += ["", configured[:1].upper() + configured[1:] + "."]
    if plan.notes:
        lines += ["", *[f"- {n}" for n in plan.notes]]
    return "\n".join(lines) + "\n"


def save_plan(plan: MemoryPlan, folder: str | Path) -> tuple[Path, Path]:
    """Write ``memory_plan.md`` and ``memory_plan.json`` (bytes, exact) into ``folder``."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UserError(
            f"cannot write the memory plan into {folder}: {err.strerror}; choose another folder"
        ) from None
    md, js = folder / PLAN_MD, folder / PLAN_JSON
    md.write_text(plan_markdown(plan), encoding="utf-8")
    js.write_text(json.dumps(plan.to_dict(), indent=2) + "\n", encoding="utf-8")
    return md, js


PLAN_MEMORY = Job(
    name="plan-memory",
    config=Stage2Config,  # or Stage3Config, its subclass: load_plan_config reads either
    load=load_plan_config,
    body=lambda ctx: run_plan_memory(ctx.cfg),
    help="per-GPU memory of the policy under ZeRO-2/3 for 1-64 GPUs (no GPU or weights needed)",
    uses_output=False,
    tracked=False,
    ray=False,
    fetches_pretrained=False,
    describe=lambda plan: format_plan(plan).rstrip("\n"),
)

__all__ = [
    "PLAN_MEMORY",
    "DEFAULT_GPUS",
    "Estimate",
    "MemoryPlan",
    "SETUPS",
    "estimate",
    "format_plan",
    "largest_layer",
    "load_plan_config",
    "meta_policy",
    "plan_markdown",
    "plan_memory",
    "run_plan_memory",
    "save_plan",
    "trainable_only_bytes",
]
