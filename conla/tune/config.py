"""The typed config of ``conla sweep``: a stage-1 job (``base`` file + ``stage1`` keys), the search
space over its dotted keys, and how Ray Tune runs the trials.

Each trial is the stage-1 job run with the trial's values as extra ``key=value`` overrides, so
``preset`` (a Table 3 variant) sweeps like any key, and ``data.fraction`` picks a deterministic
subset of the prepared pairs (see :mod:`conla.tune.fraction`). ``validate`` builds one trial config
per grid point (and per bound of a continuous range), so an unknown key or a bad value fails here,
before Ray starts, with a :class:`ConfigError` that names the key.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Literal

from conla.config import (
    ConfigError,
    OutputConfig,
    RayConfig,
    Section,
    TrackingConfig,
    build,
    deep_merge,
    flatten,
    read_yaml,
)
from conla.train.config import Stage1Config

DISTRIBUTIONS = ("grid", "choice", "uniform", "loguniform")
PRESET_KEY = "preset"  # a Stage1Config preset (lapa, action, action_visual_noinv, conla)
FRACTION_KEY = (
    "data.fraction"  # a hashed subset of data.dir, the same clips as `conla prepare dataset.fraction`
)
# Every trial gets these from the sweep (its own output folder, a child MLflow run, the sweep's cluster).
SWEEP_OWNED = ("output", "tracking", "ray")
MAX_CHECKED_POINTS = 4096  # beyond this many grid points, check each value alone instead of every combination


@dataclasses.dataclass
class AshaConfig(Section):
    """ASHA early stopping on ``metric``, with the reported stage-1 ``step`` as time."""

    grace_period: int | None = None  # steps before a trial can be stopped; None: 1/8 of optim.steps
    reduction_factor: float = 4.0  # keep the best 1/reduction_factor at each rung

    def validate(self) -> None:
        if self.grace_period is not None and self.grace_period < 1:
            raise ValueError(f"grace_period: must be >= 1 step or null, got {self.grace_period}")
        if self.reduction_factor <= 1:
            raise ValueError(f"reduction_factor: must be > 1, got {self.reduction_factor}")


@dataclasses.dataclass
class SweepConfig(Section):
    # The stage-1 job every trial starts from: a stage-1 YAML (relative to the working directory)
    # and/or stage-1 keys on top of it (nested, like the YAML: {optim: {steps: 20}}).
    base: str | None = None
    stage1: dict[str, Any] = dataclasses.field(default_factory=dict)
    # dotted key -> {grid: [...]} | {choice: [...]} | {uniform: [lo, hi]} | {loguniform: [lo, hi]}
    space: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    num_samples: int = 1  # Tune samples: each grid point runs this many times (random keys re-drawn)
    seed: int = 0  # random state of the choice/uniform/loguniform draws
    metric: str = "loss/mse"  # a metric stage 1 reports (the results table's ranking and ASHA's)
    mode: Literal["min", "max"] = "min"
    scheduler: Literal["none", "asha"] = "none"
    asha: AshaConfig = dataclasses.field(default_factory=AshaConfig)
    max_concurrent_trials: int | None = None  # None: as many as the cluster's CPUs/GPUs hold
    trial_cpus: float = 0.5  # CPUs of a trial's driver (it mostly waits on its Train workers)
    resume: bool = True  # rerun of the same sweep in the same output.dir: keep finished trials
    # After the trials: `conla evaluate` on every finished trial's export (on evaluate_data, else on
    # the data it trained on), and evaluation.md / .csv side by side (the ablation study's table).
    evaluate: bool = False
    # A `conla prepare` folder of held-out clips: every export is evaluated on it instead of on the
    # data its trial trained on (checked before any work).
    evaluate_data: str | None = None
    # The swept key that only repeats a run with another seed (e.g. data.seed, which model.seed and
    # data.sampler_seed follow): the evaluation is also summarized per combination of the other
    # swept keys as mean ± std over its seeds (evaluation_summary.csv / .md / .png).
    seed_key: str | None = None
    output: OutputConfig = dataclasses.field(default_factory=lambda: OutputConfig(dir="outputs/sweep"))
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    ray: RayConfig = dataclasses.field(default_factory=RayConfig)

    def validate(self) -> None:
        if self.num_samples < 1:
            raise ValueError(f"num_samples: must be >= 1, got {self.num_samples}")
        if self.trial_cpus <= 0:
            raise ValueError(
                f"trial_cpus: must be > 0 (e.g. 0.5 on a laptop, 1 on a cluster), got {self.trial_cpus}"
            )
        if self.max_concurrent_trials is not None and self.max_concurrent_trials < 1:
            raise ValueError(f"max_concurrent_trials: must be >= 1 or null, got {self.max_concurrent_trials}")
        self.space = flat_space(self.space)
        if not self.space:
            raise ValueError("space: give at least one key to sweep, e.g. {loss.action: {grid: [0.5, 1.0]}}")
        for key, spec in self.space.items():
            check_dimension(key, spec)
        for section in SWEEP_OWNED:
            if section in self.stage1:
                raise ValueError(
                    f"stage1.{section}: set by the sweep for every trial; use the sweep's own {section}.* keys"
                )
        if self.metric not in METRICS:
            raise ValueError(
                f"metric: {self.metric!r} is not reported by stage 1; use one of {', '.join(METRICS)}"
            )
        self.check_evaluation()
        base = self.base_data()  # reads the base file: a missing file fails here
        check_presets(self.space, base)
        check_trials(self)

    def check_evaluation(self) -> None:
        if self.evaluate_data is not None and not self.evaluate_data:
            raise ValueError("evaluate_data: give a `conla prepare` output folder, or null")
        if self.evaluate_data and not self.evaluate:
            raise ValueError("evaluate_data: only used by the evaluation of the trials; set evaluate: true")
        if self.seed_key is None:
            return
        if self.seed_key not in self.space:
            raise ValueError(
                f"seed_key: {self.seed_key!r} is not a swept key (swept: {', '.join(self.space)}); "
                f"sweep it, e.g. space.{self.seed_key}.grid=[0,1,2]"
            )
        kind = next(iter(self.space[self.seed_key]))
        if kind != "grid":
            raise ValueError(
                f"seed_key: space.{self.seed_key} must be a grid of seeds (every one run), not {kind}"
            )
        if not self.evaluate:
            raise ValueError(
                "seed_key: summarizes the evaluation of the trials over seeds; set evaluate: true"
            )

    # ------------------------------------------------------------------ trial configs

    def base_data(self) -> dict[str, Any]:
        """The stage-1 job as raw keys (file, then ``stage1``), ``preset`` kept apart as in load_config."""
        data = read_yaml(self.base) if self.base else {}
        return deep_merge(data, self.stage1)

    def trial_config(self, values: Mapping[str, Any], base: dict[str, Any] | None = None) -> Stage1Config:
        return stage1_for(self.base_data() if base is None else base, values)

    def swept_keys(self) -> list[str]:
        return list(self.space)


def flat_space(space: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Dotted keys down to each distribution: ``{loss: {action: {grid: [1]}}}`` (what the command
    line's ``space.loss.action.grid=[1]`` gives) is ``{"loss.action": {grid: [1]}}``."""
    flat: dict[str, Any] = {}
    for key, spec in space.items():
        name = f"{prefix}.{key}" if prefix else str(key)
        nested = isinstance(spec, Mapping) and spec and all(isinstance(v, Mapping) for v in spec.values())
        if nested and not any(k in DISTRIBUTIONS for k in spec):
            flat.update(flat_space(spec, name))
        else:
            flat[name] = spec
    return flat


