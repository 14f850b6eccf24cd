"""Ray job entrypoint of ``conla stage3`` (same arguments).

Run with:
    ray job submit --working-dir . -- python jobs/stage3.py -c configs/stage3_7b.yaml data.dir=/data/conla/prepare/bridge output.dir=/data/conla/runs/stage3_7b
"""

import sys

from conla.cli import job_main

if __name__ == "__main__":
    sys.exit(job_main("stage3"))
