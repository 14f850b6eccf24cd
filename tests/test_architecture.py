"""The package's layers, read from the source: imports only run downwards.

    core (config, tracking, ray_utils, logs, job, storage)  <-  models  <-  data  <-  train / eval / tune / serve / sim  <-  pipeline / registry / cli

Within the third layer, the sweeps (tune) run stage 1 (train) and its evaluation (eval); nothing
else there imports a sibling. Imports inside functions count too: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import conla
from conla.registry import JOBS

PACKAGE = Path(conla.__file__).parent
REPO = PACKAGE.parent

LAYERS = {
    "config": 0,
    "tracking": 0,
    "ray_utils": 0,
    "logs": 0,
    "job": 0,
    "storage": 0,
    "models": 1,
    "data": 2,
    "train": 3,
    "eval": 3,
    "tune": 3,
    "serve": 3,
    "sim": 3,
    "pipeline": 4,
    "table1": 4,
    "registry": 4,
    "cli": 4,
}
JOBS_LAYER = 3  # the only layer whose packages may not import each other freely
SIBLING_IMPORTS = {("tune", "train"), ("tune", "eval")}


def _part(module: str) -> str | None:
    """``conla.train.stage1`` -> ``train``; ``conla`` itself -> None."""
    parts = module.split(".")
    return parts[1] if parts[0] == "conla" and len(parts) > 1 else None


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.append((node.lineno, node.module))
    return [(line, name) for line, name in found if name == "conla" or name.startswith("conla.")]


def _violations(package: Path = PACKAGE) -> list[str]:
    bad = []
    for path in sorted(package.rglob("*.py")):
        rel = path.relative_to(package)
        source = rel.parts[0].removesuffix(".py")
        if source == "__init__":
            continue
        for line, module in _imports(path):
            target = _part(module)
            if target is None or target == source:
                continue
            s, t = LAYERS[source], LAYERS[target]
            if t > s or (t == s == JOBS_LAYER and (source, target) not in SIBLING_IMPORTS):
                bad.append(f"conla/{rel}:{line} imports {module} ({source} may not import {target})")
    return bad


def test_every_top_level_module_has_a_layer():
    names = {p.name.removesuffix(".py") for p in PACKAGE.iterdir() if p.suffix == ".py" or p.is_dir()}
    names -= {"__init__", "__pycache__"}
    assert names <= set(LAYERS), f"give these a layer in LAYERS: {sorted(names - set(LAYERS))}"


def test_imports_run_one_way():
    bad = _violations()
    assert not bad, "imports against the layer order:\n" + "\n".join(bad)


def test_the_layer_check_sees_a_wrong_import(tmp_path):
    """The check itself: an upward import (data -> train) and a sibling one (serve -> train) are
    reported; tune -> train is allowed."""
    fake = tmp_path / "conla"
    for part, code in {
        "data": "def f():\n    from conla.train.stage1 import run_stage1\n",
        "serve": "import conla.train.config\n",
        "tune": "from conla.train.stage1 import run_stage1\n",
    }.items():
        (fake / part).mkdir(parents=True)
        (fake / part / "bad.py").write_text(code)
    assert _violations(fake) == [
        "conla/data/bad.py:2 imports conla.train.stage1 (data may not import train)",
        "conla/serve/bad.py:1 imports conla.train.config (serve may not import train)",
    ]


# Not batch jobs: plan-memory plans on the driver, serve runs until stopped.
BATCH_JOBS = sorted(set(JOBS) - {"plan-memory", "serve"})


@pytest.mark.parametrize("name", BATCH_JOBS)
def test_every_batch_job_has_a_ray_entry_point(name):
    """``ray job submit ... -- python jobs/<name>.py`` exists for every batch job and runs that job."""
    entry = REPO / "jobs" / f"{name.replace('-', '_')}.py"
    assert entry.is_file(), f"{entry} is missing"
    assert f'job_main("{name}")' in entry.read_text()
