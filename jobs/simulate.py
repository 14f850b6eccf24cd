"""Ray job entrypoint of ``conla simulate`` (same arguments).

Run with:
    ray job submit --working-dir . -- python jobs/simulate.py -c configs/sim/simpler_bridge.yaml \
        init.from=/data/conla/stage3/bridge/export
"""

import sys

from conla.cli import job_main

if __name__ == "__main__":
    sys.exit(job_main("simulate"))
