"""Ray job entrypoint of ``conla table1`` (same arguments).

Run with:
    ray job submit --working-dir . -- python jobs/table1.py -c configs/study/table1_pickcube.yaml
"""

import sys

from conla.cli import job_main

if __name__ == "__main__":
    sys.exit(job_main("table1"))
