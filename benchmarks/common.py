"""What the benchmarks share: medians with their spread, the real data when it is there, prepared
pairs for the model benchmarks, the peak memory of Ray's worker processes, and the table rows."""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
REAL_SSV2_CLIPS = SHARED_DATA / "ssv2" / "webm_clips"
REAL_SSV2_LABELS = SHARED_DATA / "ssv2" / "annotations" / "something-something-v2-validation.json"
MIB = 2**20


# ----------------------------------------------------------------------------- figures


@dataclasses.dataclass
class Figure:
    """The median of repeated measurements and their spread (min-max)."""

    median: float
    low: float
    high: float
    n: int

    @classmethod
    def of(cls, values: Iterable[float]) -> Figure:
        values = [float(v) for v in values]
        if not values:
            raise ValueError("a figure needs at least one measurement")
        return cls(statistics.median(values), min(values), max(values), len(values))

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    def text(self, fmt: str = ".2f", unit: str = "") -> str:
        unit = f" {unit}" if unit else ""
        if self.n == 1:
            return f"{self.median:{fmt}}{unit}"
        return f"{self.median:{fmt}}{unit} ({self.low:{fmt}}-{self.high:{fmt}})"


def timed(fn: Callable[[], Any]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def paired(pipeline: Callable[[], float], baseline: Callable[[], float], repeats: int):
    """``repeats`` rounds of (pipeline, baseline), alternating so that a slow spell of a shared machine
    hits both; each callable returns its own measurement. Returns the two lists."""
    a, b = [], []
    for _ in range(repeats):
        a.append(pipeline())
        b.append(baseline())
    return a, b


# ----------------------------------------------------------------------------- rows of the table


def steady(values: Iterable[float], what: str, warmup: int = 1) -> list[float]:
    """Per-interval figures (in the order measured) without the first ``warmup`` as warm-up, but never
    none: where a slow, shared machine gave no more intervals than the warm-up (a short run, or a
    metric logged fewer times than planned), those count rather than leave an empty median. No
    interval at all is a ValueError naming ``what``."""
    values = [float(v) for v in values]
    if not values:
        raise ValueError(f"{what}: no timed interval was measured; run more steps than one interval")
    return values[warmup:] if len(values) > warmup else values


def row(
    key: str,
    group: str,
    what: str,
    work: str,
    pipeline: Figure,
    unit: str,
    baseline: Figure | None = None,
    ratio: Figure | None = None,
    goal: float | None = None,
    note: str = "",
) -> dict[str, Any]:
    """One row of the results table. ``ratio`` is pipeline over baseline as a throughput (higher is
    better); ``goal`` is the smallest ratio that meets the issue's goal (None: reported only)."""
    return {
        "key": key,
        "group": group,
        "what": what,
        "work": work,
        "unit": unit,
        "pipeline": pipeline.to_dict(),
        "baseline": baseline.to_dict() if baseline else None,
        "ratio": ratio.to_dict() if ratio else None,
        "goal": goal,
        "met": None if goal is None or ratio is None else ratio.median >= goal,
        "note": note,
    }


def figures_of(r: dict[str, Any]) -> list[float]:
    """Every number a row reports (for checks that they are finite and positive)."""
    out = []
    for key in ("pipeline", "baseline", "ratio"):
        if r.get(key):
            out += [r[key]["median"], r[key]["low"], r[key]["high"]]
    return out


def _fig(d: dict[str, float] | None, unit: str) -> str:
    if not d:
        return "-"
    fmt = ".0f" if unit in ("MiB",) or d["median"] >= 100 else ".2f" if d["median"] >= 1 else ".3f"
    return Figure(**d).text(fmt, unit)


def _ratio(d: dict[str, float] | None) -> str:
    if not d:
        return "-"
    f = Figure(**d)
    return f"{f.median:.2f}x" if f.n == 1 else f"{f.median:.2f}x ({f.low:.2f}-{f.high:.2f})"


def markdown_table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| benchmark | work | pipeline | baseline | ratio | goal | met |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ratio = _ratio(r["ratio"])
        goal = f">= {r['goal']:.2f}x" if r["goal"] is not None else "-"
        met = {True: "yes", False: "**no**", None: "-"}[r["met"]]
        what = r["what"] + (f" ({r['note']})" if r["note"] else "")
        lines.append(
            f"| {what} | {r['work']} | {_fig(r['pipeline'], r['unit'])} | {_fig(r['baseline'], r['unit'])} "
            f"| {ratio} | {goal} | {met} |"
        )
    return "\n".join(lines)


def finite_positive(values: Iterable[float]) -> bool:
    return all(math.isfinite(v) and v > 0 for v in values)


# ----------------------------------------------------------------------------- peak memory of Ray workers


def _status_kib(pid: int, field: str) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


class WorkerMemory:
    """Samples the processes under this driver (the local Ray cluster it started: raylet, and the
    worker processes under it) and keeps, per process, its RSS high-water mark: the kernel's ``VmHWM``
    (``ru_maxrss`` as seen from outside), so a spike between two samples is not missed; only growth in
    the last interval before a process exits is. Processes are grouped by the role in their Ray process
    title (``ray::RayTrainWorker...``, ``ray::MapWorker(MapBatches(LatentLabeler))``, ...).

        with WorkerMemory() as mem:
            run_the_job()
        mem.peak_mib("TrainWorker")   # the largest high-water mark of a process whose title matched
    """

    def __init__(self, interval: float = 0.2):
        self.interval = interval
        self.seen: dict[int, dict[str, Any]] = {}  # pid -> {"titles": set, "hwm_kib": int}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> WorkerMemory:
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread:
            self._thread.join()
        self.sample()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.interval)

    def sample(self) -> None:
        import psutil

        try:
            children = psutil.Process(os.getpid()).children(recursive=True)
        except psutil.Error:
            return
        for child in children:
            try:
                title = " ".join(child.cmdline())
            except psutil.Error:
                continue
            hwm = _status_kib(child.pid, "VmHWM")
            if hwm is None or not title.startswith("ray::"):
                continue
            entry = self.seen.setdefault(child.pid, {"titles": set(), "hwm_kib": 0})
            entry["titles"].add(title.split(" ")[0])
            entry["hwm_kib"] = max(entry["hwm_kib"], hwm)

    def processes(self, role: str) -> list[int]:
        """High-water marks (KiB) of the processes that carried ``role`` in their title."""
        return [e["hwm_kib"] for e in self.seen.values() if any(role in t for t in e["titles"])]

    def peak_mib(self, role: str) -> float | None:
        marks = self.processes(role)
        return max(marks) / 1024 if marks else None

    def titles(self) -> list[str]:
        return sorted({t for e in self.seen.values() for t in e["titles"]})


