"""Ray job entrypoint of ``conla pipeline`` (same arguments).

Run with:
    ray job submit --working-dir . -- python jobs/pipeline.py -c configs/local/pipeline.yaml [key=value ...]
"""

import sys

from conla.cli import job_main

if __name__ == "__main__":
    sys.exit(job_main("pipeline"))
