"""Helpers of the prepare fault tests: a store that refuses for a while (an HTTP proxy in front of
the test's S3 server), a Ray Data worker killed from outside, and what a prepared folder holds."""

from __future__ import annotations

import http.client
import os
import random
import signal
import threading
import time
from collections import Counter
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import psutil
import pyarrow.parquet as pq

# The prepare config of every fault test (local and bucket): small pairs, two decode workers, two
# clips a task, so a run has several tasks to kill or refuse.
FAULT_CONFIG = {
    "pairs": {"size": 32, "per_clip": 4},
    "decode": {"workers": 2, "clips_per_task": 2},
    "tracking": {"enabled": False},
}


def fault_config(dataset: dict, out: str) -> dict:
    """The fault tests' prepare config (as a mapping) for ``dataset`` written to ``out``."""
    return {**FAULT_CONFIG, "dataset": dataset, "output": {"dir": out}}


SLOW_DOWN = (
    b'<?xml version="1.0" encoding="UTF-8"?>\n<Error><Code>SlowDown</Code>'
    b"<Message>Please reduce your request rate.</Message>"
    b"<RequestId>conla-test</RequestId><HostId>conla-test</HostId></Error>"
)
HOP_HEADERS = {"connection", "keep-alive", "transfer-encoding", "proxy-connection", "te", "upgrade"}


class RefusingProxy:
    """A real HTTP proxy on 127.0.0.1 in front of an S3 server. Once a request whose path contains
    ``trigger`` arrives, and for ``seconds`` after it, a ``share`` of all requests (drawn with a
    fixed seed) is answered ``503 SlowDown`` with S3's XML error body, as a throttling store does;
    everything else, before and after, is passed through unchanged."""

    def __init__(self, upstream: str, share: float, seconds: float, trigger: str = "", seed: int = 0):
        host, _, port = upstream.removeprefix("http://").rstrip("/").partition(":")
        self.upstream = (host, int(port))
        self.share, self.seconds, self.trigger = share, seconds, trigger
        self.random = random.Random(seed)
        self.lock = threading.Lock()
        self.opened: float | None = None
        self.passed: Counter = Counter()  # (method, what) -> requests passed on
        self.refused: Counter = Counter()  # (method, what) -> requests answered 503
        self.server = ThreadingHTTPServer(("127.0.0.1", 0), self._handler())
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}"

    def __enter__(self) -> RefusingProxy:
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self.server.server_close()

    def refuses(self, method: str, path: str) -> bool:
        with self.lock:
            now = time.monotonic()
            if self.opened is None and self.trigger in path:
                self.opened = now
            inside = self.opened is not None and now - self.opened < self.seconds
            refused = inside and self.random.random() < self.share
            (self.refused if refused else self.passed)[(method, kind(path))] += 1
            return refused

    def _handler(self):
        proxy = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args) -> None:  # quiet: the counters say what happened
                pass

            def _body(self) -> bytes:
                if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
                    data = b""
                    while size := int(self.rfile.readline().split(b";")[0], 16):
                        data += self.rfile.read(size)
                        self.rfile.readline()  # the CRLF after a chunk
                    while self.rfile.readline() not in (b"\r\n", b"\n", b""):
                        pass  # trailers, up to the blank line that ends the body
                    return data
                return self.rfile.read(int(self.headers.get("Content-Length") or 0))

            def _forward(self) -> None:
                body = self._body()
                if proxy.refuses(self.command, self.path):
                    self.send_response(503, "Slow Down")
                    self.send_header("Content-Type", "application/xml")
                    self.send_header("Content-Length", str(len(SLOW_DOWN)))
                    self.end_headers()
                    if self.command != "HEAD":
                        self.wfile.write(SLOW_DOWN)
                    return
                headers = {k: v for k, v in self.headers.items() if k.lower() not in HOP_HEADERS}
                if body or self.command in ("PUT", "POST"):
                    headers["Content-Length"] = str(len(body))
                conn = http.client.HTTPConnection(*proxy.upstream, timeout=60)
                try:
                    conn.request(self.command, self.path, body=body or None, headers=headers)
                    resp = conn.getresponse()
                    data = resp.read()
                    self.send_response(resp.status, resp.reason)
                    for key, value in resp.getheaders():
                        if key.lower() not in HOP_HEADERS and key.lower() != "content-length":
                            self.send_header(key, value)
                    length = resp.getheader("Content-Length") if self.command == "HEAD" else None
                    self.send_header("Content-Length", length or str(len(data)))
                    self.end_headers()
                    if self.command != "HEAD":
                        self.wfile.write(data)
                finally:
                    conn.close()

            do_GET = do_PUT = do_POST = do_HEAD = do_DELETE = _forward

        return Handler


