"""Latent action quality without a robot simulator (SPEC "Measuring latent action quality"):
``conla evaluate`` on a stage-1 export and a prepared dataset.

    metrics.py     codebook usage / perplexity, NMI and purity of codes against classes
    probes.py      split by clip, logistic and ridge linear probes
    motion.py      the recorded motion of a sample pair; locating the object; direction of a motion
    data.py        the evaluated subset of a prepared pairs/ Parquet
    encode.py      one pass of the model over it (embeddings, codes, reconstructions)
    transplant.py  the latent-transplant test of Fig. 5
    counterfactual.py  same-motion vs same-scene similarity on a counterfactual set
    scores.py      all numbers from one pass;  report.py  report.md;  plots.py  the PNGs
    evaluate.py    the job: EvaluateConfig -> run_evaluate -> EvalResult
"""

from conla.eval.config import EvaluateConfig
from conla.eval.evaluate import EvalResult, check_evaluate, run_evaluate

__all__ = ["EvalResult", "EvaluateConfig", "check_evaluate", "run_evaluate"]
