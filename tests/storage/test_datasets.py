"""The Bridge raw layout read from a bucket of the real S3 server on 127.0.0.1
(tests/storage/conftest.py), prepared as the same folder is prepared locally."""

from __future__ import annotations

import io
import json
import shutil

import pyarrow.parquet as pq

from conla import storage
from conla.config import build
from conla.data.config import PrepareConfig
from conla.data.prepare import prepare
from tests.storage.bucket import keys, read_object, read_rows


def bridge_config(root: str, out: str) -> PrepareConfig:
    return build(
        PrepareConfig,
        {
            "dataset": {"format": "bridge", "root": root},
            "pairs": {"size": 32, "per_clip": 2},
            "decode": {"workers": 2, "clips_per_task": 2},
            "output": {"dir": out},
            "tracking": {"enabled": False},
        },
    )


def test_the_bridge_layout_in_a_bucket_prepares_to_the_rows_and_rejects_of_the_local_folder(
    ray_cluster, sample_dir, bucket, s3_client, tmp_path
):
    """The Bridge sample with more bad trajectories beside its own (one without policy_out.pkl): no
    lang.txt, a frame missing, a frame that is not a JPEG, a lang.txt that is not UTF-8. Prepared
    from a local folder and from the bucket, the pairs (frames, actions, labels) and the reject
    reasons are the same, the paths aside."""
    local = tmp_path / "bridge"
    shutil.copytree(sample_dir / "bridge", local)
    corrupt = json.loads((local / "corrupt.json").read_text())
    trajs = sorted(
        p.parent for p in local.rglob("lang.txt") if p.parent.relative_to(local).as_posix() not in corrupt
    )
    (trajs[0] / "lang.txt").unlink()
    (trajs[1] / "images0" / "im_3.jpg").unlink()
    (trajs[2] / "images0" / "im_0.jpg").write_bytes(b"not a jpeg")
    (trajs[3] / "lang.txt").write_bytes(b"\xff\xfe move left")
    storage.upload_dir(local, f"{bucket}/bridge")

    here = prepare(bridge_config(str(local), str(tmp_path / "out")))
    there = prepare(bridge_config(f"{bucket}/bridge", f"{bucket}/prepared"))
    assert there.output_dir == f"{bucket}/prepared"

    def comparable(rows: list[dict], root: str) -> list[dict]:
        for r in rows:
            assert r["source"].startswith(root + "/") and r["motion_path"].startswith(root + "/")
        return sorted(
            ({k: v for k, v in r.items() if k not in ("source", "motion_path")} for r in rows),
            key=lambda r: (r["clip_id"], r["pair_index"]),
        )

    local_rows = pq.read_table(here.output_dir / "pairs").to_pylist()
    bucket_rows = read_rows(s3_client, bucket, "prepared/pairs")
    assert len({r["clip_id"] for r in local_rows}) == len(trajs) - 4
    assert comparable(bucket_rows, f"{bucket}/bridge") == comparable(local_rows, str(local))

    local_rejects = pq.read_table(here.output_dir / "rejects.parquet").to_pylist()
    bucket_rejects = pq.read_table(
        io.BytesIO(read_object(s3_client, f"{bucket}/prepared/rejects.parquet"))
    ).to_pylist()
    reasons = {r["clip_id"]: r["reason"].replace(str(local), "ROOT") for r in local_rejects}
    assert {r["clip_id"]: r["reason"].replace(f"{bucket}/bridge", "ROOT") for r in bucket_rejects} == reasons
    assert {r["path"].replace(str(local), "ROOT") for r in local_rejects} == {
        r["path"].replace(f"{bucket}/bridge", "ROOT") for r in bucket_rejects
    }
    bad = [t.relative_to(local).as_posix() for t in trajs[:4]]
    assert reasons[bad[0]] == "lang.txt not found (no instruction)"
    assert reasons[bad[1]].startswith("frames missing in ROOT/") and "im_3.jpg" in reasons[bad[1]]
    assert reasons[bad[2]] == "im_0.jpg is not a readable image"
    assert reasons[bad[3]].startswith("lang.txt is not valid UTF-8")
    assert all("policy_out.pkl not found" in reasons[c] for c in corrupt)
    assert len(reasons) == 4 + len(corrupt)
    summary = json.loads(read_object(s3_client, f"{bucket}/prepared/summary.json"))
    assert (summary["clips_kept"], summary["clips_rejected"]) == (len(trajs) - 4, 4 + len(corrupt))
    assert "prepared/classes.json" in keys(s3_client, bucket, "prepared")
