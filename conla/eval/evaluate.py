"""``conla evaluate``: how good the latent actions of a stage-1 export are, without a robot simulator.

Run with:
    conla evaluate -c configs/local/evaluate.yaml [init.from=outputs/stage1/export data.dir=outputs/prepare]

The measurements of SPEC "Measuring latent action quality": codebook usage, NMI / purity of the codes
against the action classes, linear probes (class from Z_a and Z_v; recorded motion and robot actions
from the codes), the latent-transplant test of Fig. 5 and the t-SNE of Fig. 6, with reconstruction
grids and two baselines (mean colour, reversed-pair codes); on a counterfactual set also the
similarity of same-motion against same-scene pairs (conla/eval/counterfactual.py). It is an analysis
job over at most ``data.max_pairs`` pairs: the driver runs the model with plain batched torch
(``device``: the GPU when there is one), no Ray. Everything is checked before any work;
the outputs are ``metrics.json``, ``report.md`` and PNG pictures in ``output.dir``, logged with the
resolved config to one MLflow run.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from conla import storage
from conla.config import ConfigError
from conla.eval.config import EvaluateConfig
from conla.job import Job, JobContext, run_job
from conla.tracking import Run

PICTURES = {
    "tsne": "t-SNE of latent actions (Fig. 6)",
    "transplant": "Latent transplant (Fig. 5)",
    "reconstruction": "Reconstructions: O_t | O_t+k | prediction",
    "codebook": "Codebook usage",
    "codes_by_class": "Codes by class",
}


@dataclass
class EvalResult:
    output_dir: Path | str  # the object-store URI of output.dir when it is one
    metrics: dict[str, Any]
    files: list[Path | str]
    run: str

    def describe(self) -> str:
        m = self.metrics
        cb, pr, tr, rec = m["codebook"], m["probes"], m["transplant"], m["reconstruction"]
        rev = rec["reverse_code_agreement"]
        cl = m["clustering"].get("sequence", {})

        def acc(p: dict) -> str:
            return (
                f"{p['test_accuracy']:.2f} (chance {p['chance']:.2f})" if "test_accuracy" in p else "skipped"
            )

        transplant = (
            f"{tr['accuracy']:.2f} of {tr['n']} (chance {tr['chance_uniform']:.2f})"
            if tr.get("n")
            else "not measured"
        )
        lines = [
            f"evaluated {m['data']['pairs']} pairs of {m['data']['dir']} with {m['export']['path']} -> {self.output_dir}",
            f"  codebook usage {cb['usage']:.2f}, perplexity {cb['perplexity']:.2f} of {cb['codebook_size']}, "
            f"{cb['distinct_sequences']} distinct sequences",
        ]
        if cl:
            lines.append(
                f"  codes vs classes: NMI {cl['nmi']:.3f} (shuffled {cl['nmi_shuffled']:.3f}), "
                f"purity {cl['purity']:.3f} (shuffled {cl['purity_shuffled']:.3f})"
            )
        lines += [
            f"  class probe: Z_a {acc(pr['class_from_z_a'])}, Z_v {acc(pr['class_from_z_v'])}, "
            f"codes {acc(pr['class_from_codes'])}",
            f"  transplant direction match {transplant}; reconstruction MSE {rec['mse']:.4f} "
            f"(copy O_t {rec['copy_mse']:.4f}, in O_t+k's light {rec['copy_light_mse']:.4f}, "
            f"mean colour {rec['mean_colour_mse']:.4f}, "
            f"from another clip's latent {rec['shuffled_latent_mse']:.4f})",
            f"  reverse code agreement {_num(rev['sequence'])} (chance {_num(rev['sequence_chance'])})",
            f"  counterfactual {_counterfactual_line(m['counterfactual'])}",
            f"  report {storage.join(self.output_dir, 'report.md')}",
            f"  {self.run}",
        ]
        return "\n".join(lines)


def _num(value: float | None, signed: bool = False) -> str:
    return "n/a" if value is None else f"{value:+.2f}" if signed else f"{value:.2f}"


def _counterfactual_line(cf: dict[str, Any]) -> str:
    """Cosine same motion / same scene and the difference per embedding; identical codes."""
    if "skipped" in cf:
        return f"skipped: {cf['skipped']}"
    parts = []
    for key, name in (("z_a", "Z_a"), ("z_v", "Z_v"), ("codes", "codes")):
        s = cf[key]
        if "skipped" not in s:
            parts.append(
                f"{name} {_num(s['same_motion_other_scene'])} / {_num(s['same_scene_other_motion'])} "
                f"({_num(s['difference'], signed=True)})"
            )
    ident = cf["codes"]["identical"]
    return (
        "cosine same motion / same scene: " + ", ".join(parts) + "; identical codes "
        f"{_num(ident['same_motion_other_scene'])} / {_num(ident['same_scene_other_motion'])}"
    )


def check_evaluate(cfg: EvaluateConfig) -> dict[str, Any]:
    """Every check that needs no model run: the export's kind, the data, the sizes, the output, the device."""
    import torch

    from conla.data.tables import describe_pairs
    from conla.models.io import LEGACY_FILE, WEIGHTS_FILE, ExportError, read_lam

    if not cfg.init.from_:
        raise ConfigError("init.from: give the stage-1 export folder (<stage1 output.dir>/export)")
    folder = Path(cfg.init.from_)
    weights = (folder / WEIGHTS_FILE, folder / LEGACY_FILE)
    if (folder / "policy.json").is_file() and not any(file.is_file() for file in weights):
        raise ConfigError(
            f"init.from: {folder} is a policy export (policy.json); evaluate takes the stage-1 latent "
            "action model export (<stage1 output.dir>/export)"
        )
    try:
        payload = read_lam(folder)
    except ExportError as err:
        raise ConfigError(f"init.from: {err}") from None
    info = describe_pairs(cfg.data.dir)
    lam = payload["config"]
    if info["size"] != lam["image_size"]:
        raise ConfigError(
            f"data.dir holds {info['size']} px pairs but the stage-1 model takes {lam['image_size']} px; "
            f"prepare with pairs.size={lam['image_size']}"
        )
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device: cuda was asked for but torch sees no GPU; use device=auto or device=cpu")
    return {**info, "lam": lam}


