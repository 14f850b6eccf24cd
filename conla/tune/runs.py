"""MLflow around a sweep: the parent run re-opened in a trial process, and the driver's bookkeeping
of the child runs after Tune (status of trials Tune stopped, swept values as tags, loss curves).

A ``conla.tracking.Run`` holds an MLflow client and is not sent to Tune's trial processes; they get
the parent's run id and tracking URI and open a handle of their own (:func:`open_run`). The child run
itself is the trial's stage-1 run, created by ``run_stage1(cfg, parent=...)`` with the
``mlflow.parentRunId`` tag and named ``<sweep run>-<trial>``, so a rerun finds it again.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from typing import Any

from conla.tracking import Run


def open_run(uri: str | None, run_id: str | None) -> Run:
    """A handle on an existing run (a no-op handle when tracking is off)."""
    if not uri or not run_id:
        return Run(None, None, None)
    from mlflow.tracking import MlflowClient

    return Run(MlflowClient(tracking_uri=uri), run_id, uri)


def child_runs(parent: Run) -> dict[str, Any]:
    """The parent's child runs by run name."""
    if not parent.enabled:
        return {}
    experiment = parent.client.get_run(parent.run_id).info.experiment_id
    found = parent.client.search_runs(
        [experiment], filter_string=f"tags.mlflow.parentRunId = '{parent.run_id}'", max_results=10_000
    )
    return {r.info.run_name: r for r in found}


def find_run(uri: str, experiment: str, name: str) -> Any | None:
    """An active run of this name in the experiment, or None."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return None
    found = client.search_runs(
        [exp.experiment_id], filter_string=f"tags.mlflow.runName = '{name}'", max_results=1
    )
    return found[0] if found else None


def delete_sweep_runs(uri: str, experiment: str, name: str) -> int:
    """Soft-delete an earlier sweep's parent run and its children (a fresh start of the same sweep
    name would otherwise continue their params and metric histories). Returns the runs deleted."""
    from mlflow.tracking import MlflowClient

    parent = find_run(uri, experiment, name)
    if parent is None:
        return 0
    client = MlflowClient(tracking_uri=uri)
    handle = Run(client, parent.info.run_id, uri)
    runs = [r.info.run_id for r in child_runs(handle).values()] + [parent.info.run_id]
    for run_id in runs:
        client.delete_run(run_id)
    return len(runs)


def finish_children(parent: Run, rows: Iterable[Mapping[str, Any]], run_prefix: str) -> None:
    """Tag each trial's child run with its swept values and status; close the runs of trials Tune
    stopped early or that died with their process (their own ``start_run`` never got to close them)."""
    if not parent.enabled:
        return
    children = child_runs(parent)
    for row in rows:
        run = children.get(f"{run_prefix}-{row['trial']}")
        if run is None:
            continue
        run_id = run.info.run_id
        parent.client.set_tag(run_id, "conla.sweep.trial", row["trial"])
        parent.client.set_tag(run_id, "conla.sweep.status", row["status"])
        parent.client.set_tag(run_id, "conla.sweep.values", json.dumps(row["values"], default=str))
        if row["status"] == "stopped" and run.info.status != "FINISHED":
            parent.client.set_terminated(run_id, status="KILLED")  # not a failure: the scheduler's call
        elif run.info.status == "RUNNING":
            parent.client.set_terminated(run_id, status="FAILED")


def metric_histories(parent: Run, names: Iterable[str], metric: str) -> dict[str, list[tuple[int, float]]]:
    """(step, value) of the metric in each named child run (absent runs are left out)."""
    if not parent.enabled:
        return {}
    children = child_runs(parent)
    histories = {}
    for name in names:
        if name in children:
            history = parent.client.get_metric_history(children[name].info.run_id, metric)
            histories[name] = sorted((int(m.step), float(m.value)) for m in history)
    return histories
