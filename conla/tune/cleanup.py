"""Release the worker placement group of a trial that Tune stopped early.

When a scheduler (ASHA) stops a trial, Tune kills the trial's process and with it the trial's Ray
Train controller, before the controller can shut its worker group down. Ray Train's placement group
outlives the controller, and Train V2's detached ``PlacementGroupCleaner`` only removes it when it
can reach the Ray state API (it needs the dashboard, and fails when several local Ray instances run
on one machine): otherwise the stopped trial's worker CPUs/GPUs stay reserved and later trials wait
for them forever. So each trial's controller records its placement group id in the trial's output
folder, and the sweep driver removes that group once Tune reports the trial finished or failed
(a trial that finished normally has already removed it, which makes this a no-op). The trials'
folders may be in an object store (a sweep's ``output.dir`` there): the file is written and read
through :mod:`conla.storage`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from conla import storage

PG_FILE = "placement_group.json"


def placement_group_recorder(trial_dir: str | Path) -> Any | None:
    """A Ray Train callback (runs in the controller) that writes the worker group's placement group id
    to ``<trial_dir>/placement_group.json``; None where this Ray has no such hook."""
    try:
        from ray.train.v2._internal.execution.callback import WorkerGroupCallback
    except ImportError:  # another Ray version: the driver has nothing to release
        return None

    class RecordPlacementGroup(WorkerGroupCallback):
        def __init__(self, path: str):
            self.path = path

        def after_worker_group_start(self, worker_group) -> None:
            try:
                pg = worker_group.get_worker_group_state().placement_group_handle.placement_group
                storage.write_text(self.path, json.dumps({"placement_group": pg.id.hex()}))
            except Exception:  # best effort: never fail a training run over bookkeeping
                pass

    storage.makedirs(trial_dir)
    return RecordPlacementGroup(storage.join(trial_dir, PG_FILE))


def release_placement_group(trial_dir: str | Path) -> bool:
    """Remove the trial's recorded placement group if it still exists. Returns True if removed."""
    import ray
    from ray._raylet import PlacementGroupID
    from ray.util.placement_group import PlacementGroup, remove_placement_group

    path = storage.join(trial_dir, PG_FILE)
    if not storage.is_file(path):
        return False
    pg_id = json.loads(storage.read_text(path))["placement_group"]
    storage.delete(path)
    state = ray.util.placement_group_table().get(pg_id, {}).get("state")
    if state in (None, "REMOVED"):
        return False
    remove_placement_group(PlacementGroup(PlacementGroupID(bytes.fromhex(pg_id))))
    return True


def release_callback(trials_dir: str | Path, name_of):
    """A Tune callback for the driver: release each finished or failed trial's placement group."""
    from ray import tune

    class ReleaseTrialPlacementGroups(tune.Callback):
        def _release(self, trial) -> None:
            try:
                if release_placement_group(storage.join(trials_dir, name_of(trial))):
                    print(f"sweep: released the workers of {name_of(trial)} (stopped early)")
            except Exception as err:  # never fail the sweep over it
                print(f"sweep: could not release the workers of {name_of(trial)}: {err}")

        def on_trial_complete(self, iteration, trials, trial, **info) -> None:
            self._release(trial)

        def on_trial_error(self, iteration, trials, trial, **info) -> None:
            self._release(trial)

    return ReleaseTrialPlacementGroups()
