"""What the jobs print: the known-harmless messages of Ray, PyTorch, DeepSpeed, transformers and
OpenCV filtered where they arise, in the driver and in every Ray worker, each with its reason.

The CLI calls :func:`quiet_driver` before any job; :func:`conla.ray_utils.ensure_ray` starts Ray
with :func:`ray_runtime_env`, whose ``worker_process_setup_hook`` (:func:`quiet_worker`) applies the
same filters in every worker process. ``conla --verbose`` (or ``CONLA_VERBOSE=1``) skips all of it
and gives Ray's default output back. A message is filtered by the logger that emits it and a piece of
its text, or by warning category and text: anything else, new warnings included, still shows.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import logging
import os
import re
import sys
import warnings
from collections.abc import Iterator

VERBOSE_ENV = "CONLA_VERBOSE"
INTERACTIVE_ENV = "CONLA_INTERACTIVE"  # "1"/"0": override the driver's own sys.stdout.isatty()

# (logger, text the message contains, why it is harmless). Logger filters only see
# records created by that very logger, so each entry names the module that logs it.
QUIET_LOGS: tuple[tuple[str, str, str], ...] = (
    (
        "ray.train.v2._internal.execution.controller.placement_group_cleaner",
        "Failed to query Ray Train Controller actor state",
        "the cleaner of a crashed controller's placement group polls the state API, which a local "
        "cluster started without the dashboard may not answer; it keeps polling, and a local "
        "cluster's placement groups go with it anyway",
    ),
    (
        "ray.data._internal.progress",
        "Progress bars disabled",
        "we turn Ray Data's progress off ourselves when stdout is not a terminal",
    ),
    (
        "ray.data._internal.progress",
        "Progress will be logged because stdout is a non-interactive terminal",
        "the same, for a Ray Data graph started before our setting reached it",
    ),
    (
        "ray.data._internal.execution.streaming_executor",
        "execution finished in",
        "each job's summary gives its rows and seconds",
    ),
    (
        "<ray>/train/v2/_internal/execution/context.py",  # Ray Train names this logger by its file
        "Reporting training result",
        "every rank's INFO line on every checkpoint; the stage summary names the last checkpoint",
    ),
    ("ray.data.dataset", "Data sink ", "each job's summary counts the rows it wrote"),
    (
        "ray.data.dataset",
        "Warning: The Ray cluster currently does not have any available CPUs",
        "a point-in-time check that fires while the previous graph's actors are still handing their "
        "CPUs back; Ray Data says so again if a graph really waits",
    ),
    (
        "ray.data._internal.datasource.parquet_datasource",
        "Estimated parquet",
        "read-size estimates Ray Data makes for itself",
    ),
    (
        "mlflow.store.db.utils",
        "Creating initial MLflow database tables",
        "a new SQLite store being set up; the summaries say where it is",
    ),
    ("mlflow.store.db.utils", "Updating database tables", "the same"),
    (
        "DeepSpeed",
        "Setting accelerator to CPU",
        "the driver reads checkpoints without a GPU; the workers get DS_ACCELERATOR from the config",
    ),
)

# (category, regex matching the start of the message, why it is harmless).
QUIET_WARNINGS: tuple[tuple[type[Warning], str, str], ...] = (
    (
        FutureWarning,
        r"`torch\.distributed\.(all_gather_into_tensor|reduce_scatter_tensor)` is deprecated",
        "DeepSpeed's ZeRO calls them, not our code; torch 2.13 still runs them",
    ),
    (
        DeprecationWarning,  # Ray's RayDeprecationWarning subclasses it
        r"`ExecutionOptions\.exclude_resources` is deprecated",
        "Ray Train's own DatasetManager sets it",
    ),
    (
        UserWarning,
        r"Failed to find system libvulkan\. Fallback to SAPIEN builtin libvulkan",
        "SAPIEN's own Vulkan loader is the one we use: the driver is VK_ICD_FILENAMES's (conla/sim/vulkan.py)",
    ),
)

# Lines Python code prints to stdout/stderr, dropped by :func:`drop_lines` where that code is called.
DEEPSPEED_INIT_LINES = (
    # comm/torch.py prints it on every rank whenever the op loads (it is built once, then cached)
    re.compile(r"^DeepSpeed \S+ built successfully$"),
)
ZERO_TO_FP32_LINES = (
    # deepspeed.utils.zero_to_fp32 narrates every merge; the stage summary names the export
    re.compile(
        r"^(Processing zero checkpoint|Parsing checkpoint created by|Detected checkpoint of type|"
        r"Reconstructed (Frozen |Trainable )?fp32 state dict|Loading checkpoint shards|"
        r"Gathering sharded weights)"
    ),
)


def verbose() -> bool:
    return os.environ.get(VERBOSE_ENV) == "1"


def set_verbose(on: bool) -> None:
    """``--verbose``: this process and what it starts see no filters."""
    if on:
        os.environ[VERBOSE_ENV] = "1"


def interactive() -> bool:
    """Whether the person reads this driver's output on a terminal (Ray workers never are: decide
    here and pass it on)."""
    forced = os.environ.get(INTERACTIVE_ENV)
    if forced in ("0", "1"):
        return forced == "1"
    return sys.stdout.isatty()


class _DropMessages(logging.Filter):
    def __init__(self, texts: list[str]):
        super().__init__()
        self.texts = texts

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(t in message for t in self.texts)


def _install_filters() -> None:
    by_logger: dict[str, list[str]] = {}
    for name, text, _ in QUIET_LOGS:
        by_logger.setdefault(name, []).append(text)
    for name, texts in by_logger.items():
        if name.startswith("<ray>/"):
            # Where Ray is installed, without importing it (a command that fails its checks never does).
            ray_dir = importlib.util.find_spec("ray").submodule_search_locations[0]
            name = os.path.join(ray_dir, name.removeprefix("<ray>/"))
        logger = logging.getLogger(name)
        if not any(isinstance(f, _DropMessages) for f in logger.filters):
            logger.addFilter(_DropMessages(texts))
    for category, pattern, _ in QUIET_WARNINGS:
        warnings.filterwarnings("ignore", message=pattern, category=category)


def quiet_driver() -> None:
    """The filters in this process, plus the settings Ray reads from the environment when it starts
    workers (Ray Train passes them on to its controller and workers). A no-op with ``--verbose``."""
    if verbose():
        return
    _install_filters()
    # Ray Train's print patch logs each print() of a worker through its console handler, and also
    # prints it when sys.stdout is not sys.__stdout__ (in Train workers it was not): every training
    # line came out twice. Without the patch a worker's print goes to its stdout, forwarded once.
    os.environ.setdefault("RAY_TRAIN_ENABLE_PRINT_PATCH", "0")
    if not interactive():
        # transformers' and huggingface_hub's tqdm bars (loading and writing a few tiny shards) are
        # carriage-return garbage in a log file.
        os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")


def quiet_worker() -> None:
    """Ray's ``worker_process_setup_hook``: the driver's filters in a worker process."""
    if verbose():
        return
    _install_filters()
    # The state API of a worker finds "the" local cluster by looking in /tmp/ray; with two clusters on
    # one machine it raises instead (a traceback from the placement group cleaner): name ours.
    try:
        import ray

        os.environ.setdefault("RAY_ADDRESS", ray.get_runtime_context().gcs_address)
    except Exception:  # never fail a worker's start over its logs
        pass


def worker_env() -> dict[str, str]:
    """Env vars the driver's :func:`quiet_driver` set that the workers should see too."""
    keys = ("RAY_TRAIN_ENABLE_PRINT_PATCH", "HF_HUB_DISABLE_PROGRESS_BARS", VERBOSE_ENV)
    return {k: os.environ[k] for k in keys if k in os.environ}