def stage1_for(
    base: Mapping[str, Any], values: Mapping[str, Any], extra: Mapping[str, Any] | None = None
) -> Stage1Config:
    """One trial's stage-1 config: defaults < preset < base < swept values < ``extra``, the order of
    ``conla stage1 -c BASE key=value ...`` with the swept values as the command-line overrides."""
    data = dict(base)
    values = dict(values)
    preset = values.pop(PRESET_KEY, None) or data.pop(PRESET_KEY, None)
    data.pop(PRESET_KEY, None)
    values.pop(FRACTION_KEY, None)  # applied through data.dir (a subset folder)
    merged: dict[str, Any] = {}
    if preset is not None:
        if preset not in Stage1Config.PRESETS:
            known = ", ".join(sorted(Stage1Config.PRESETS))
            raise ConfigError(f"unknown preset {preset!r} for Stage1Config; known presets: {known}")
        merged = dict(Stage1Config.PRESETS[preset])
    merged = deep_merge(deep_merge(merged, data), nest(values))
    return build(Stage1Config, deep_merge(merged, dict(extra or {})))


def nest(values: Mapping[str, Any]) -> dict[str, Any]:
    """``{"loss.action": 0.5}`` -> ``{"loss": {"action": 0.5}}``."""
    tree: dict[str, Any] = {}
    for key, value in values.items():
        node = tree
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return tree


# ----------------------------------------------------------------------------- checks


def _stage1_metrics() -> tuple[str, ...]:
    losses = ("total", "mse", "vq", "codebook", "commitment", "action", "visual")
    other = (
        "codebook/usage",
        "codebook/perplexity",
        "lr",
        "samples_per_s",
        "time/step_s",
        "time/data_fraction",
    )
    return tuple(f"loss/{k}" for k in losses) + other


METRICS = _stage1_metrics()