def own_peak_mib() -> float:
    """This process's RSS high-water mark."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# ----------------------------------------------------------------------------- inputs


# Ray starts its worker processes at niceness 15 (below its own raylet and GCS), while every baseline
# runs in this driver at niceness 0: on a machine shared with other work that alone would favour the
# baseline. The benchmarks start the workers at the driver's niceness unless told otherwise.
NICENESS_ENV = "RAY_worker_niceness"  # Ray's own spelling (ray_constants.RAY_WORKER_NICENESS)
WORKER_NICENESS = int(os.environ.get(NICENESS_ENV, "0"))


def start_ray(num_cpus: int) -> None:
    """A fresh local cluster of this process's own (never a `ray start` head), no progress bars, its
    workers at ``WORKER_NICENESS``."""
    import logging

    import ray

    os.environ.setdefault("RAY_DATA_DISABLE_PROGRESS_BARS", "1")
    os.environ[NICENESS_ENV] = str(WORKER_NICENESS)  # read by the raylet that ray.init starts
    if ray.is_initialized():
        ray.shutdown()
    # Workers' own log lines (every training step of every run) stay in Ray's session logs.
    ray.init(
        address="local",
        num_cpus=num_cpus,
        include_dashboard=False,
        logging_level=logging.ERROR,
        log_to_driver=False,
    )
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False
    ctx.enable_operator_progress_bars = False
    ctx.print_on_execution_start = False


def real_ssv2_clips() -> list[Path]:
    return sorted(REAL_SSV2_CLIPS.glob("*/*.webm")) if REAL_SSV2_CLIPS.is_dir() else []


def prepared_pairs(work: Path, size: int, clips: int = 12) -> tuple[Path, str]:
    """A ``conla prepare`` output of frame pairs at ``size`` px for the model benchmarks, and where its
    clips came from: the real SSv2 clips in ../shared/data when present (through a manifest), else a
    generated sample of ``clips`` clips. A model's step costs the same on any content; real frames
    keep the decode and JPEG paths honest."""
    from conla.config import build
    from conla.data.config import PrepareConfig
    from conla.data.prepare import prepare

    out = work / f"prepared-{size}"
    real = real_ssv2_clips()
    if real:
        manifest = work / "real-ssv2.csv"
        lines = ["path,instruction,label"] + [
            f"{p},{p.parent.name.replace('task', 'ssv2 class ')},{p.parent.name}" for p in real
        ]
        manifest.write_text("\n".join(lines) + "\n")
        dataset = {"format": "manifest", "manifest": str(manifest), "root": str(REAL_SSV2_CLIPS)}
        pairs = {"size": size, "per_clip": 4, "short_clips": "shrink"}
        source = f"the {len(real)} real SSv2 clips"
    else:
        from conla.data.sample import dataset_section, generate_sample

        sample = work / "sample"
        if not sample.exists():
            generate_sample(sample, clips=clips, seed=0, bridge=False)
        dataset = dataset_section(sample, "ssv2")
        pairs = {"size": size, "per_clip": 4}
        source = f"{clips} generated clips (real data absent)"
    if not (out / "pairs").is_dir():
        cfg = build(
            PrepareConfig,
            {"dataset": dataset, "pairs": pairs, "output": {"dir": str(out)}, "tracking": {"enabled": False}},
        )
        prepare(cfg)
    return out, source


def machine() -> dict[str, Any]:
    """The machine a run came from, for the results file."""
    import platform

    import torch

    info: dict[str, Any] = {
        "cores": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
    }
    try:
        with open("/proc/cpuinfo") as f:
            info["cpu"] = next(
                (line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), ""
            )
        with open("/proc/meminfo") as f:
            info["memory_gib"] = round(int(f.readline().split()[1]) / 2**20, 1)
        info["load_average"] = list(os.getloadavg())
    except (OSError, StopIteration):
        pass
    for name in ("ray", "deepspeed", "spacy", "decord"):
        try:
            info[name] = __import__(name).__version__
        except Exception:  # not installed, or no version
            info[name] = None
    try:
        import torch.cuda

        info["gpu"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except Exception:
        info["gpu"] = None
    return info
