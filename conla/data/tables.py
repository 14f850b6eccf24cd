"""The tables the jobs hand each other, declared once: schemas, folders, reader checks, datasets.

- The pairs table, ``<dir>/pairs/*.parquet`` (:data:`PAIR_SCHEMA`), with ``<dir>/classes.json``: what
  ``conla prepare`` writes and stage 1, ``conla label-latents``, ``conla evaluate`` and stage 3 read.
- The trajectory/action rows: the pairs table's ``action`` column, the 7-D robot action taken at
  ``index_t`` (xyz delta, rpy delta, gripper), null for datasets without actions; stage 3 trains on it.
- The latents table, ``<dir>/latents/*.parquet`` (:func:`latents_schema`), with ``<dir>/summary.json``
  (the code histograms): what ``conla label-latents`` writes and stage 2 reads.

The columns a reader needs are named here as subsets of the schema (:func:`pair_columns`), so a
renamed column fails at import rather than in a job. How the frame columns decode is in
:mod:`conla.data.frames`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from conla import storage
from conla.config import ConfigError

PAIRS_DIR = "pairs"
CLASSES_FILE = "classes.json"
PAIR_SCHEMA = pa.schema(
    [
        ("clip_id", pa.string()),
        ("dataset", pa.string()),
        ("source", pa.string()),
        ("pair_index", pa.int32()),
        ("index_t", pa.int32()),
        ("index_tk", pa.int32()),
        ("interval", pa.int32()),
        ("num_frames", pa.int32()),
        ("frame_t", pa.binary()),
        ("frame_tk", pa.binary()),
        ("height", pa.int32()),
        ("width", pa.int32()),
        ("encoding", pa.string()),
        ("class_id", pa.int32()),
        ("class_name", pa.string()),
        ("instruction", pa.string()),
        ("action", pa.list_(pa.float64())),
        ("motion_path", pa.string()),
    ]
)
ACTION_COLUMN = "action"
ACTION_DIMS = 7

LATENTS_DIR = "latents"
LATENT_COLUMN = "latent"  # the 4 token ids of a pair
LATENTS_SUMMARY_FILE = "summary.json"

# What decoding a stored frame needs beside its bytes.
DECODE_COLUMNS = ("height", "width", "encoding")


def pair_columns(*names: str) -> list[str]:
    """``names``, each a column of the pairs table, in the table's order."""
    unknown = set(names) - set(PAIR_SCHEMA.names)
    if unknown:
        raise KeyError(f"not pairs-table columns: {', '.join(sorted(unknown))}")
    return [n for n in PAIR_SCHEMA.names if n in names]


STAGE1_COLUMNS = pair_columns("frame_t", "frame_tk", *DECODE_COLUMNS, "class_id")
POLICY_COLUMNS = pair_columns("clip_id", "frame_t", *DECODE_COLUMNS, "instruction")  # plus the target
EVAL_META_COLUMNS = pair_columns(
    "clip_id", "index_t", "index_tk", "class_id", "class_name", ACTION_COLUMN, "motion_path"
)
EVAL_FRAME_COLUMNS = pair_columns("frame_t", "frame_tk", *DECODE_COLUMNS)
# The pair columns the latents table keeps (the current frame only: stage 2 conditions on O_t).
LATENT_KEPT_COLUMNS = pair_columns(
    "clip_id",
    "dataset",
    "index_t",
    "index_tk",
    "frame_t",
    *DECODE_COLUMNS,
    "class_id",
    "class_name",
    "instruction",
    ACTION_COLUMN,
)


def latents_schema(with_actions: bool = True) -> pa.Schema:
    """The kept pair columns with their pairs-table types, then ``latent`` as ``list<int64>`` (plain,
    not Ray's tensor extension type, so ``datasets`` reads it too). The columns are written as Arrow
    infers them from the pairs, so for pairs without actions the ``action`` column is of type null."""
    fields = [PAIR_SCHEMA.field(n) for n in LATENT_KEPT_COLUMNS]
    if not with_actions:
        fields = [pa.field(ACTION_COLUMN, pa.null()) if f.name == ACTION_COLUMN else f for f in fields]
    return pa.schema([*fields, (LATENT_COLUMN, pa.list_(pa.int64()))])


