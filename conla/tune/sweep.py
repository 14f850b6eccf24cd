"""``conla sweep``: Ray Tune over the dotted keys of a stage-1 job; each trial is a Ray Train run.

The driver checks every trial config and the data before Ray starts, cuts data-fraction subsets
(once, cached in ``<output.dir>/data``), opens the sweep's parent MLflow run and runs a ``Tuner`` whose
trainable is :func:`run_trial`: a function that builds the trial's stage-1 config and calls
``run_stage1`` with Tune's ``TuneReportCallback`` (the Train V2 pattern: a function that fits a
``TorchTrainer``, not ``Tuner(trainer)``), so each checkpoint report reaches Tune and its scheduler.
The stage-1 run is the trial's MLflow child run. At the end the results table (CSV, Markdown, JSON)
and a plot are written to ``output.dir`` by :mod:`conla.tune.results` and logged to the parent run.

Outputs in ``output.dir``: ``config.yaml`` (the sweep), ``tune/`` (Tune's experiment: trial state,
``Tuner.restore``), ``trials/<trial>/`` (each trial's stage-1 output: config, checkpoints, export),
``data/`` (fraction subsets), ``results.csv``, ``results.md``, ``results.json``, ``results.png``
(with ``evaluate``: ``evaluation.csv``, ``evaluation.md``; with ``seed_key`` also
``evaluation_summary.csv``, ``.md``, ``.png``: mean ± std over the seeds, by :mod:`conla.tune.summary`).

Rerunning the same sweep into the same ``output.dir`` restores Tune's experiment: finished trials are
kept, unfinished and errored ones run again (each stage-1 run resumes from its last checkpoint). A
changed sweep (base, space, samples, seed, metric, scheduler) starts over (``output.overwrite``).

``stage1.data.dir`` and ``output.dir`` may each be in an object store. With ``output.dir`` there,
Tune's experiment (``RunConfig(storage_path=..., storage_filesystem=...)``), the trials' stage-1
outputs, the subsets and ``sweep.json`` are written straight to it (any node reads them, a rerun
restores from them); the tables and plots go to the local staging folder and are uploaded at the end.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from conla import storage
from conla.config import ConfigError, to_dict
from conla.job import Job, JobContext, run_job
from conla.tracking import resolve_uri
from conla.tune.cleanup import release_callback
from conla.tune.config import FRACTION_KEY, SweepConfig, check_points, resolve_path, stage1_for
from conla.tune.evaluation import check_evaluate_data, evaluate_trials
from conla.tune.results import RESULTS_PNG, best_row, plot_results, write_json, write_tables
from conla.tune.runs import delete_sweep_runs, find_run, finish_children, metric_histories
from conla.tune.trial import TrialContext, run_trial, subset_key, trial_name

DATA_CPU_RESERVE = 1.0  # CPUs left free for the Ray Data tasks that feed the Train workers
STATE = "sweep.json"
OWNER_TAG = "conla.sweep.output_dir"  # on the parent run: which output.dir's sweep it is


@dataclasses.dataclass
class SweepResult:
    output_dir: str  # the sweep's folder, or its URI in an object store
    rows: list[dict[str, Any]]
    table_csv: Path
    table_md: Path
    plot: Path
    best: dict[str, Any] | None
    metric: str
    run: str
    evaluation: list[Path] = dataclasses.field(default_factory=list)  # with evaluate: its tables (and plot)

    def describe(self) -> str:
        counts: dict[str, int] = {}
        for row in self.rows:
            counts[row["status"]] = counts.get(row["status"], 0) + 1
        lines = [
            f"sweep of {len(self.rows)} trials ({', '.join(f'{n} {s}' for s, n in sorted(counts.items()))}) -> {self.output_dir}",
            f"  results {self.table_md} ({self.table_csv.name}, {self.plot.name})",
        ]
        if self.best:
            values = ", ".join(f"{k}={v}" for k, v in self.best["values"].items())
            lines.append(
                f"  best by {self.metric}: {self.best['trial']} ({values}): {self.best['metrics'][self.metric]:.4g}"
            )
        shown = [p for p in self.evaluation if p.suffix == ".md"]
        if shown:
            lines.append(f"  evaluation {', '.join(str(p) for p in shown)}")
        lines.append(f"  {self.run} (trials are its child runs)")
        return "\n".join(lines)


# ----------------------------------------------------------------------------- driver


def plan(cfg: SweepConfig, root: str) -> tuple[dict[str, Any], dict[str, str], list[Any]]:
    """Before Ray: the base job, the fraction subsets, and the stage-1 config of every checked point
    (each one's data and model checked as ``conla stage1`` would)."""
    from conla.train.stage1 import check_stage1
    from conla.tune.fraction import fraction_subset

    cwd = Path.cwd()
    base = cfg.base_data()
    points = list(check_points(cfg.space))
    subsets: dict[str, str] = {}
    configs = []
    checked: set[str] = set()
    for point in points:
        stage = stage1_for(base, point)
        data_dir = resolve_path(stage.data.dir, cwd)
        if not data_dir:
            raise ConfigError(
                "data.dir: not set; give the base stage-1 job a `conla prepare` output (stage1.data.dir=...)"
            )
        if FRACTION_KEY in point:
            key = subset_key(data_dir, point[FRACTION_KEY])
            if key not in subsets:
                subsets[key] = str(
                    fraction_subset(data_dir, float(point[FRACTION_KEY]), storage.join(root, "data"))
                )
            data_dir = subsets[key]
        stage = stage1_for(
            base, point, {"data": {"dir": data_dir}, "init": {"from": resolve_path(stage.init.from_, cwd)}}
        )
        identity = json.dumps(
            [
                to_dict(stage.model),
                stage.data.dir,
                stage.init.from_,
                stage.micro_batch(),
                stage.scaling.num_workers,
            ]
        )
        if identity not in checked:
            checked.add(identity)
            try:
                check_stage1(stage)
            except ConfigError as err:
                shown = ", ".join(f"{k}={v!r}" for k, v in point.items())
                raise ConfigError(f"space: the trial {shown}: {err}") from None
        if cfg.scheduler == "asha":
            check_asha(cfg, stage)
        configs.append(stage)
    return base, subsets, configs


def grace_period(cfg: SweepConfig, steps: int) -> int:
    return cfg.asha.grace_period or max(1, steps // 8)


def check_asha(cfg: SweepConfig, stage: Any) -> None:
    """ASHA decides at the trials' reports, one per checkpoint, between its grace period and the end."""
    steps, every = stage.optim.steps, stage.checkpoint.every
    if every >= steps:
        raise ConfigError(
            f"scheduler=asha stops trials at their reports, one per checkpoint: checkpoint.every ({every}) "
            f"must be below optim.steps ({steps}), e.g. stage1.checkpoint.every={max(1, steps // 8)}"
        )
    if grace_period(cfg, steps) >= steps:
        raise ConfigError(f"asha.grace_period ({cfg.asha.grace_period}) must be below optim.steps ({steps})")


def concurrency(cfg: SweepConfig, configs: list[Any]) -> int:
    """``max_concurrent_trials``, or as many trials as the cluster holds at once (trial driver +
    workers, CPUs and GPUs), leaving ``DATA_CPU_RESERVE`` CPUs for Ray Data."""
    if cfg.max_concurrent_trials is not None:
        return cfg.max_concurrent_trials
    import ray

    resources = ray.cluster_resources()
    cpus = max(cfg.trial_cpus + c.scaling.num_workers * c.scaling.cpus_per_worker for c in configs)
    fits = math.floor((resources.get("CPU", 0) - DATA_CPU_RESERVE) / cpus)
    gpus = max((c.scaling.num_workers if c.scaling.use_gpu else 0) for c in configs)
    if gpus:
        fits = min(fits, math.floor(resources.get("GPU", 0) / gpus))
    return max(1, fits)


def tune_space(space: dict[str, dict[str, Any]]) -> dict[str, Any]:
    from ray import tune

    build = {
        "grid": tune.grid_search,
        "choice": tune.choice,
        "uniform": lambda v: tune.uniform(*v),
        "loguniform": lambda v: tune.loguniform(*v),
    }
    return {key: build[kind](values) for key, spec in space.items() for kind, values in spec.items()}


def identity(cfg: SweepConfig, base: dict[str, Any]) -> dict[str, Any]:
    """What makes two runs the same sweep (resuming one with another's trials would mix them)."""
    keys = ("space", "num_samples", "seed", "metric", "mode", "scheduler", "asha")
    return json.loads(json.dumps({"base": base, **{k: to_dict(cfg)[k] for k in keys}}, default=str))


def start_fresh_or_restore(
    cfg: SweepConfig, root: str, ident: dict[str, Any], uri: str | None, run_name: str
) -> bool:
    """True: restore Tune's experiment. False: start over (after clearing an earlier sweep's trials
    and, with tracking, its MLflow runs), or refuse when ``output.overwrite`` is false. ``root``:
    :func:`sweep_root`."""
    from ray.tune import Tuner

    exp, trials, state = (storage.join(root, name) for name in ("tune", "trials", STATE))
    same = storage.is_file(state) and json.loads(storage.read_text(state)) == ident
    remote = storage.is_remote(exp)
    if (
        cfg.resume
        and same
        and Tuner.can_restore(
            storage.resolve(exp)[1] if remote else exp, storage_filesystem=storage.filesystem(exp)
        )
    ):
        return True
    earlier = storage.exists(exp) or storage.exists(trials)
    if earlier and not cfg.output.overwrite:
        why = "holds a different sweep" if not same else "holds an earlier run of this sweep (resume=false)"
        raise ConfigError(
            f"output.dir: {root} {why}; pass output.overwrite=true to start over, or choose another folder"
        )
    earlier_run = find_run(uri, cfg.tracking.experiment, run_name) if uri else None
    if earlier_run is not None:
        owner = earlier_run.data.tags.get(OWNER_TAG)
        if owner and owner != root:
            raise ConfigError(
                f"tracking.run_name: the MLflow run {run_name!r} belongs to the sweep in {owner}; "
                "set tracking.run_name to another name for this one"
            )
        if not cfg.output.overwrite:
            raise ConfigError(
                f"MLflow already holds runs of a sweep named {run_name!r}; pass output.overwrite=true to "
                "start over, or set tracking.run_name"
            )
    for path in (exp, trials):
        storage.delete(path)
    if earlier_run is not None:
        deleted = delete_sweep_runs(uri, cfg.tracking.experiment, run_name)
        print(
            f"sweep: starting over; moved {deleted} earlier MLflow runs of {run_name} to the deleted lifecycle stage"
        )
    storage.write_text(state, json.dumps(ident, indent=2))
    return False


def collect(grid: Any, keys: list[str]) -> list[dict[str, Any]]:
    rows = []
    for result in grid:
        metrics = dict(result.metrics or {})
        status = "error" if result.error else ("completed" if metrics.get("trial/completed") else "stopped")
        rows.append(
            {
                "trial": Path(result.path).name,
                "values": {k: (result.config or {}).get(k) for k in keys},
                "status": status,
                "metrics": {
                    k: v for k, v in metrics.items() if isinstance(v, int | float) and not isinstance(v, bool)
                },
                "step": metrics.get("step"),
                "seconds": metrics.get("trial/seconds", metrics.get("time_total_s")),
                "error": str(result.error) if result.error else None,
                "export": metrics.get("trial/export"),
            }
        )
    return sorted(rows, key=lambda r: r["trial"])


def tune_curves(grid: Any, metric: str) -> dict[str, list[tuple[int, float]]]:
    """The metric at each Tune report (used when the trials are not in MLflow)."""
    curves = {}
    for result in grid:
        df = result.metrics_dataframe
        if df is not None and metric in df and "step" in df:
            rows = df[["step", metric]].dropna()
            curves[Path(result.path).name] = [(int(s), float(v)) for s, v in rows.itertuples(index=False)]
    return curves


def check_sweep(cfg: SweepConfig) -> dict[str, Any]:
    """Before Ray: the evaluation data, the plan of every trial (:func:`plan`; it writes the
    data-fraction subsets into ``<output.dir>/data``) and what makes this sweep the same as an earlier one."""
    evaluate_data = check_evaluate_data(cfg) if cfg.evaluate else None
    root = sweep_root(cfg)
    if not storage.is_remote(root):
        Path(root).mkdir(parents=True, exist_ok=True)
    base, subsets, configs = plan(cfg, root)
    name = cfg.tracking.run_name or f"sweep-{storage.name(root)}"
    uri = resolve_uri(cfg.tracking) if cfg.tracking.enabled else None
    return {
        "root": root,
        "base": base,
        "subsets": subsets,
        "configs": configs,
        "name": name,
        "uri": uri,
        "evaluate_data": evaluate_data,
    }


def sweep_root(cfg: SweepConfig) -> str:
    """Where the sweep keeps Tune's experiment, the trials, the data subsets and ``sweep.json``: the
    resolved ``output.dir``, or its URI in an object store (the tables are then written to the local
    staging folder and uploaded at the end, as for every job)."""
    given = cfg.output.dir
    return given.rstrip("/") if storage.is_remote(given) else str(Path(given).resolve())


def sweep_output(cfg: SweepConfig, info: dict[str, Any], out: Path) -> None:
    """The sweep's output-folder policy: restore Tune's experiment, or start over (see
    :func:`start_fresh_or_restore`)."""
    info["restore"] = start_fresh_or_restore(
        cfg, info["root"], identity(cfg, info["base"]), info["uri"], info["name"]
    )


def sweep_body(ctx: JobContext) -> SweepResult:
    from ray import tune

    cfg, out, run, info, dest = ctx.cfg, ctx.out, ctx.run, ctx.info, ctx.dest
    base, subsets, configs, name, uri = (info[k] for k in ("base", "subsets", "configs", "name", "uri"))
    root, restore = info["root"], info["restore"]
    keys = cfg.swept_keys()
    run.set_tags({OWNER_TAG: root})
    limit = concurrency(cfg, configs)
    if uri and uri.startswith("sqlite") and limit > 1:
        print(
            f"sweep: {limit} trials at once write to one SQLite store; prefer an MLflow server (tracking.uri=http://...)"
        )
    run.log_params(
        {
            "sweep.max_concurrent_trials_used": limit,
            "sweep.trials_planned": len(configs) * cfg.num_samples,
        }
    )
    for key, path in subsets.items():
        run.log_params({f"sweep.subset.{key.rsplit('|', 1)[1]}": path})
    trial_ctx = TrialContext(
        base=base,
        cwd=str(Path.cwd()),
        trials_dir=storage.join(root, "trials"),
        subsets=subsets,
        tracking={**to_dict(cfg.tracking), "uri": uri} if uri else None,
        ray=to_dict(cfg.ray),
        parent_uri=uri,
        parent_id=run.run_id,
        run_prefix=name,
    )
    trainable = tune.with_resources(tune.with_parameters(run_trial, ctx=trial_ctx), {"CPU": cfg.trial_cpus})
    fs, storage_path = storage.filesystem(root), storage.resolve(root)[1] if storage.is_remote(root) else root
    if restore:
        print(f"sweep: restoring {storage.join(root, 'tune')} (finished trials are kept)")
        tuner = tune.Tuner.restore(
            f"{storage_path}/tune",
            trainable,
            resume_unfinished=True,
            resume_errored=True,
            storage_filesystem=fs,
        )
    else:
        tuner = tune.Tuner(
            trainable,
            param_space=tune_space(cfg.space),
            tune_config=tune_config(cfg, configs, limit),
            run_config=tune.RunConfig(
                name="tune",
                storage_path=storage_path,
                storage_filesystem=fs,
                verbose=1,
                callbacks=[release_callback(storage.join(root, "trials"), trial_name)],
            ),
        )
    grid = tuner.fit()
    rows = collect(grid, keys)
    finish_children(run, rows, name)
    curves = metric_histories(run, [f"{name}-{r['trial']}" for r in rows], cfg.metric)
    curves = {k[len(name) + 1 :]: v for k, v in curves.items()} or tune_curves(grid, cfg.metric)
    title = f"Sweep {name}: {', '.join(keys)} ({cfg.metric}, {cfg.mode})"
    csv_path, md_path = write_tables(rows, keys, cfg.metric, cfg.mode, out, title)
    log_x = len(keys) == 1 and "loguniform" in cfg.space[keys[0]]
    plot = plot_results(rows, curves, keys, cfg.metric, out / RESULTS_PNG, log_x=log_x)
    for path in (csv_path, md_path, plot):
        run.log_artifact(path, "results")
    best = best_row(rows, cfg.metric, cfg.mode)
    if best is not None:
        run.log_metrics({f"best/{cfg.metric}": best["metrics"][cfg.metric]})
        run.set_tags({"conla.sweep.best_trial": best["trial"]})
    run.log_metrics({"trials": len(rows)})
    evaluation = (
        evaluate_trials(rows, keys, out, cfg, run, name, info["evaluate_data"]) if cfg.evaluate else []
    )
    for path in evaluation:
        run.log_artifact(path, "results")
    write_json(rows, out)
    return SweepResult(
        dest,
        rows,
        csv_path,
        md_path,
        plot,
        dict(best) if best else None,
        cfg.metric,
        run.describe(),
        evaluation,
    )


SWEEP = Job(
    name="sweep",
    config=SweepConfig,
    check=check_sweep,
    body=sweep_body,
    help="Ray Tune sweeps over stage-1 keys (each trial a Ray Train run)",
    output_policy=sweep_output,
    run_name=lambda cfg, out: f"sweep-{out.name}",
)


def run_sweep(cfg: SweepConfig) -> SweepResult:
    """Run the sweep (see the module docstring)."""
    return run_job(SWEEP, cfg)


def tune_config(cfg: SweepConfig, configs: list[Any], limit: int):
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler
    from ray.tune.search.basic_variant import BasicVariantGenerator

    scheduler = None
    if cfg.scheduler == "asha":
        steps = min(c.optim.steps for c in configs)
        # Every rung below the last step and no stop at max_t: a trial that reaches its last report
        # is never killed before run_stage1 writes its export.
        scheduler = ASHAScheduler(
            time_attr="step",
            max_t=steps - 1,
            grace_period=grace_period(cfg, steps),
            reduction_factor=cfg.asha.reduction_factor,
            stop_last_trials=False,
        )
    return tune.TuneConfig(
        metric=cfg.metric,
        mode=cfg.mode,
        num_samples=cfg.num_samples,
        scheduler=scheduler,
        # The concurrency limit goes to the generator: Tune ignores max_concurrent_trials beside one.
        search_alg=BasicVariantGenerator(max_concurrent=limit, random_state=cfg.seed),
        trial_name_creator=trial_name,
        trial_dirname_creator=trial_name,
    )
