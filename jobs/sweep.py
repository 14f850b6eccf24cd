"""Ray job entrypoint of ``conla sweep`` (same arguments).

Run with:
    ray job submit --working-dir . -- python jobs/sweep.py -c configs/sweep_data_fraction.yaml stage1.data.dir=/data/conla/prepare/ssv2 output.dir=/data/conla/sweeps/data_fraction
"""

import sys

from conla.cli import job_main

if __name__ == "__main__":
    sys.exit(job_main("sweep"))
