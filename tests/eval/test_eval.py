"""conla evaluate: every metric on a constructed case with a known answer, and the job end to end."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from conla.config import ConfigError, build, load_config
from conla.eval import EvaluateConfig, run_evaluate
from conla.eval.metrics import codebook_stats, codes_vs_classes, nmi, purity, sequence_ids
from conla.eval.motion import Blob, TrueMotion, agreement, classify_motion, locate, true_motion
from conla.eval.plots import embed_2d, stratified_subset
from conla.eval.probes import ProbeError, fit_logistic, group_split, logistic_probe, one_hot, ridge_probe
from conla.eval.transplant import run_transplant

REPO = Path(__file__).resolve().parents[2]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------- codebook and clusters


def test_codebook_usage_and_perplexity():
    uniform = np.tile(np.arange(8), (4, 1)).T  # every code once at every position
    stats = codebook_stats(uniform, 8)
    assert stats["usage"] == 1.0 and stats["perplexity"] == pytest.approx(8.0)
    assert stats["per_position"]["perplexity"] == pytest.approx([8.0] * 4)
    assert stats["distinct_sequences"] == 8
    collapsed = np.full((10, 4), 3)
    stats = codebook_stats(collapsed, 8)
    assert stats["usage"] == 1 / 8 and stats["perplexity"] == pytest.approx(1.0)
    assert stats["distinct_sequences"] == 1 and stats["top_sequences"] == [[[3, 3, 3, 3], 10]]
    two = np.array([[0, 0, 0, 0], [1, 1, 1, 1]] * 5)  # two codes, equally often: perplexity 2
    assert codebook_stats(two, 8)["perplexity"] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="outside"):
        codebook_stats(np.array([[8, 0, 0, 0]]), 8)


def test_nmi_and_purity_known_answers():
    classes = np.repeat(np.arange(6), 500)
    assert nmi(classes, classes) == pytest.approx(1.0) and purity(classes, classes) == 1.0
    renamed = (classes * 7 + 3) % 6  # a relabelling is the same partition
    assert nmi(renamed, classes) == pytest.approx(1.0) and purity(renamed, classes) == 1.0
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 8, len(classes))
    assert nmi(noise, classes) < 0.03
    assert purity(noise, classes) < 0.35
    assert nmi(np.zeros(10), np.arange(10) % 2) == 0.0  # one cluster says nothing
    # By hand: clusters {0,1} hold a,a and {2,3,4} hold a,b,b -> purity (2 + 2) / 5.
    assert purity(np.array([0, 0, 1, 1, 1]), np.array(["a", "a", "a", "b", "b"])) == pytest.approx(0.8)


def test_nmi_matches_scikit_learn():
    metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(1)
    a, b = rng.integers(0, 5, 200), rng.integers(0, 3, 200)
    b[:100] = a[:100] % 3
    assert nmi(a, b) == pytest.approx(metrics.normalized_mutual_info_score(b, a))


def test_codes_vs_classes_per_sequence_and_position():
    rng = np.random.default_rng(0)
    classes = rng.integers(0, 4, 400)
    tokens = rng.integers(0, 2, (400, 4))  # noise over 2 codes: 32 sequences in all
    tokens[:, 1] = classes  # position 1 is the class
    scores = codes_vs_classes(tokens, classes)
    assert scores["position_1"]["nmi"] == pytest.approx(1.0) and scores["position_1"]["purity"] == 1.0
    assert scores["position_1"]["nmi_adjusted"] == pytest.approx(1.0, abs=0.01)
    assert scores["position_0"]["nmi"] < 0.03 and abs(scores["position_0"]["nmi_adjusted"]) < 0.02
    assert scores["sequence"]["purity"] == 1.0 and scores["sequence"]["purity_shuffled"] < 0.5
    assert scores["sequence"]["nmi_adjusted"] > 0.5
    assert len(np.unique(sequence_ids(tokens))) == scores["sequence"]["clusters"] == 32


def test_many_singleton_sequences_look_pure_even_for_shuffled_classes():
    rng = np.random.default_rng(0)
    classes = rng.integers(0, 4, 400)
    tokens = rng.integers(0, 8, (400, 4))  # ~370 distinct sequences, nearly all singletons
    s = codes_vs_classes(tokens, classes)["sequence"]
    assert s["purity"] > 0.9 and s["purity_shuffled"] > 0.9  # purity alone would mislead here
    assert abs(s["nmi_adjusted"]) < 0.1  # the adjusted NMI does not


# ----------------------------------------------------------------------------- probes


def test_group_split_keeps_clips_whole_and_every_class_on_both_sides():
    clips = np.repeat(np.arange(30), 4).astype(str)
    classes = np.repeat(np.arange(30) % 5, 4)
    train, test = group_split(clips, classes, 0.3, seed=0)
    assert set(clips[train]).isdisjoint(clips[test])
    assert len(train) + len(test) == len(clips)
    assert set(classes[train]) == set(classes[test]) == set(range(5))
    again = group_split(clips, classes, 0.3, seed=0)
    assert np.array_equal(again[1], test)
    assert not np.array_equal(group_split(clips, classes, 0.3, seed=1)[1], test)
    with pytest.raises(ProbeError, match="at least 2 clips"):
        group_split(np.zeros(5), None)


def test_logistic_probe_reads_a_linear_signal_and_not_noise():
    rng = np.random.default_rng(0)
    n, classes = 400, 4
    y = rng.integers(0, classes, n)
    clips = np.arange(n) // 2
    train, test = group_split(clips, y, 0.3, seed=0)
    signal = rng.normal(size=(n, 32))
    signal[:, :classes] += 4 * np.eye(classes)[y]
    good = logistic_probe(signal, y, train, test)
    assert good["test_accuracy"] > 0.95 and good["chance"] < 0.4
    noise = logistic_probe(rng.normal(size=(n, 32)), y, train, test)
    assert abs(noise["test_accuracy"] - 1 / classes) < 0.12
    # More features than training rows (Z_a is tokens x width) need no reduction first: the probe's
    # accuracy is that of the direct fit in all features.
    wide = np.hstack([signal, rng.normal(size=(n, 400))])
    assert wide.shape[1] > len(train)
    direct = (fit_logistic(wide[train], y[train], l2=1e-3, epochs=300).predict(wide[test]) == y[test]).mean()
    assert logistic_probe(wide, y, train, test)["test_accuracy"] == pytest.approx(direct, abs=0.02)


@pytest.mark.parametrize("classes", [2, 4])
def test_logistic_fit_minimises_mean_cross_entropy_plus_l2_times_squared_weights(classes):
    rng = np.random.default_rng(0)
    n, l2 = 300, 1e-2
    y = rng.integers(0, classes, n)
    x = rng.normal(size=(n, 8)) + np.eye(8)[y]
    model = fit_logistic(x, y, l2=l2, epochs=1000)
    scaler, fit = model.steps[0][1], model.steps[-1][1]
    feats = scaler.transform(x)
    if classes == 2:  # one weight vector w stands for the softmax weights (w / 2, -w / 2)
        w = np.vstack([-fit.coef_, fit.coef_]) / 2
        b = np.concatenate([-fit.intercept_, fit.intercept_]) / 2
    else:
        w, b = fit.coef_, fit.intercept_
    logits = feats @ w.T + b
    p = np.exp(logits - logits.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    residual = p - np.eye(classes)[y]
    # The gradient of the documented objective vanishes at the fit: weights and (unpenalised) bias.
    assert np.abs(feats.T @ residual / n + 2 * l2 * w.T).max() < 1e-4
    assert np.abs(residual.mean(0)).max() < 1e-4


def test_ridge_probe_r2_near_one_on_a_linear_target_and_near_zero_on_noise():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 10))
    y = np.stack([x @ rng.normal(size=10), 2 * x[:, 0] - x[:, 1]], 1)
    train, test = np.arange(200), np.arange(200, 300)
    assert ridge_probe(x, y, train, test, l2=1.0)["test_r2"] > 0.98
    r2 = ridge_probe(rng.normal(size=(300, 10)), y, train, test)["test_r2"]
    assert r2 < 0.1
    constant = ridge_probe(x, np.ones((300, 1)), train, test)
    assert constant["test_r2"] is None and constant["test_r2_per_dim"] == [None]


def test_one_hot_codes():
    codes = np.array([[0, 2], [1, 1]])
    assert one_hot(codes, 3).tolist() == [[1, 0, 0, 0, 0, 1], [0, 1, 0, 0, 1, 0]]


# ----------------------------------------------------------------------------- motion


def test_classify_motion_names_each_direction():
    start = Blob(30.0, 30.0, 100)
    cases = {
        "left": Blob(20.0, 31.0, 100),
        "right": Blob(40.0, 29.0, 100),
        "up": Blob(31.0, 20.0, 100),
        "down": Blob(29.0, 40.0, 100),
        "toward": Blob(30.5, 30.0, 180),
        "away": Blob(30.0, 30.5, 55),
        "still": Blob(30.2, 30.1, 101),
        "lost": Blob(10.0, 10.0, 5),
    }
    for direction, end in cases.items():
        assert classify_motion(start, end) == direction
    assert classify_motion(None, start) == "lost"


def test_locate_finds_the_coloured_object_under_illumination():
    frame = np.full((64, 64, 3), 120, np.uint8)
    frame[10:20, 40:50] = (210, 40, 40)  # the object, RGB
    frame[40:50, 5:15] = (40, 170, 50)  # a distractor of another colour
    dim = (frame * 0.8).astype(np.uint8)
    blob = locate(dim, (210, 40, 40), gain=0.8)
    assert blob is not None and blob.area == 100
    assert (blob.x, blob.y) == pytest.approx((44.5, 14.5))
    as_tensor = torch.from_numpy(frame).permute(2, 0, 1).float() / 255
    assert locate(as_tensor.numpy(), (210, 40, 40)).area == 100
    assert locate(frame, (30, 210, 230)) is None  # no yellow object


def test_true_motion_maps_recorded_pixels_to_the_prepared_size(tmp_path):
    motion = {
        "direction": "right",
        "width": 128,
        "height": 64,
        "object": {"bgr": [40, 40, 210]},
        "object_xy_image": [[10, 10], [20, 10], [30, 14]],
        "object_scale": [1.0, 1.0, 1.2],
        "illumination": [0.9, 1.0, 1.1],
    }
    path = tmp_path / "clip.motion.json"
    path.write_text(json.dumps(motion))
    m = true_motion(str(path), 0, 2, size=64)
    assert m.direction == "right" and m.rgb == (210.0, 40.0, 40.0) and m.gain == 0.9
    assert (m.dx, m.dy, m.scale_ratio) == pytest.approx((10.0, 4.0, 1.2))
    assert true_motion(None, 0, 1, 64) is None and true_motion(str(tmp_path / "missing"), 0, 1, 64) is None


def test_agreement_and_its_chance_levels():
    a = agreement(["left", "left", "up", "lost"], ["left", "up", "up", "down"])
    assert a["accuracy"] == 0.5 and a["lost"] == 0.25 and a["chance_uniform"] == pytest.approx(1 / 6)
    # independent guesses with these marginals: p(left) 0.5 * 0.25 + p(up) 0.25 * 0.5
    assert a["chance_marginal"] == pytest.approx(0.25)


# ----------------------------------------------------------------------------- transplant


class ShiftLAM:
    """A stand-in latent action model whose latent is the red square's shift, decoded by moving O_t's
    content by it (a perfect latent action), or ignored (``use_latent=False``: the decoder copies O_t)."""

    def __init__(self, use_latent: bool = True):
        self.use_latent = use_latent

    @staticmethod
    def _centre(x):
        mask = ((x[:, 0] > 0.7) & (x[:, 1] < 0.3)).float()
        ys, xs = torch.meshgrid(torch.arange(x.shape[2]), torch.arange(x.shape[3]), indexing="ij")
        area = mask.sum((1, 2))
        return torch.stack([(mask * xs).sum((1, 2)) / area, (mask * ys).sum((1, 2)) / area], 1)

    def encode(self, o_t, o_tk):
        return SimpleNamespace(z_a=(self._centre(o_tk) - self._centre(o_t)).round()[:, None, :])

    def quantize(self, z):
        return SimpleNamespace(quantized=z)

    def decode(self, o_t, q):
        if not self.use_latent:
            return o_t.clone()
        return torch.stack(
            [torch.roll(o, (int(s[0, 1]), int(s[0, 0])), dims=(1, 2)) for o, s in zip(o_t, q, strict=True)]
        )


def _square_scene(x: int, y: int, dx: int = 0, dy: int = 0):
    def draw(cx, cy):
        f = np.full((32, 32, 3), 128, np.uint8)
        f[cy : cy + 5, cx : cx + 5] = (220, 30, 30)
        return f

    return draw(x, y), draw(x + dx, y + dy)


def test_transplant_scores_a_perfect_latent_1_and_an_ignored_one_0():
    shifts = {"left": (-6, 0), "right": (6, 0), "up": (0, -6), "down": (0, 6)}
    frames, motions = {}, []
    for i, (direction, (dx, dy)) in enumerate(shifts.items()):  # sources 0-3
        frames[i] = _square_scene(13, 13, dx, dy)
        motions.append(TrueMotion(direction, dx, dy, 1.0, (220.0, 30.0, 30.0), 1.0))
    for j, (x, y) in enumerate([(8, 8), (18, 10), (12, 19)]):  # targets 4-6, other scenes, no motion
        frames[4 + j] = _square_scene(x, y)
        motions.append(TrueMotion("right", 0, 0, 1.0, (220.0, 30.0, 30.0), 1.0))
    perfect = run_transplant(ShiftLAM(), frames, motions, [0, 1, 2, 3], [4, 5, 6], "cpu")
    assert perfect.summary["n"] == 12 and perfect.summary["accuracy"] == 1.0
    assert perfect.predictions.shape == (4, 3, 32, 32, 3)
    assert perfect.outcomes[0] == ["left", "left", "left"]
    ignored = run_transplant(ShiftLAM(use_latent=False), frames, motions, [0, 1, 2, 3], [4, 5, 6], "cpu")
    assert ignored.summary["accuracy"] == 0.0 and ignored.summary["still"] == 1.0


# ----------------------------------------------------------------------------- pictures


def test_embedding_separates_separated_clusters_and_falls_back_to_pca():
    rng = np.random.default_rng(0)
    labels = np.repeat(np.arange(3), 30)
    x = rng.normal(size=(90, 40)) + 12 * np.eye(40)[labels * 5]
    xy, method = embed_2d(x, perplexity=15, seed=0)
    assert method.startswith("t-SNE") and xy.shape == (90, 2)
    nearest = np.argsort(((xy[:, None] - xy[None]) ** 2).sum(-1), 1)[:, 1]
    assert (labels[nearest] == labels).mean() > 0.95
    xy, method = embed_2d(x[:4])
    assert method == "PCA (fewer than 5 points)" and xy.shape == (4, 2)
    assert embed_2d(x[:1])[0].tolist() == [[0.0, 0.0]]  # one point has no spread to decompose


def test_stratified_subset_caps_each_class():
    classes = np.repeat([0, 1, 2], [500, 20, 3])
    rows = stratified_subset(classes, per_class=100, max_points=2000, seed=0)
    assert np.bincount(classes[rows]).tolist() == [100, 20, 3]
    assert len(stratified_subset(classes, 100, 50, 0)) == 50


# ----------------------------------------------------------------------------- the job


@pytest.fixture(scope="module")
def export(lam_export):
    return lam_export


def config(data, export, out, uri, **extra) -> EvaluateConfig:
    return build(
        EvaluateConfig,
        {
            "data": {"dir": str(data)},
            "init": {"from": str(export)},
            "device": "cpu",
            "output": {"dir": str(out)},
            "tracking": {"uri": uri},
            **extra,
        },
    )


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path.name} is not a PNG"
    width, height = struct.unpack(">II", data[16:24])  # the IHDR chunk
    return height, width


def test_evaluate_end_to_end_on_the_prepared_sample(prepared, export, tmp_path, tracking_uri):
    import cv2
    import matplotlib.pyplot as plt
    from mlflow.tracking import MlflowClient

    out = tmp_path / "eval"
    result = run_evaluate(config(prepared, export, out, tracking_uri, plots={"reconstructions": 5}))
    m = json.loads((out / "metrics.json").read_text())
    assert m["data"]["pairs"] == m["data"]["pairs_total"] == 48 and m["data"]["with_motion"] == 48
    assert 0 < m["codebook"]["usage"] <= 1 and 1 <= m["codebook"]["perplexity"] <= 8
    assert 0 <= m["clustering"]["sequence"]["nmi"] <= 1
    for name in ("class_from_z_a", "class_from_z_v", "class_from_codes", "direction_from_codes"):
        assert 0 <= m["probes"][name]["test_accuracy"] <= 1, name
    assert "skipped" in m["probes"]["action_from_codes"]  # SSv2 layout: no robot actions
    # The motion measurement itself works on the sample's real frames (64 px from 96x72 videos).
    assert m["reconstruction"]["locator"]["n"] == 48 and m["reconstruction"]["locator"]["accuracy"] >= 0.9
    # The baselines beside copy_mse; the sample has no scene / motion ids, so no counterfactual measure.
    rec = m["reconstruction"]
    assert 0 < rec["mean_colour_mse"] < 1 and 0 <= rec["reverse_code_agreement"]["sequence"] <= 1
    assert 0 < rec["shuffled_latent_mse"] < 1
    # The sample's light changes between frames: scaled to O_t+k's light, the copy comes closer.
    assert 0 < rec["copy_light_mse"] < rec["copy_mse"]
    assert "--counterfactual" in m["counterfactual"]["skipped"]
    # 12 clips: 6 source clips (one per class), so one target from each of the 6 others.
    assert m["transplant"]["n"] == 6 * 6 and m["transplant"]["chance_uniform"] == pytest.approx(1 / 6)

    pictures = ["tsne.png", "transplant.png", "reconstruction.png", "codebook.png", "codes_by_class.png"]
    for name in pictures:
        height, width = _png_size(out / name)
        assert cv2.imread(str(out / name)).shape == (height, width, 3)
        assert plt.imread(out / name).shape[:2] == (height, width)
    assert _png_size(out / "reconstruction.png") == (5 * 64, 3 * 64)  # rows of O_t | O_t+k | prediction
    report = (out / "report.md").read_text()
    assert "| probe: class from Z_v |" in report and "](transplant.png)" in report
    assert "| ... from another clip's latent |" in report
    assert "| counterfactual similarity | skipped:" in report
    assert "evaluated 48 pairs" in result.describe()

    client = MlflowClient(tracking_uri)
    (run,) = client.search_runs(
        [client.get_experiment_by_name("conla").experiment_id], "tags.mlflow.runName = 'evaluate-eval'"
    )
    assert run.info.status == "FINISHED" and run.data.tags["conla.job"] == "evaluate"
    assert run.data.metrics["codebook/usage"] == pytest.approx(m["codebook"]["usage"])
    assert "probes/class_from_z_a/test_accuracy" in run.data.metrics
    logged = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"metrics.json", "report.md", "config.yaml", *pictures} <= logged


def test_the_shuffled_latent_error_decodes_another_clips_latent_and_shows_a_decoder_that_ignores_it(
    prepared, export
):
    """``reconstruction.shuffled_latent_mse`` decodes O_t with the latent of the pair half a batch
    away (another clip's): it equals the own-latent MSE when the decoder's cross-attention to the
    latent is cut (the decoder then predicts from O_t alone)."""
    from conla.data.frames import frames_to_tensor
    from conla.eval.data import iter_frames, read_pairs
    from conla.eval.encode import encode_pairs, mse
    from conla.models.io import load_lam

    pairs = read_pairs(str(prepared), 48, 0)
    motions = [None] * len(pairs)
    model = load_lam(export)
    (_, a, b), *_ = iter_frames(str(prepared), pairs, len(pairs))
    o_t, o_tk = frames_to_tensor(a, "cpu"), frames_to_tensor(b, "cpu")
    model.start_codebook(o_t, o_tk)  # codes on these pairs' encodings: the pairs get different codes
    enc = encode_pairs(model, str(prepared), pairs, motions, len(pairs), "cpu", set())
    with torch.no_grad():
        q = model.quantize(model.encode(o_t, o_tk).z_a).quantized
        others = torch.roll(q, len(q) // 2, dims=0)
        assert not torch.equal(others, q)
        expected = mse(model.decode(o_t, others), o_tk).numpy()
    assert np.allclose(enc.shuffled_mse, expected, rtol=1e-5)
    with torch.no_grad():
        for block in model.decoder.blocks:
            block.cross.proj.weight.zero_()
            block.cross.proj.bias.zero_()
    blind = encode_pairs(model, str(prepared), pairs, motions, 16, "cpu", set())
    assert np.allclose(blind.shuffled_mse, blind.mse, rtol=1e-6, atol=0)


def test_a_wrong_init_from_fails_before_any_work(prepared, tmp_path, tracking_uri):
    out = tmp_path / "eval"
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ConfigError, match="init.from: .*no model.safetensors export found"):
        run_evaluate(config(prepared, empty, out, tracking_uri))
    policy = tmp_path / "policy"
    policy.mkdir()
    (policy / "policy.json").write_text(json.dumps({"kind": "conla-policy", "spec": {}}))
    with pytest.raises(ConfigError, match="is a policy export"):
        run_evaluate(config(prepared, policy, out, tracking_uri))
    with pytest.raises(ConfigError, match="init.from: give the stage-1 export"):
        run_evaluate(config(prepared, "", out, tracking_uri))
    assert not out.exists() and not (tmp_path / "mlflow.db").exists()


def test_wrong_data_fails_before_any_work(export, tmp_path, tracking_uri):
    with pytest.raises(ConfigError, match="holds no pairs"):
        run_evaluate(config(tmp_path / "nothing", export, tmp_path / "eval", tracking_uri))
    assert not (tmp_path / "eval").exists()


def test_the_local_config_loads_and_bad_values_are_refused():
    cfg = load_config(EvaluateConfig, REPO / "configs/local/evaluate.yaml")
    assert cfg.init.from_ == "outputs/stage1/export" and cfg.data.dir == "outputs/prepare"
    with pytest.raises(ConfigError, match="probes.test_fraction"):
        load_config(EvaluateConfig, REPO / "configs/local/evaluate.yaml", ["probes.test_fraction=1.5"])
    with pytest.raises(ConfigError, match="unknown key 'transplant.source'"):
        load_config(EvaluateConfig, None, ["transplant.source=3"])
