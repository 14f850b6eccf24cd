"""Ray job entrypoint of ``conla sim-demos`` (same arguments).

Run with:
    ray job submit --working-dir . -- python jobs/sim_demos.py -c configs/local/sim-demos_pickcube.yaml \
        output.dir=/data/conla/sim_demos/pickcube
"""

import sys

from conla.cli import job_main

if __name__ == "__main__":
    sys.exit(job_main("sim-demos"))