def table_folder(data_dir: str, sub: str, made_by: str) -> Path | str:
    """``<data_dir>/<sub>`` when it holds Parquet files (a Path, or a URI string for an object
    store); a ConfigError naming the job that writes it otherwise."""
    if not data_dir:
        raise ConfigError(
            f"data.dir: {data_dir!r} holds no {sub}/*.parquet; give the output folder of `{made_by}`"
        )
    storage.check(data_dir, "data.dir")
    where = storage.join(data_dir, sub)
    if not storage.list_files(where, ".parquet"):
        raise ConfigError(
            f"data.dir: {data_dir!r} holds no {sub}/*.parquet; give the output folder of `{made_by}`"
        )
    return where if storage.is_remote(where) else Path(where)


def parquet_files(folder: Path | str) -> list:
    """The Parquet files of a table folder, sorted, as what ``pyarrow.parquet`` opens: paths, or
    open files for an object store."""
    files = storage.list_files(folder, ".parquet")
    if not storage.is_remote(folder):
        return [Path(f) for f in files]
    return [storage.open_input(f) for f in files]


def pairs_path(data_dir: str) -> Path | str:
    return table_folder(data_dir, PAIRS_DIR, "conla prepare")


def latents_path(data_dir: str) -> Path | str:
    return table_folder(data_dir, LATENTS_DIR, "conla label-latents")


def describe_pairs(data_dir: str) -> dict[str, Any]:
    """Frame size, pair count and classes of a prepared dataset, read from metadata (no decoding)."""
    path = pairs_path(data_dir)
    files = parquet_files(path)
    rows = sum(pq.ParquetFile(f).metadata.num_rows for f in files)
    first = next(
        (pq.read_table(f, columns=["height", "width"]) for f in files if pq.ParquetFile(f).metadata.num_rows),
        None,
    )
    if first is None or rows == 0:
        raise ConfigError(f"data.dir: {data_dir!r} has no pairs (the prepare job kept no clip)")
    classes_file = storage.join(data_dir, CLASSES_FILE)
    classes = (
        json.loads(storage.read_text(classes_file))
        if storage.exists(classes_file)
        else {"num_classes": 0, "classes": []}
    )
    return {
        "pairs": rows,
        "size": int(first.column("height")[0].as_py()),
        "num_classes": classes["num_classes"],
        "classes": classes,
    }


def read_column(path: Path | str, column: str) -> list:
    """One column of every Parquet file in ``path``, in file order; a ConfigError when it has none."""
    files = parquet_files(path)
    names = pq.ParquetFile(files[0]).schema_arrow.names
    if column not in names:
        raise ConfigError(f"data.dir: {path} has no {column!r} column (columns: {', '.join(names)})")
    return [v for f in files for v in pq.read_table(f, columns=[column]).column(column).to_pylist()]


def read_parquet_blocks(path: str, columns: list[str] | None = None):
    """A folder of Parquet files as a Ray dataset of at least a block per file, so that every worker of
    a pool (the labeling actors, the Train workers' split) gets work.

    Ray 2.60's and 2.61's Parquet reader (``DataContext.use_datasource_v2``) packs files into blocks of
    up to 128 MiB and ignores ``override_num_blocks``: a folder of 76 MB (1,152 pairs at 128 px) became
    one block, so one latent-labeling actor of two did everything (31 s vs 15 s for a plain loop, 2
    cores). Streaming ``repartition`` after it gave 23 s and it starts footer-reading actors on every
    read; the file-per-task reader (V1) gives about two blocks per file: 20 s. The flag is read when
    the dataset is created, so it is switched for this call only.
    """
    import ray

    ctx = ray.data.DataContext.get_current()
    previous = ctx.use_datasource_v2
    ctx.use_datasource_v2 = False
    try:
        return ray.data.read_parquet(
            storage.resolve(path)[1] if storage.is_remote(path) else path,
            columns=columns,
            filesystem=storage.filesystem(path),
        )
    finally:
        ctx.use_datasource_v2 = previous


def quiet(ds):
    """No progress bars for a dataset that feeds training (each epoch of each worker's shard would
    print its own, flooding the logs); the job's own log lines report progress."""
    ds.context.enable_progress_bars = False
    ds.context.enable_operator_progress_bars = False
    return ds


def pairs_dataset(data_dir: str):
    """Stage 1's input: the pairs as a Ray dataset of :func:`conla.data.frames.decode_pairs` batches."""
    from conla.data.frames import decode_pairs

    ds = read_parquet_blocks(str(pairs_path(data_dir)), columns=STAGE1_COLUMNS)
    return quiet(ds.map_batches(decode_pairs, batch_format="numpy", batch_size=64))
