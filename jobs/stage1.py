"""Ray job entrypoint of ``conla stage1`` (same arguments).

Run with:
    ray job submit --working-dir . -- python jobs/stage1.py -c configs/stage1_ssv2.yaml data.dir=/data/conla/prepare/ssv2 output.dir=/data/conla/runs/stage1_ssv2
"""

import sys

from conla.cli import job_main

if __name__ == "__main__":
    sys.exit(job_main("stage1"))
