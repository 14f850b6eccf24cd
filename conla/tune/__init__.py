"""Ray Tune sweeps over stage-1 jobs (data fraction, loss weights, the Table 3 ablation)."""

from conla.tune.config import SweepConfig
from conla.tune.sweep import SweepResult, run_sweep

__all__ = ["SweepConfig", "SweepResult", "run_sweep"]
