"""Ray job entrypoint of ``conla label-latents`` (same arguments).

Run with:
    ray job submit --working-dir . -- python jobs/label_latents.py -c configs/local/label-latents.yaml \
        data.dir=/data/conla/prepare/ssv2 init.from=/data/conla/stage1/ssv2/export
"""

import sys

from conla.cli import job_main

if __name__ == "__main__":
    sys.exit(job_main("label-latents"))