def kind(path: str) -> str:
    """What a request is about, for the counters: a video, a pair file, a reject file, other."""
    path = path.split("?", 1)[0]
    if path.endswith((".webm", ".mp4")):
        return "video"
    if "/_pairs.staging/" in path or "/pairs/" in path:
        return "pairs"
    if "/_rejects/" in path:
        return "rejects"
    return "other"


def ray_workers(title: str) -> list[psutil.Process]:
    """Processes below this one (its own Ray cluster's workers) whose title names ``title`` (Ray
    sets a worker's title to ``ray::<task>`` while it runs a task)."""
    found = []
    for proc in psutil.Process(os.getpid()).children(recursive=True):
        try:
            if title in " ".join(proc.cmdline()):
                found.append(proc)
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    return found


def kill_while_running(job, title: str, timeout: float = 120) -> tuple[object, str, float]:
    """Run ``job()`` in a thread, SIGKILL the first Ray worker seen running a task titled ``title``
    (polled every few milliseconds; its title is read again just before the kill, so the kill lands
    inside that task), and wait for ``job`` to finish. The job's result, the victim's title, and
    the seconds from the kill to the end."""
    result: dict = {}

    def target() -> None:
        try:
            result["value"] = job()
        except BaseException as err:  # handed to the test below
            result["error"] = err

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    victim, killed_at = None, None
    while thread.is_alive() and victim is None:
        for proc in ray_workers(title):
            try:
                seen = " ".join(proc.cmdline()).strip()
                if title in seen:
                    proc.send_signal(signal.SIGKILL)  # from outside: the task sees nothing coming
                    victim, killed_at = seen, time.monotonic()
                    break
            except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                continue
        time.sleep(0.005)
    thread.join(timeout=timeout)
    assert not thread.is_alive(), f"prepare did not finish within {timeout:.0f} s of the kill"
    if "error" in result:
        raise result["error"]
    assert victim is not None, f"no Ray worker was seen running {title!r}: nothing was killed"
    return result["value"], victim, time.monotonic() - killed_at


PLACES = ("source", "motion_path")  # where a clip's files were read: only their names are compared


def pair_rows(files: list) -> list[tuple]:
    """Every pair row of these Parquet files (paths or open files) as a tuple of its columns, with
    the local path or bucket URI of a clip's files reduced to their names, sorted: duplicates stay
    visible."""
    rows = []
    for f in files:
        table = pq.ParquetFile(f).read()  # a half-written file fails here
        for r in table.to_pylist():
            r.update({c: r[c].rsplit("/", 1)[-1] for c in PLACES if r.get(c)})
            rows.append(tuple(r[c] for c in sorted(r)))
    return sorted(rows, key=lambda r: repr(r))


def reject_rows(table) -> list[tuple]:
    return sorted((r["clip_id"], r["stage"], r["reason"]) for r in table.to_pylist())


def local_outputs(out: Path) -> tuple[list[tuple], list[tuple]]:
    """The pair rows and reject rows of a local prepared folder, after checking that ``pairs/`` holds
    only Parquet files and that nothing of the run is left beside it."""
    names = sorted(p.name for p in (out / "pairs").iterdir())
    assert names and all(n.endswith(".parquet") and not n.startswith(".") for n in names), names
    assert not (out / "_pairs.staging").exists() and not (out / "_rejects").exists()
    rows = pair_rows(sorted((out / "pairs").iterdir()))
    return rows, reject_rows(pq.read_table(out / "rejects.parquet"))
