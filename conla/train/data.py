"""The batches a Train worker draws from its dataset shard: random, or class-aware P x K.

The shards come from the datasets built in :mod:`conla.data.tables` (stage 1's pairs) and
:mod:`conla.train.policy_data` (the rows of stages 2 and 3)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np


def class_aware_draw(
    labels: np.ndarray, micro: int, classes_per_batch: int, rng: np.random.Generator
) -> list[np.ndarray]:
    """``len(labels) // micro`` batches of row indices (one rank's micro-batches), each drawn as P x K.

    What a batch holds: ``P' = min(classes_per_batch, classes in labels)`` distinct classes, chosen
    without replacement in proportion to the rows each has left, and ``K = micro // classes_per_batch``
    rows of each (without replacement while the class has rows left in this pass, then sampled again
    with replacement, so a row can repeat); when ``P' < classes_per_batch`` the rest of the batch is
    filled with more rows of the chosen classes. So with ``K >= 2`` every anchor has at least ``K - 1``
    positives in its own rank's micro-batch, hence in the global batch the contrastive losses gather.

    The ranks draw independently (each from its own shard, with its own seed): the global batch of W
    ranks holds between ``P'`` and ``W * P'`` distinct classes, and a class two ranks both drew has
    more positives. With ``K = 1`` positives exist only where ranks happen to draw the same class,
    which nothing guarantees. Pairs of the ``uncertain`` class are drawn like any other class; under
    the default loss they have no positives (``loss.uncertain_as_class``). The batch count depends
    only on the row count, which keeps data-parallel ranks in step."""
    per_class = micro // classes_per_batch
    by_class: dict[int, list[int]] = {}
    for i, c in enumerate(labels.tolist()):
        by_class.setdefault(int(c), []).append(i)
    pools = {c: list(rng.permutation(idx)) for c, idx in by_class.items()}
    names = np.array(sorted(pools))
    batches = []
    for _ in range(len(labels) // micro):
        sizes = np.array([len(pools[c]) for c in names], dtype=float)
        weights = sizes / sizes.sum() if sizes.sum() else np.full(len(names), 1 / len(names))
        take = min(classes_per_batch, len(names))
        chosen = rng.choice(
            names, size=take, replace=False, p=weights if (weights > 0).sum() >= take else None
        )
        rows: list[int] = []
        for c in chosen:
            pool = pools[int(c)]
            for _ in range(per_class):
                rows.append(pool.pop() if pool else int(rng.choice(by_class[int(c)])))
        while len(rows) < micro:  # fewer classes than P: fill from the chosen ones
            rows.append(int(rng.choice(by_class[int(rng.choice(chosen))])))
        batches.append(np.array(rows))
    return batches


def worker_batches(
    shard, micro: int, sampler: str, classes_per_batch: int, buffer_size: int, seed: int
) -> Iterator[dict[str, np.ndarray]]:
    """Endless numpy batches from a Train worker's dataset shard.

    A shard of at most ``buffer_size`` pairs is read once and then sampled from memory, so small
    datasets pay no per-epoch streaming cost. A larger shard is streamed epoch after epoch in chunks
    of ``buffer_size``. Every rank of a ``streaming_split(equal=True)`` shard sees the same number of
    rows, and both samplers yield ``rows // micro`` batches per pass, so ranks cross epoch boundaries
    at the same step (a rank waiting for the next epoch while another waits in an all-reduce hangs).
    """
    rng = np.random.default_rng(seed)
    cached: list[dict[str, np.ndarray]] | None = []
    rows = 0
    got = 0
    for batch in shard.iter_batches(batch_size=micro, batch_format="numpy"):
        cached.append(batch)
        rows += _rows(batch)
        if rows > buffer_size:  # too big to hold: stream this and later epochs chunk by chunk
            for b in _sample(cached, micro, sampler, classes_per_batch, rng):
                got += 1
                yield b
            cached, rows = [], 0
            break
    else:
        if rows < micro:
            raise RuntimeError(
                f"this worker's data shard holds {rows} pairs, fewer than one micro-batch ({micro}); prepare more data or lower optim.batch_size"
            )
        merged = in_content_order(_merge(cached))
        while True:
            yield from _sample([merged], micro, sampler, classes_per_batch, rng)
    while True:  # streaming
        buffer, rows = [], 0
        for batch in shard.iter_batches(batch_size=micro, batch_format="numpy"):
            buffer.append(batch)
            rows += _rows(batch)
            if rows >= buffer_size:
                for b in _sample(buffer, micro, sampler, classes_per_batch, rng):
                    got += 1
                    yield b
                buffer, rows = [], 0
        for b in _sample(buffer, micro, sampler, classes_per_batch, rng):
            got += 1
            yield b
        if got == 0:
            raise RuntimeError(f"this worker's data shard holds fewer than one micro-batch ({micro} pairs)")


def in_content_order(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The rows of ``batch`` sorted by a hash of their contents: the order in which Ray Data delivered
    them varies from run to run, and the seeded draws index into it. With one worker (which holds
    every pair) a rerun with the same seeds then draws the same batches. With several, which pairs
    reach which worker still depends on the order in which the streaming split hands out blocks."""
    import hashlib

    n = _rows(batch)
    keys = [
        hashlib.blake2b(
            b"".join(np.ascontiguousarray(batch[k][i]).tobytes() for k in sorted(batch)), digest_size=16
        ).digest()
        for i in range(n)
    ]
    order = sorted(range(n), key=keys.__getitem__)
    return {k: v[order] for k, v in batch.items()}


def _rows(batch: dict[str, np.ndarray]) -> int:
    return len(next(iter(batch.values())))


def _merge(buffer: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([b[k] for b in buffer]) for k in buffer[0]}


def _sample(
    buffer: list[dict[str, np.ndarray]], micro: int, sampler: str, classes_per_batch: int, rng
) -> Iterator[dict[str, np.ndarray]]:
    """``rows // micro`` batches from the buffered rows: a random permutation, or class-aware draws."""
    if not buffer:
        return
    merged = _merge(buffer) if len(buffer) > 1 else buffer[0]
    n = _rows(merged)
    if sampler == "random":
        order = rng.permutation(n)
        groups = [order[i : i + micro] for i in range(0, n - micro + 1, micro)]
    else:
        groups = class_aware_draw(merged["class_id"], micro, classes_per_batch, rng)
    for idx in groups:
        yield {k: v[idx] for k, v in merged.items()}
