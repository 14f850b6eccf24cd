"""Export an earlier checkpoint of a stage-1 run, as ``conla stage1`` exports its last one.

    python tools/export_checkpoint.py outputs/study/pool/conla-center-p8-seed0 --step 4000
    conla evaluate -c configs/local/evaluate.yaml init.from=outputs/study/pool/conla-center-p8-seed0/export-step4000 ...

RUN is a ``conla stage1`` output folder: its ``export`` gives the model config, its ``ray`` folder the
checkpoints (``checkpoint.every`` apart; Ray Train keeps the last few). The weights of the checkpoint
at ``--step`` (every rank's ZeRO shards merged) go to ``RUN/export-step<N>`` (or ``--out``), a folder
that ``conla evaluate``, ``conla label-latents`` and ``conla.models.io.load_lam`` take like the final
export. With a constant learning rate and the same seeds, the checkpoint at step N of a longer run is
the model a run of N steps ends with, so one run gives the points of a learning curve.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from conla.models.io import LAM_KIND, read_export, save_export
from conla.train.checkpoint import checkpoint_state, consolidated_state_dict


def checkpoints(run: Path) -> dict[int, Path]:
    """The run's checkpoint folders by step."""
    found = {}
    for state in sorted((run / "ray").glob("*/checkpoint_*/state.json")):
        found[int(checkpoint_state(state.parent)["step"])] = state.parent
    return found


def export_checkpoint(run: Path, step: int, out: Path | None = None) -> Path:
    """Write the step-``step`` checkpoint of ``run`` as an export folder; that folder."""
    found = checkpoints(run)
    if step not in found:
        steps = ", ".join(str(s) for s in sorted(found)) or "none"
        raise SystemExit(f"{run}: no checkpoint at step {step} (the run keeps checkpoints at steps: {steps})")
    final = read_export(run / "export", LAM_KIND)
    out = out or run / f"export-step{step}"
    meta = {**final["meta"], "step": step, "checkpoint": str(found[step])}
    save_export(out, LAM_KIND, final["config"], consolidated_state_dict(found[step]), meta)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="a conla stage1 output folder")
    parser.add_argument("--step", type=int, required=True, help="the checkpoint's training step")
    parser.add_argument("--out", type=Path, help="the export folder (default RUN/export-step<N>)")
    args = parser.parse_args(argv)
    if not (args.run / "export").is_dir():
        parser.error(f"{args.run}: not a finished stage-1 run (no export folder)")
    print(export_checkpoint(args.run, args.step, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