def evaluate_body(ctx: JobContext) -> EvalResult:
    import torch

    from conla.eval.data import read_pairs
    from conla.eval.encode import encode_pairs, pair_motions
    from conla.eval.report import render
    from conla.eval.scores import all_scores, numeric_leaves
    from conla.eval.transplant import choose_sources, choose_targets, run_transplant
    from conla.models.io import load_lam

    cfg, info, out, run, t0 = ctx.cfg, ctx.info, ctx.out, ctx.run, ctx.started
    device = torch.device("cuda" if cfg.device != "cpu" and torch.cuda.is_available() else "cpu")
    model = load_lam(cfg.init.from_).to(device)
    lam = info["lam"]
    pairs = read_pairs(cfg.data.dir, cfg.data.max_pairs, cfg.data.seed)
    motions = pair_motions(pairs, info["size"])
    tp = cfg.transplant
    sources = choose_sources(pairs, motions, tp.sources, tp.seed)
    targets = choose_targets(pairs, motions, sources, tp.targets, tp.seed)
    rng = np.random.default_rng(cfg.data.seed)
    shown = sorted(rng.permutation(len(pairs))[: cfg.plots.reconstructions].tolist())
    enc = encode_pairs(
        model, cfg.data.dir, pairs, motions, cfg.data.batch_size, device, set(sources + targets + shown)
    )
    metrics: dict[str, Any] = {
        "data": {
            "dir": cfg.data.dir,
            "pairs_total": pairs.total,
            "pairs": len(pairs),
            "clips": int(len(np.unique(pairs.clip_id))),
            "classes": int(len(np.unique(pairs.class_id[pairs.class_id >= 0]))),
            "with_motion": sum(m is not None for m in motions),
            "with_action": sum(a is not None for a in pairs.action),
        },
        "export": {
            "path": cfg.init.from_,
            **{k: lam[k] for k in ("disentangle", "image_size", "num_tokens", "codebook_size", "width")},
        },
        **all_scores(enc, pairs, lam["codebook_size"], cfg.probes),
    }
    tr = run_transplant(model, enc.frames, motions, sources, targets, device) if sources and targets else None
    metrics["transplant"] = tr.summary if tr else {"skipped": "needs at least two pairs", "n": 0}
    files = _pictures(cfg, out, enc, pairs, motions, tr, shown, metrics)
    metrics["seconds"] = time.perf_counter() - t0
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    (out / "report.md").write_text(render(metrics, {PICTURES[f.stem]: f.name for f in files}))
    files = [out / "metrics.json", out / "report.md", *files]
    run.log_metrics(numeric_leaves({k: v for k, v in metrics.items() if k not in ("data", "export")}))
    run.log_metrics({"data/pairs": len(pairs)})
    for f in files:
        run.log_artifact(f)
    described = run.describe()
    if storage.is_remote(ctx.dest):  # out is the staging folder, uploaded after the body
        files = [storage.join(ctx.dest, f.name) for f in files]
        return EvalResult(ctx.dest, metrics, files, described)
    return EvalResult(out, metrics, files, described)


