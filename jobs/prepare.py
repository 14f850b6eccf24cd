"""Ray job entrypoint of ``conla prepare`` (same arguments).

Run with:
    ray job submit --working-dir . -- python jobs/prepare.py -c configs/local/prepare.yaml [key=value ...]
"""

import sys

from conla.cli import job_main

if __name__ == "__main__":
    sys.exit(job_main("prepare"))
