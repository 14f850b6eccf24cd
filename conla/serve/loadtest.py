"""A bounded load test of a running policy endpoint on this machine: a fixed number of requests at
a fixed concurrency (threads, one HTTP session each), which stops by itself when they are answered.

    from conla.serve.loadtest import load_test
    result = load_test("http://127.0.0.1:8000/act", [(frame, "put the spoon in the pot")],
                       requests=200, concurrency=8, expected=[policy.predict_action(frame, "put ...")])
    print(result.describe())   # p50 / p99 latency, throughput, errors, answers equal to in-process

Only loopback URLs are accepted: it is a measurement of this machine's server, not a way to load
someone else's. Needs numpy, OpenCV and requests (no Ray, no torch).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import Counter
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from urllib.parse import urlsplit

import numpy as np

from conla.serve.client import auth_headers, encode_image
from conla.serve.config import is_loopback


@dataclasses.dataclass
class LoadResult:
    requests: int
    concurrency: int
    seconds: float  # wall time of the timed requests
    p50_ms: float  # client-side round trip, from send to parsed answer
    p99_ms: float
    throughput: float  # answered requests per second
    errors: int  # non-200 answers, timeouts, connection errors
    statuses: dict[str, int]  # answers by status ("error" for no answer)
    equal: bool | None  # every answer equals the expected (in-process) action; None: nothing expected
    mismatches: int

    def describe(self) -> str:
        same = {
            True: "all equal to in-process",
            False: f"{self.mismatches} differ from in-process",
            None: "-",
        }
        return (
            f"{self.requests} requests at concurrency {self.concurrency}: p50 {self.p50_ms:.1f} ms, "
            f"p99 {self.p99_ms:.1f} ms, {self.throughput:.1f} req/s, {self.errors} errors, answers {same[self.equal]}"
        )


def load_test(
    url: str,
    cases: Sequence[tuple[np.ndarray, str]],
    requests: int = 200,
    concurrency: int = 8,
    expected: Sequence[np.ndarray] | None = None,
    api_key: str | None = None,
    timeout: float = 60.0,
    warmup: int | None = None,
    atol: float = 1e-6,
) -> LoadResult:
    """Send ``requests`` POSTs to ``url``, request i carrying ``cases[i % len(cases)]`` (an RGB frame
    and an instruction), ``concurrency`` in flight at a time, after ``warmup`` untimed ones (default:
    ``concurrency``). ``expected[k]``: the action ``cases[k]`` must get (within ``atol``)."""
    import requests as http

    host = urlsplit(url).hostname or ""
    if not is_loopback(host):
        raise ValueError(
            f"load_test runs against this machine only (127.0.0.1, ::1, localhost), not {host!r}"
        )
    if requests < 1 or concurrency < 1 or not cases:
        raise ValueError("requests and concurrency must be >= 1, and cases not empty")
    if expected is not None and len(expected) != len(cases):
        raise ValueError(f"{len(expected)} expected actions for {len(cases)} cases")
    payloads = [{"image": encode_image(image), "instruction": text} for image, text in cases]
    headers = auth_headers(api_key)
    local = threading.local()

    def send(i: int) -> tuple[float, str, list[float] | None]:
        session = getattr(local, "session", None)
        if session is None:
            session = local.session = http.Session()
        t0 = time.perf_counter()
        try:
            response = session.post(url, json=payloads[i % len(payloads)], headers=headers, timeout=timeout)
            action = response.json().get("action") if response.status_code == 200 else None
            status = str(response.status_code)
        except (http.RequestException, ValueError):
            action, status = None, "error"
        return (time.perf_counter() - t0) * 1000.0, status, action

    with ThreadPoolExecutor(max_workers=concurrency) as pool:
        list(pool.map(send, range(concurrency if warmup is None else warmup)))
        t0 = time.perf_counter()
        results = list(pool.map(send, range(requests)))
        seconds = time.perf_counter() - t0
    latencies = np.array([r[0] for r in results])
    statuses = Counter(r[1] for r in results)
    errors = requests - statuses.get("200", 0)
    mismatches, equal = 0, None
    if expected is not None:
        for i, (_, status, action) in enumerate(results):
            want = np.asarray(expected[i % len(cases)], dtype=np.float64)
            if status == "200" and not np.allclose(
                np.asarray(action, dtype=np.float64), want, rtol=0, atol=atol
            ):
                mismatches += 1
        equal = mismatches == 0 and errors == 0
    return LoadResult(
        requests=requests,
        concurrency=concurrency,
        seconds=seconds,
        p50_ms=float(np.percentile(latencies, 50)),
        p99_ms=float(np.percentile(latencies, 99)),
        throughput=statuses.get("200", 0) / seconds,
        errors=errors,
        statuses=dict(sorted(statuses.items())),
        equal=equal,
        mismatches=mismatches,
    )