EVALUATE = Job(
    name="evaluate",
    config=EvaluateConfig,
    check=check_evaluate,
    body=evaluate_body,
    help="latent-action quality: codebook, NMI/purity, probes, transplant, t-SNE",
    # An earlier evaluation's file must not pass for this one's.
    outputs=(*(f"{p}.png" for p in PICTURES), "metrics.json", "report.md"),
    holds="an evaluation",
    ray=False,
)


def run_evaluate(cfg: EvaluateConfig, parent: Run | None = None) -> EvalResult:
    """Evaluate a stage-1 export on a prepared dataset (see the module docstring)."""
    return run_job(EVALUATE, cfg, parent=parent)


def _class_names(pairs) -> dict[int, str]:
    names: dict[int, str] = {}
    for c, n in zip(pairs.class_id.tolist(), pairs.class_name, strict=True):
        if c >= 0 and c not in names:
            names[c] = n or str(c)
    return names


def _pictures(cfg, out, enc, pairs, motions, tr, shown, metrics) -> list[Path]:
    from conla.eval.plots import (
        plot_codebook,
        plot_codes_by_class,
        plot_transplant,
        plot_tsne,
        save_reconstructions,
        stratified_subset,
    )

    names = _class_names(pairs)
    files = []
    lab = np.flatnonzero(pairs.class_id >= 0)
    pc, seed = cfg.plots, cfg.data.seed
    if len(lab) >= 2:
        rows = lab[stratified_subset(pairs.class_id[lab], pc.tsne_per_class, pc.tsne_max_points, seed)]
        panels = {"Z_a (action)": enc.z_a[rows]}
        if enc.z_v is not None:
            panels["Z_v (visual)"] = enc.z_v[rows]
        tsne = plot_tsne(
            panels, pairs.class_id[rows], names, out / "tsne.png", perplexity=pc.perplexity, seed=seed
        )
        files.append(tsne)
    if tr is not None:
        labels = [
            (motions[s].direction + ": " if motions[s] else "") + (pairs.class_name[s] or "")
            for s in tr.sources
        ]
        files.append(
            plot_transplant(
                [enc.frames[s] for s in tr.sources],
                [enc.frames[t][0] for t in tr.targets],
                tr.predictions,
                labels,
                tr.outcomes,
                [motions[s].direction if motions[s] else None for s in tr.sources],
                out / "transplant.png",
            )
        )
    files.append(
        save_reconstructions(
            np.stack([enc.frames[i][0] for i in shown]),
            np.stack([enc.frames[i][1] for i in shown]),
            np.stack([enc.recon[i] for i in shown]),
            out / "reconstruction.png",
        )
    )
    files.append(plot_codebook(metrics["codebook"], out / "codebook.png"))
    if len(lab):
        k = metrics["export"]["codebook_size"]
        files.append(
            plot_codes_by_class(enc.codes[lab], pairs.class_id[lab], names, k, out / "codes_by_class.png")
        )
    return files
