"""The tests' own look at a bucket, through boto3 (not through conla's filesystem layer)."""

from __future__ import annotations

import io

import pyarrow.parquet as pq


def keys(s3_client, uri: str, prefix: str = "") -> list[str]:
    """The object keys under ``uri/prefix``, relative to ``uri``."""
    bucket, _, base = uri.removeprefix("s3://").partition("/")
    full = "/".join(p for p in (base, prefix) if p)
    found = []
    for page in s3_client.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=full):
        found += [o["Key"][len(base) :].lstrip("/") for o in page.get("Contents", [])]
    return sorted(found)


def read_object(s3_client, uri: str) -> bytes:
    bucket, _, key = uri.removeprefix("s3://").partition("/")
    return s3_client.get_object(Bucket=bucket, Key=key)["Body"].read()


def read_rows(s3_client, uri: str, prefix: str) -> list[dict]:
    """The rows of every Parquet object under ``uri/prefix``, in key order."""
    return [
        row
        for key in keys(s3_client, uri, prefix)
        if key.endswith(".parquet")
        for row in pq.read_table(io.BytesIO(read_object(s3_client, f"{uri}/{key}"))).to_pylist()
    ]