def check_dimension(key: str, spec: Any) -> None:
    """One entry of ``space``: exactly one distribution with well-formed values."""
    where = f"space.{key}"
    if not key or any(not part for part in key.split(".")):
        raise ValueError(f"{where}: not a dotted key (example: loss.action)")
    if key.split(".")[0] in SWEEP_OWNED:
        raise ValueError(f"{where}: {key.split('.')[0]}.* is set by the sweep for every trial, not sweepable")
    if not isinstance(spec, Mapping) or len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
        raise ValueError(
            f"{where}: give exactly one of {', '.join(DISTRIBUTIONS)}, e.g. {{grid: [0.5, 1.0]}}; got {spec!r}"
        )
    kind, values = next(iter(spec.items()))
    if not isinstance(values, list) or not values:
        raise ValueError(f"{where}.{kind}: must be a non-empty list of values, got {values!r}")
    if kind in ("uniform", "loguniform"):
        if len(values) != 2 or not all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in values
        ):
            raise ValueError(f"{where}.{kind}: must be two numbers [low, high], got {values!r}")
        low, high = values
        if not low < high:
            raise ValueError(f"{where}.{kind}: low must be below high, got [{low}, {high}]")
        if kind == "loguniform" and low <= 0:
            raise ValueError(f"{where}.loguniform: both bounds must be > 0, got [{low}, {high}]")
    if key == FRACTION_KEY:
        if kind not in ("grid", "choice"):
            raise ValueError(f"{where}: sweep fractions as a grid (e.g. grid: [0.1, 0.5, 1.0]), not {kind}")
        bad = [v for v in values if isinstance(v, bool) or not isinstance(v, int | float) or not 0 < v <= 1]
        if bad:
            raise ValueError(f"{where}.{kind}: fractions must be in (0, 1], got {bad}")


def check_presets(space: Mapping[str, Any], base: Mapping[str, Any]) -> None:
    """A swept preset must decide its keys: a base that sets one of them would silently win."""
    if PRESET_KEY not in space:
        return
    base_keys = set(flatten({k: v for k, v in base.items() if k != PRESET_KEY}))
    for preset in dimension_values(space[PRESET_KEY]):
        if preset not in Stage1Config.PRESETS:
            known = ", ".join(sorted(Stage1Config.PRESETS))
            raise ValueError(f"space.preset: unknown preset {preset!r}; known presets: {known}")
        clash = sorted(base_keys & set(flatten(Stage1Config.PRESETS[preset])))
        if clash:
            raise ValueError(
                f"space.preset: the base sets {', '.join(clash)}, which preset {preset!r} sets; "
                "remove it from the base (file or stage1.*) so each preset decides it"
            )


def dimension_values(spec: Mapping[str, Any]) -> list[Any]:
    """The values a check builds for one dimension: every listed value, or a range's two bounds."""
    ((kind, values),) = spec.items()
    if kind in ("uniform", "loguniform"):
        return [float(values[0]), float(values[1])]
    return list(values)


def check_points(space: Mapping[str, Any]) -> Iterator[dict[str, Any]]:
    """Every combination of the dimensions' values, or each value alone when there are too many."""
    keys = list(space)
    columns = [dimension_values(space[k]) for k in keys]
    count = 1
    for column in columns:
        count *= len(column)
    if count <= MAX_CHECKED_POINTS:
        for combo in itertools.product(*columns):
            yield dict(zip(keys, combo, strict=True))
        return
    first = {k: c[0] for k, c in zip(keys, columns, strict=True)}
    for key, column in zip(keys, columns, strict=True):
        for value in column:
            yield {**first, key: value}


def check_trials(cfg: SweepConfig) -> None:
    """Build the stage-1 config of each dimension's values alone (so an error names its key), then of
    every grid point."""
    base = cfg.base_data()
    try:
        cfg.trial_config({}, base)
    except ConfigError as err:
        where = f"base {cfg.base!r} + stage1.*" if cfg.base else "stage1.*"
        raise ValueError(f"{where} is not a valid stage-1 config: {err}") from None
    for key, spec in cfg.space.items():
        for value in dimension_values(spec):
            try:
                cfg.trial_config({key: value}, base)
            except ConfigError as err:
                raise ValueError(f"space.{key}={value!r}: {err}") from None
    for point in check_points(cfg.space):
        try:
            cfg.trial_config(point, base)
        except ConfigError as err:
            shown = ", ".join(f"{k}={v!r}" for k, v in point.items())
            raise ValueError(f"space: the trial {shown} is not a valid stage-1 config: {err}") from None


def resolve_path(path: str | None, cwd: Path) -> str | None:
    """Trials run in their own working folders: every relative path is resolved here first."""
    if not path or ":/" in path:  # nothing, or a URI (models:/..., runs:/..., s3://...)
        return path
    return str(Path(path) if Path(path).is_absolute() else (cwd / path).resolve())
