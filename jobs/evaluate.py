"""Ray job entrypoint of ``conla evaluate`` (same arguments).

Run with:
    ray job submit --working-dir . -- python jobs/evaluate.py -c configs/local/evaluate.yaml \
        data.dir=/data/conla/prepare/ssv2 init.from=/data/conla/stage1/ssv2/export
"""

import sys

from conla.cli import job_main

if __name__ == "__main__":
    sys.exit(job_main("evaluate"))
