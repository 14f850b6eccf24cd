"""A real S3-compatible server for the object-storage tests: moto's standalone server, started once
per session as a subprocess on 127.0.0.1 and reached over HTTP (by pyarrow and boto3), never patched
into the process."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import uuid

import pytest

from tests.conftest import S3_ENV, S3_PORT


@pytest.fixture(scope="session")
def s3_server(tmp_path_factory):
    """The server's endpoint URL; while it runs, the environment points at it (the test credentials)."""
    # Its request log goes to a file: a pipe nobody reads fills up and stalls the server.
    log_path = tmp_path_factory.mktemp("s3") / "moto.log"
    log = log_path.open("wb")
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(S3_PORT)],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    deadline = time.monotonic() + 60
    while True:
        try:
            socket.create_connection(("127.0.0.1", S3_PORT), timeout=1).close()
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError(
                    f"moto's S3 server did not start: {proc.stderr.read().decode()[-2000:]}"
                ) from None
            time.sleep(0.2)
    saved = {k: os.environ.get(k) for k in S3_ENV}
    os.environ.update(S3_ENV)
    yield S3_ENV["AWS_ENDPOINT_URL"]
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
    log.close()


@pytest.fixture()
def s3_client(s3_server):
    import boto3

    return boto3.client("s3", endpoint_url=s3_server)


@pytest.fixture()
def bucket(s3_client) -> str:
    """A fresh, empty bucket; its ``s3://`` URI."""
    name = f"conla-{uuid.uuid4().hex[:12]}"
    s3_client.create_bucket(Bucket=name)
    return f"s3://{name}"
