"""The policy model and its action bins, without Ray or DeepSpeed."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conla.models.actions import ActionBins
from conla.models.policy import ConLAPolicy, PolicyLoadError, read_policy_spec
from tests.conftest import real_data


def bridge_actions() -> np.ndarray:
    """The 7-D actions of the 25 real Bridge trajectories."""
    from conla.data.readers.bridge import load_actions

    root = real_data("bridge", "raw_sample")
    return np.concatenate([load_actions(p) for p in sorted(root.rglob("policy_out.pkl"))])


@pytest.mark.real_data
@pytest.mark.parametrize("method", ["quantile", "uniform"])
def test_bins_round_trip_real_bridge_actions_within_half_a_bin(method):
    actions = bridge_actions()
    assert actions.shape[1] == 7 and len(actions) > 100
    bins = ActionBins.fit(actions, 256, method)
    tokens = bins.encode(actions)
    assert tokens[:, :-1].min() >= 0 and tokens[:, :-1].max() <= 255
    assert set(np.unique(tokens[:, -1])) <= {0, 1}
    back = bins.decode(tokens)
    error = np.abs(back[:, :-1] - actions[:, :-1])
    assert (error <= bins.bin_width(actions) / 2 + 1e-12).all()
    assert np.array_equal(back[:, -1], (actions[:, -1] > 0.5).astype(float))


def test_quantile_bins_hold_equal_shares_and_survive_save_load(tmp_path):
    rng = np.random.default_rng(0)
    actions = np.column_stack([rng.normal(size=(5000, 6)) ** 3, rng.random(5000) > 0.5])
    bins = ActionBins.fit(actions, 16, "quantile")
    counts = np.bincount(bins.encode(actions)[:, 0], minlength=16)
    assert counts.min() > 0.8 * 5000 / 16 and counts.max() < 1.2 * 5000 / 16  # heavy tails, equal bins
    bins.save(tmp_path)
    again = ActionBins.load(tmp_path)
    assert np.array_equal(again.edges, bins.edges) and again.method == "quantile"
    # Values outside the fitted range go to the end bins.
    far = np.array([[1e6] * 6 + [1.0], [-1e6] * 6 + [0.0]])
    assert bins.encode(far)[0, :6].tolist() == [15] * 6 and bins.encode(far)[1, :6].tolist() == [0] * 6
    with pytest.raises(ValueError, match="fitted on 7"):
        bins.encode(np.zeros((1, 3)))


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    p = ConLAPolicy.build("debug")
    rng = np.random.default_rng(0)
    actions = np.column_stack([rng.uniform(-0.05, 0.05, size=(300, 6)), rng.random(300) > 0.5])
    p.set_action_head(ActionBins.fit(actions))
    return p


def test_left_padding_does_not_change_a_prediction(policy):
    frames = np.random.default_rng(1).integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
    texts = ["x", "put the spoon in the pot", "move the can to the left of the pot, slowly and carefully"]
    batch = policy(**policy.inputs(frames, texts))
    for i in range(3):
        alone = policy(**policy.inputs(frames[i : i + 1], texts[i : i + 1]))
        assert torch.allclose(alone, batch[i : i + 1], atol=1e-5)


@pytest.mark.parametrize("decoding", ["autoregressive", "parallel"])
def test_predict_actions_of_a_batch_equals_predict_action_of_each(policy, decoding):
    """The Serve endpoint's batches: images of different sizes and prompts of different lengths in one
    forward give each request the action it gets alone, to the token."""
    import copy

    torch.manual_seed(1)
    p = copy.deepcopy(policy)
    p.set_decoding(decoding)
    rng = np.random.default_rng(4)
    sizes = [(64, 64), (48, 80), (64, 64), (17, 33)]
    images = [rng.integers(0, 256, (*s, 3), dtype=np.uint8) for s in sizes]
    texts = ["x", "put the spoon in the pot", "move the can to the left of the pot, slowly", "go"]
    batch = p.predict_actions(images, texts)
    alone = np.stack([p.predict_action(im, t) for im, t in zip(images, texts, strict=True)])
    assert batch.shape == (4, 7) and np.array_equal(batch, alone)
    # Images of one size are stacked and resized together: the same actions.
    assert np.array_equal(p.predict_actions([images[0], images[2]], [texts[0], texts[2]]), alone[[0, 2]])
    with pytest.raises(ValueError, match="2 images and 1 instructions"):
        p.predict_actions([images[0], images[2]], texts[:1])


def test_predict_action_gives_seven_finite_values_inside_the_training_range(policy, tmp_path):
    policy.save_pretrained(tmp_path / "export")
    loaded = ConLAPolicy.from_pretrained(tmp_path / "export")
    rng = np.random.default_rng(2)
    for size in [(64, 64), (240, 320), (17, 33)]:  # any size is resized to the vision tower's
        image = rng.integers(0, 256, (*size, 3), dtype=np.uint8)
        action = loaded.predict_action(image, "pick up the block")
        assert action.shape == (7,) and action.dtype == np.float64 and np.isfinite(action).all()
        assert (action >= loaded.bins.low).all() and (action <= loaded.bins.high).all()
        assert action[6] in (0.0, 1.0)
        assert np.array_equal(action, policy.predict_action(image, "pick up the block"))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        loaded.predict_action(np.zeros((64, 64)), "x")


def test_a_latent_head_policy_cannot_predict_actions(tmp_path):
    torch.manual_seed(0)
    p = ConLAPolicy.build("debug")
    assert p(**p.inputs(np.zeros((2, 64, 64, 3), np.uint8), ["a", "b"])).shape == (2, 4, 8)
    with pytest.raises(ValueError, match="conla stage3"):
        p.predict_action(np.zeros((64, 64, 3), np.uint8), "x")


def test_the_gripper_token_has_two_classes(policy):
    logits = policy(**policy.inputs(np.zeros((2, 64, 64, 3), np.uint8), ["a", "b"]))
    assert logits.shape == (2, 7, 256)
    assert logits[:, 6].argmax(-1).max() <= 1 and torch.isfinite(logits).all()


def test_loading_something_else_says_what_it_is(tmp_path):
    from conla.models.io import LAM_KIND, save_export
    from conla.models.lam import LatentActionModel, lam_config

    save_export(
        tmp_path / "lam", LAM_KIND, lam_config("debug"), LatentActionModel(lam_config("debug")).state_dict()
    )
    with pytest.raises(PolicyLoadError, match="stage-1 latent action model export"):
        ConLAPolicy.from_pretrained(tmp_path / "lam")
    with pytest.raises(PolicyLoadError, match="no policy.json"):
        read_policy_spec(tmp_path)
    (tmp_path / "policy.json").write_text("{not json")
    with pytest.raises(PolicyLoadError, match="not valid JSON"):
        read_policy_spec(tmp_path)


def test_a_local_pretrained_checkpoint_folder_is_the_vlm(tmp_path):
    """`model.pretrained`: a Hugging Face LLaVA folder (weights + tokenizer files) loads offline."""
    torch.manual_seed(0)
    source = ConLAPolicy.build("debug")
    source.vlm.save_pretrained(tmp_path / "llava")
    source.tokenizer.save_pretrained(tmp_path / "llava")
    policy = ConLAPolicy.build(pretrained=str(tmp_path / "llava"))
    assert policy.spec.tokenizer == "saved"
    for key, value in source.vlm.state_dict().items():
        assert torch.equal(value, policy.vlm.state_dict()[key]), key
    with pytest.raises(PolicyLoadError, match="config.json"):
        ConLAPolicy.build(pretrained=str(tmp_path / "missing"))


# ----------------------------------------------------------------------------- decoding


def debug_policy(decoding: str, action_head: bool) -> ConLAPolicy:
    torch.manual_seed(0)
    p = ConLAPolicy.build("debug", decoding=decoding)
    if action_head:
        rng = np.random.default_rng(0)
        actions = np.column_stack([rng.uniform(-0.05, 0.05, size=(300, 6)), rng.random(300) > 0.5])
        p.set_action_head(ActionBins.fit(actions))
    return p.eval()


FRAMES = np.random.default_rng(3).integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
TEXTS = ["x", "put the spoon in the pot", "move the can to the left of the pot, slowly and carefully"]
HEADS = pytest.mark.parametrize("action_head", [False, True], ids=["latent", "action"])


@HEADS
@torch.no_grad()
def test_the_fed_back_token_changes_the_next_logits_only_when_autoregressive(action_head):
    for decoding in ("autoregressive", "parallel"):
        p = debug_policy(decoding, action_head)
        inputs = p.inputs(FRAMES, TEXTS)
        k = p.spec.num_tokens
        targets = torch.from_numpy(np.random.default_rng(4).integers(0, 2, (3, k)))
        for position in range(1, k):
            changed = targets.clone()
            changed[:, position - 1] = (changed[:, position - 1] + 1) % 2  # a different fed-back token
            before, after = p(**inputs, targets=targets), p(**inputs, targets=changed)
            # Slots up to the changed token cannot see it (causal); slot `position` reads it.
            assert torch.allclose(before[:, :position], after[:, :position], atol=1e-6)
            if decoding == "autoregressive":
                assert (before[:, position] - after[:, position]).abs().max() > 1e-4, position
            else:
                assert torch.allclose(before, after, atol=1e-6)  # the query slots carry no token values


@HEADS
@torch.no_grad()
def test_greedy_decoding_with_the_kv_cache_matches_the_uncached_and_teacher_forced_ones(action_head):
    p = debug_policy("autoregressive", action_head)
    inputs = p.inputs(FRAMES, TEXTS)  # three prompt lengths: left padding in the batch
    tokens, logits = p.decode(**inputs)
    again, uncached = p.decode(**inputs, use_cache=False)
    assert tokens.shape == (3, p.spec.num_tokens) and torch.equal(tokens, again)
    assert torch.allclose(logits, uncached, atol=1e-5)
    forced = p(**inputs, targets=tokens)  # teacher forcing on its own greedy output
    assert torch.equal(forced.argmax(-1), tokens) and torch.allclose(forced, logits, atol=1e-5)
    for i in range(3):  # each row alone decodes as in the batch
        alone, _ = p.decode(**p.inputs(FRAMES[i : i + 1], TEXTS[i : i + 1]))
        assert torch.equal(alone, tokens[i : i + 1])
    assert np.array_equal(p.predict_tokens(FRAMES, TEXTS), tokens.numpy())
    if action_head:
        assert tokens[:, -1].max() <= 1  # the gripper


@pytest.mark.parametrize("decoding", ["autoregressive", "parallel"])
@HEADS
def test_an_export_predicts_the_same_after_save_and_load_and_records_its_decoding(
    decoding, action_head, tmp_path
):
    import json

    p = debug_policy(decoding, action_head)
    p.save_pretrained(tmp_path / "export")
    spec = json.loads((tmp_path / "export" / "policy.json").read_text())["spec"]
    assert spec["decoding"] == decoding
    assert (tmp_path / "export" / "feedback.safetensors").is_file() == (decoding == "autoregressive")
    assert (tmp_path / "export" / "head.safetensors").is_file() and not list(
        (tmp_path / "export").glob("*.pt")
    )
    loaded = ConLAPolicy.from_pretrained(tmp_path / "export")
    assert loaded.spec == p.spec
    assert np.array_equal(loaded.predict_tokens(FRAMES, TEXTS), p.predict_tokens(FRAMES, TEXTS))
    with torch.no_grad():
        assert torch.equal(loaded(**loaded.inputs(FRAMES, TEXTS)), p(**p.inputs(FRAMES, TEXTS)))
    if action_head:
        image = FRAMES[1]
        assert np.array_equal(loaded.predict_action(image, TEXTS[1]), p.predict_action(image, TEXTS[1]))


def test_an_export_without_a_recorded_decoding_loads_as_parallel(tmp_path):
    """Exports written before `decoding` was recorded were trained with the parallel query slots."""
    import json

    p = debug_policy("parallel", action_head=True)
    p.save_pretrained(tmp_path / "old")
    spec_file = tmp_path / "old" / "policy.json"
    payload = json.loads(spec_file.read_text())
    del payload["spec"]["decoding"]
    spec_file.write_text(json.dumps(payload))
    loaded = ConLAPolicy.from_pretrained(tmp_path / "old")
    assert loaded.spec.decoding == "parallel" and not loaded.feedback_modules()
    assert np.array_equal(loaded.predict_tokens(FRAMES, TEXTS), p.predict_tokens(FRAMES, TEXTS))
    # An autoregressive spec without its embeddings, or a bad decoding value, says what is wrong.
    payload["spec"]["decoding"] = "autoregressive"
    spec_file.write_text(json.dumps(payload))
    with pytest.raises(PolicyLoadError, match="feedback.safetensors: missing"):
        ConLAPolicy.from_pretrained(tmp_path / "old")
    payload["spec"]["decoding"] = "beam"
    spec_file.write_text(json.dumps(payload))
    with pytest.raises(PolicyLoadError, match="spec.decoding: must be 'autoregressive'"):
        ConLAPolicy.from_pretrained(tmp_path / "old")


def test_an_export_written_before_safetensors_still_loads(tmp_path):
    """Exports of earlier versions hold head.pt and feedback.pt (torch.save); re-exporting replaces them."""
    from safetensors.torch import load_file

    p = debug_policy("autoregressive", action_head=True)
    p.save_pretrained(tmp_path / "old")
    for name in ("head", "feedback"):
        new = tmp_path / "old" / f"{name}.safetensors"
        torch.save(load_file(new), tmp_path / "old" / f"{name}.pt")
        new.unlink()
    loaded = ConLAPolicy.from_pretrained(tmp_path / "old")
    assert np.array_equal(loaded.predict_tokens(FRAMES, TEXTS), p.predict_tokens(FRAMES, TEXTS))
    loaded.save_pretrained(tmp_path / "old")
    assert sorted(f.name for f in (tmp_path / "old").iterdir() if f.suffix in (".pt", ".safetensors")) == [
        "feedback.safetensors",
        "head.safetensors",
    ]


def test_a_corrupt_head_or_one_that_does_not_fit_its_spec_is_refused_by_name(tmp_path):
    import json

    folder = debug_policy("autoregressive", action_head=False).save_pretrained(tmp_path / "export")
    head, spec_file = folder / "head.safetensors", folder / "policy.json"
    weights = head.read_bytes()
    head.write_bytes(weights[: len(weights) // 2])
    with pytest.raises(
        PolicyLoadError, match="head.safetensors: not a readable model export .truncated or corrupt"
    ):
        ConLAPolicy.from_pretrained(folder)
    head.write_bytes(b"not a model\n")
    with pytest.raises(
        PolicyLoadError, match="head.safetensors: not a readable model export .truncated or corrupt"
    ):
        ConLAPolicy.from_pretrained(folder)
    head.unlink()
    with pytest.raises(PolicyLoadError, match="head.safetensors: missing"):
        ConLAPolicy.from_pretrained(folder)
    head.write_bytes(weights)
    payload = json.loads(spec_file.read_text())
    # A spec edited to 16 codes: the head in the file has 8 rows.
    spec_file.write_text(json.dumps({**payload, "spec": {**payload["spec"], "vocab": 16}}))
    with pytest.raises(PolicyLoadError) as err:
        ConLAPolicy.from_pretrained(folder)
    assert str(err.value) == (
        f"{head}: the weights do not fit the model of policy.json: weight is (8, 64) in the file, (16, 64) in the model"
    )
    # 5 tokens: the head fits, the table of fed-back tokens (4 x 8 rows where the file has 3 x 8) does not.
    spec_file.write_text(json.dumps({**payload, "spec": {**payload["spec"], "num_tokens": 5}}))
    with pytest.raises(
        PolicyLoadError,
        match=r"feedback.safetensors: .* token_embedding.weight is \(24, 64\) in the file, \(32, 64\) in the model",
    ):
        ConLAPolicy.from_pretrained(folder)
    spec_file.write_text(json.dumps(payload))
    ConLAPolicy.from_pretrained(folder)  # the export as written still loads


def test_switching_decoding_and_heads_keeps_what_carries_over():
    p = debug_policy("autoregressive", action_head=False)
    start = p.start_embedding.weight.detach().clone()
    assert p.token_embedding.num_embeddings == 3 * 8  # tokens 0..2 of 8 codes are fed back
    rng = np.random.default_rng(0)
    p.set_action_head(ActionBins.fit(np.column_stack([rng.normal(size=(50, 6)), rng.random(50) > 0.5])))
    assert p.token_embedding.num_embeddings == 6 * 256  # the 6 continuous dims; the gripper is last
    assert torch.equal(p.start_embedding.weight, start)  # the stage-2 start embedding carries over
    p.set_decoding("parallel")
    assert p.spec.decoding == "parallel" and not p.feedback_modules()
    assert not any(k.startswith(("start_embedding", "token_embedding")) for k in p.state_dict())
    p.set_decoding("autoregressive")
    assert set(p.feedback_modules()) == {"start_embedding", "token_embedding"}
    with pytest.raises(ValueError, match="decoding: must be 'autoregressive'"):
        p.set_decoding("beam")
    with pytest.raises(ValueError, match="decoding: must be 'autoregressive'"):
        ConLAPolicy.build("debug", decoding="greedy")
