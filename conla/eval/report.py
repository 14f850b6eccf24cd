"""``report.md``: the headline numbers of an evaluation next to their reference levels, and the pictures."""

from __future__ import annotations

from typing import Any


def _f(value: Any, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def _probe_row(name: str, what: str, probe: dict[str, Any]) -> str:
    if "skipped" in probe:
        return f"| {name} | skipped: {probe['skipped']} | | {what} |"
    if "test_accuracy" in probe:
        return (
            f"| {name} | accuracy {_f(probe['test_accuracy'])} (train {_f(probe['train_accuracy'])}, "
            f"{probe['n_test']} test pairs) | chance {_f(probe['chance'])} | {what} |"
        )
    return f"| {name} | R² {_f(probe['test_r2'])} ({probe['n_test']} test pairs) | 0 | {what} |"


def _agreement_row(name: str, a: dict[str, Any], what: str) -> str:
    if "skipped" in a or not a.get("n"):
        return f"| {name} | {a.get('skipped', 'no pair with a recorded motion')} | | {what} |"
    return (
        f"| {name} | {_f(a['accuracy'])} of {a['n']} (lost {_f(a['lost'], 2)}, still {_f(a['still'], 2)}) "
        f"| chance {_f(a['chance_uniform'])} / {_f(a['chance_marginal'])} | {what} |"
    )


def _signed(value: float | None) -> str:
    return "n/a" if value is None else f"{value:+.3f}"


def counterfactual_rows(cf: dict[str, Any]) -> list[str]:
    """The rows of the counterfactual measure (:mod:`conla.eval.counterfactual`)."""
    if "skipped" in cf:
        return [f"| counterfactual similarity | skipped: {cf['skipped']} | | |"]
    n = cf["n"]
    rows = []
    wanted = {
        "z_a": ("Z_a", "above 0: follows the motion, as Z_a should"),
        "z_v": ("Z_v", "below 0: follows the scene, as Z_v should"),
        "codes": ("quantized codes", "above 0: the latent stage 2 learns follows the motion"),
    }
    for key, (name, what) in wanted.items():
        s = cf[key]
        if "skipped" in s:
            rows.append(f"| counterfactual {name} | skipped: {s['skipped']} | | |")
            continue
        rows.append(
            f"| counterfactual {name}: cosine same motion / same scene | {_f(s['same_motion_other_scene'])} / "
            f"{_f(s['same_scene_other_motion'])}, difference {_signed(s['difference'])} | unrelated "
            f"{_f(s['other_scene_other_motion'])} | {what} |"
        )
    ident, tokens = cf["codes"]["identical"], cf["codes"]["token_agreement"]
    rows.append(
        f"| counterfactual identical 4-token code: same motion / same scene | "
        f"{_f(ident['same_motion_other_scene'])} / {_f(ident['same_scene_other_motion'])} (tokens "
        f"{_f(tokens['same_motion_other_scene'])} / {_f(tokens['same_scene_other_motion'])}) | unrelated "
        f"{_f(ident['other_scene_other_motion'])} | the same motion in another scene should get the same "
        f"code; {n['same_motion_other_scene']} / {n['same_scene_other_motion']} / "
        f"{n['other_scene_other_motion']} pairs of pairs in {cf['groups']} groups |"
    )
    return rows


def _reverse_row(r: dict[str, Any]) -> str:
    if not r.get("n"):
        return "| reverse code agreement | no pairs | | |"
    return (
        f"| reverse code agreement | {_f(r['sequence'])} (tokens {', '.join(_f(v, 2) for v in r['per_token'])}) "
        f"| chance {_f(r['sequence_chance'])} (tokens {', '.join(_f(v, 2) for v in r['per_token_chance'])}) "
        "| code of (O_t+k, O_t) = code of (O_t, O_t+k); high = the code ignores which way the motion goes |"
    )


def render(metrics: dict[str, Any], pictures: dict[str, str]) -> str:
    d, e, cb = metrics["data"], metrics["export"], metrics["codebook"]
    pr, rec, tr = metrics["probes"], metrics["reconstruction"], metrics["transplant"]
    lines = [
        "# Latent action quality",
        "",
        f"Export `{e['path']}` ({'ConLA split Z_a/Z_v' if e['disentangle'] else 'no split (LAPA)'}, "
        f"{e['num_tokens']} tokens x {e['codebook_size']} codes, {e['image_size']} px) on `{d['dir']}`: "
        f"{d['pairs']} of {d['pairs_total']} pairs, {d['clips']} clips, {d['classes']} classes, "
        f"{d['with_motion']} pairs with a recorded motion, {d['with_action']} with a robot action.",
        "",
        "| measure | value | reference | what it says |",
        "|---|---|---|---|",
        f"| codebook usage | {_f(cb['usage'], 2)} | 1.00 | share of the {cb['codebook_size']} codes that occur |",
        f"| codebook perplexity | {_f(cb['perplexity'], 2)} | {cb['codebook_size']} | effective number of codes in use |",
        f"| distinct sequences | {cb['distinct_sequences']} | {d['pairs']} pairs | latent actions in use |",
    ]
    cl = metrics["clustering"]
    if "skipped" in cl:
        lines.append(f"| NMI / purity | skipped: {cl['skipped']} | | |")
    else:
        s = cl["sequence"]
        lines.append(
            f"| NMI, sequence vs class | {_f(s['nmi'])} (adjusted {_f(s['nmi_adjusted'])}) | shuffled "
            f"{_f(s['nmi_shuffled'])} (adjusted 0) | {s['clusters']} sequences against {s['classes']} classes |"
        )
        lines.append(
            f"| purity, sequence vs class | {_f(s['purity'])} | shuffled {_f(s['purity_shuffled'])} | "
            "share of pairs in a sequence whose majority class is theirs |"
        )
        per = [cl[k] for k in sorted(cl) if k.startswith("position_")]
        lines.append(
            "| NMI per token | "
            + ", ".join(_f(p["nmi"]) for p in per)
            + " | shuffled "
            + ", ".join(_f(p["nmi_shuffled"]) for p in per)
            + " | how much each token position alone says about the class |"
        )
    lines += [
        _probe_row("probe: class from Z_a", "the action half should carry the class", pr["class_from_z_a"]),
        _probe_row(
            "probe: class from Z_v", "the visual half should not (disentanglement)", pr["class_from_z_v"]
        ),
        _probe_row("probe: class from codes", "what stage 2 learns to predict", pr["class_from_codes"]),
        _probe_row(
            "probe: direction from codes", "true motion direction (recorded)", pr["direction_from_codes"]
        ),
        _probe_row(
            "probe: motion from codes", "(dx, dy, log scale) in pixels (recorded)", pr["motion_from_codes"]
        ),
        _probe_row("probe: action from codes", "the robot's 7-D action (Bridge)", pr["action_from_codes"]),
        f"| reconstruction MSE | {_f(rec['mse'], 4)} | copy O_t: {_f(rec['copy_mse'], 4)}; copy O_t in "
        f"O_t+k's light: {_f(rec.get('copy_light_mse'), 4)}; mean colour of O_t+k: "
        f"{_f(rec['mean_colour_mse'], 4)} | below the copy baseline = the decoder predicts change (a "
        "`light` model is given O_t+k's light: compare it with the second copy); below the mean colour "
        "= it draws the image's layout |",
        f"| ... from another clip's latent | {_f(rec['shuffled_latent_mse'], 4)} | own latent: {_f(rec['mse'], 4)} | "
        "about the same = the decoder predicts from O_t alone and ignores the latent action |",
        _reverse_row(rec["reverse_code_agreement"]),
        _agreement_row("locator on true O_t+k", rec["locator"], "how reliable the motion measurement is"),
        _agreement_row(
            "reconstruction direction",
            rec["direction"],
            "the reconstruction moves the object the recorded way",
        ),
        _agreement_row("transplant direction", tr, "the source's motion reappears in other scenes (Fig. 5)"),
    ]
    if tr.get("follows_target_motion") is not None:
        lines.append(
            f"| transplant follows the target | {_f(tr['follows_target_motion'])} | | "
            "high = the decoder ignores the latent and guesses from the target scene |"
        )
    lines += counterfactual_rows(metrics["counterfactual"])
    lines += [
        "",
        "Chance of a direction: 1/6 (uniform) / the agreement independent guesses with the same marginals "
        "would reach. Probes are split by clip (no clip on both sides); R² 0 = predicting the mean. "
        "Counterfactual: pairs at the same (t, t+k) of clips with the same motion in another scene, "
        "the same scene with another motion, or neither (unrelated); difference = same motion - same "
        "scene.",
        "",
    ]
    for title, file in pictures.items():
        lines += [f"## {title}", "", f"![{title}]({file})", ""]
    lines += [f"Seconds: {metrics['seconds']:.1f}.", ""]
    return "\n".join(lines)
