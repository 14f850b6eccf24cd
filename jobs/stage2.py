"""Ray job entrypoint of ``conla stage2`` (same arguments).

Run with:
    ray job submit --working-dir . -- python jobs/stage2.py -c configs/stage2_7b.yaml data.dir=/data/conla/latents/ssv2 output.dir=/data/conla/runs/stage2_7b
"""

import sys

from conla.cli import job_main

if __name__ == "__main__":
    sys.exit(job_main("stage2"))