def train_log_level() -> str:
    """Ray Train's own console level: its INFO lines (resources requested, worker group started,
    every checkpoint reported on every rank) say nothing our progress lines and summaries do not."""
    return "INFO" if verbose() else "WARNING"


class _LineFilter(io.TextIOBase):
    """A text stream that forwards whole lines to ``target`` except those matching ``patterns``. A
    progress bar's redraw (``"\\r"`` then the bar) counts as a line of its own."""

    def __init__(self, target, patterns):
        self.target, self.patterns, self.pending = target, patterns, ""

    def writable(self) -> bool:
        return True

    def _forward(self, piece: str) -> None:
        if piece and not any(p.search(piece.strip()) for p in self.patterns):
            self.target.write(piece)

    def write(self, text: str) -> int:
        self.pending += text
        *pieces, self.pending = re.split(r"(?<=\n)|(?=\r)", self.pending)
        for piece in pieces:
            self._forward(piece)
        return len(text)

    def flush(self) -> None:
        self.target.flush()  # a piece still open waits for its end: it may be a bar to drop

    def finish(self) -> None:
        self._forward(self.pending)
        self.pending = ""
        self.target.flush()

    def isatty(self) -> bool:
        return False


@contextlib.contextmanager
def drop_lines(*patterns: re.Pattern) -> Iterator[None]:
    """Drop the stdout and stderr lines Python code prints that match ``patterns`` (compiled regexes,
    searched in the stripped line), for the code run inside; other lines pass. A no-op with --verbose."""
    if verbose():
        yield
        return
    out, err = _LineFilter(sys.stdout, patterns), _LineFilter(sys.stderr, patterns)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            yield
    finally:
        out.finish()
        err.finish()


@contextlib.contextmanager
def quiet_native_stderr() -> Iterator[None]:
    """File descriptor 2 to /dev/null for the code inside: for messages C libraries print themselves
    (OpenCV's FFmpeg backend on every WebM writer it opens). Keep it around single calls."""
    if verbose():
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
