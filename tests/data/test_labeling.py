"""(verb, direction) action-class labeling with the real spaCy model (no mocks)."""

from __future__ import annotations

import json
import pickle
from collections import Counter
from pathlib import Path

import pytest

from conla.data.labeling import (
    UNCERTAIN,
    ActionLabeler,
    LabelOutcome,
    consolidate,
    load_directions,
    normalize,
)

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
BRIDGE_INSTRUCTIONS = DATA / "bridge" / "instructions" / "bridge_instructions_unique.txt"
SSV2_LABELS = DATA / "ssv2" / "annotations" / "something-something-v2-labels.json"

needs_bridge = pytest.mark.skipif(
    not BRIDGE_INSTRUCTIONS.exists(),
    reason=f"real Bridge instructions not available at {BRIDGE_INSTRUCTIONS} (../shared/data is absent)",
)
needs_ssv2 = pytest.mark.skipif(
    not SSV2_LABELS.exists(),
    reason=f"real SSv2 labels not available at {SSV2_LABELS} (../shared/data is absent)",
)

# Verbs a person would accept for robot / hand manipulation videos.
MANIPULATION_VERBS = {
    "close", "flip", "fold", "lever", "lift", "open", "pick up", "pour", "put", "reach", "stack",
    "sweep", "take", "topple", "turn", "twist", "unfold", "upright",
}  # fmt: skip


@pytest.fixture(scope="module")
def labeler() -> ActionLabeler:
    return ActionLabeler()


def one(labeler: ActionLabeler, text: object) -> LabelOutcome:
    return labeler.label([text])[0]  # type: ignore[list-item]


# --------------------------------------------------------------------------- normalization


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("Pick-up the CUP!", "pick up the cup"),
        ("  put   sweet_potato\tin pan. ", "put sweet potato in pan"),
        ("doesn't fit", "doesnt fit"),
        (
            "turn faucet front to left (in the eyes of the robot)",
            "turn faucet front to left in the eyes of the robot",
        ),
        ("把杯子放在桌子上", ""),
        ("把杯子 move 放 left", "move left"),
        ("ﬂip the ｃｕｐ", "flip the cup"),
        ("Purée", "puree"),
        ("!!! ...", ""),
    ],
)
def test_normalize(text: str, expected: str) -> None:
    assert normalize(text) == expected


# --------------------------------------------------------------------------- rules


@pytest.mark.parametrize(
    ("text", "verb", "direction"),
    [
        # particles are part of the verb; the verb is the lemma
        ("pick up the cup", "pick up", "none"),
        ("The robot picks up the red block.", "pick up", "none"),
        ("put down the spoon", "put down", "none"),
        ("turn over the card", "turn over", "none"),
        ("Picking something up", "pick up", "none"),
        ("closed the drawer", "close", "none"),
        ("picked up the pot", "pick up", "none"),
        # imperatives the small tagger mis-tags as adjectives / nouns
        ("close drawer", "close", "none"),
        ("open fridge", "open", "none"),
        ("flip pot upright", "flip", "upright"),
        ("upright metal pot", "upright", "none"),
        # multi-word direction phrases, longest match, articles ignored
        ("Move the cup to the left of the plate", "move", "left"),
        ("place the can on top of the box", "place", "onto"),
        ("drop the ball in front of the box", "drop", "front"),
        ("push the block towards the camera", "push", "toward"),
        ("Move the cup away from the camera", "move", "away"),
        ("slide the cup from left to right", "slide", "right"),
        ("fold the cloth from the bottom to the top", "fold", "up"),
        ("put the spoon in the cup", "put", "into"),
        ("rotate the knob clockwise", "rotate", "clockwise"),
        # non-directional phrase, subordinate clauses and "with" phrases are skipped
        ("fold cloth in half", "fold", "none"),
        ("put corn in pot which is on stove", "put", "into"),
        ("Pushing something so that it falls off the table", "push", "none"),
        ("Lifting something with something on it", "lift", "none"),
        # light verbs hand over to their complement
        ("Failing to put something into something because something does not fit", "put", "into"),
        ("Letting something roll down a slanted surface", "roll down", "none"),
        # a coordinated noun is one action
        ("put the carrot in the pot or pan", "put", "into"),
        ("Moving something and something closer to each other", "move", "together"),
    ],
)
def test_label_rules(labeler: ActionLabeler, text: str, verb: str, direction: str) -> None:
    out = one(labeler, text)
    assert (out.verb, out.direction) == (verb, direction), out
    assert out.label == f"{verb}/{direction}"
    assert out.reason is None and out.ok
    assert out.instruction == text and out.normalized == normalize(text)


@pytest.mark.parametrize(
    ("text", "word"),
    [
        ("pick up the cup and put it in the bowl", "and"),
        ("close drawer and open fridge", "and"),
        ("open the top drawer then close it", "then"),
        ("Plugging something into something but pulling it right out as you remove your hand", "but"),
    ],
)
def test_conjunction_joining_two_actions_is_dropped(labeler: ActionLabeler, text: str, word: str) -> None:
    out = one(labeler, text)
    assert out.label is None and out.verb is None and out.direction is None
    assert out.reason.startswith(f"contains a conjunction ('{word}'): describes more than one action")


def test_literal_conjunction_rule(labeler: ActionLabeler) -> None:
    literal = ActionLabeler(conjunctions="any", nlp=labeler.nlp)
    texts = [
        "put the carrot in the pot or pan",
        "Moving something and something closer to each other",
        "open fridge",
    ]
    outs = literal.label(texts)
    assert [o.reason for o in outs[:2]] == [
        "contains a conjunction ('or'): describes more than one action",
        "contains a conjunction ('and'): describes more than one action",
    ]
    assert outs[2].label == "open/none"
    with pytest.raises(ValueError, match="conjunctions"):
        ActionLabeler(conjunctions="some", nlp=labeler.nlp)


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("", "empty instruction"),
        ("   \n\t", "empty instruction"),
        (None, "empty instruction"),
        (42, "empty instruction (not a string: int)"),
        (b"close drawer", "empty instruction (not a string: bytes)"),
        ("把杯子放在桌子上", "empty after normalization (no ASCII letters or digits)"),
        ("!!! ???", "empty after normalization (no ASCII letters or digits)"),
        ("the robot", "no valid verb found"),
        ("red cup", "no valid verb found"),
        ("123", "no valid verb found"),
        ("is it", "no valid verb found"),
        ("x" * 1001, "too long after normalization (1001 characters > 1000)"),
    ],
)
def test_rejects_have_precise_reasons(labeler: ActionLabeler, text: object, reason: str) -> None:
    out = one(labeler, text)
    assert out.reason == reason
    assert (out.verb, out.direction, out.label) == (None, None, None)
    assert not out.ok


def test_label_preserves_order_and_duplicates(labeler: ActionLabeler) -> None:
    texts = ["open fridge", None, "close drawer", "open fridge", "", "Open   FRIDGE!"]
    outs = labeler.label(texts)
    assert [o.label for o in outs] == ["open/none", None, "close/none", "open/none", None, "open/none"]
    assert outs[5].instruction == "Open   FRIDGE!" and outs[5].normalized == "open fridge"
    assert labeler.label([]) == []
    assert labeler.label(iter(["lift bowl"]))[0].label == "lift/none"
    assert outs[0].as_dict()["label"] == "open/none"


def test_small_cache_stays_correct(labeler: ActionLabeler) -> None:
    small = ActionLabeler(cache_size=2, nlp=labeler.nlp)
    texts = ["open fridge", "lift bowl", "pick up cup", "put cup in sink"]
    expected = ["open/none", "lift/none", "pick up/none", "put/into"]
    for _ in range(3):
        assert [o.label for o in small.label(texts)] == expected
        assert [o.label for o in small.label(texts[::-1])] == expected[::-1]
        assert len(small._cache) <= 2


def test_label_never_raises_on_strings(labeler: ActionLabeler) -> None:
    weird = [
        "\x00",
        "\ud800 pick up cup",
        "😀 move left",
        "'''",
        "and or but",
        "then",
        "a " * 400,
        "put\u200bcup",
    ]
    weird.append("pick " * 300_000)  # far beyond spaCy's max_length once joined: rejected before parsing
    outs = labeler.label(weird)
    assert len(outs) == len(weird)
    assert outs[1].label == "pick up/none" and outs[2].label == "move/left"
    assert outs[-1].reason.startswith("too long after normalization")


def test_custom_directions(labeler: ActionLabeler) -> None:
    custom = ActionLabeler(directions={"Leftish": "left", "nowhere near": "none"}, nlp=labeler.nlp)
    assert one(custom, "move the cup leftish").label == "move/left"
    assert one(custom, "move the cup nowhere near leftish").label == "move/left"
    assert one(custom, "move the cup to the right").label == "move/none"  # not in this dictionary
    with pytest.raises(ValueError, match="directions argument"):
        ActionLabeler(directions={"left": "up/left"}, nlp=labeler.nlp)


def test_missing_model_names_it_and_how_to_install() -> None:
    with pytest.raises(ValueError, match=r"en_core_web_nonexistent.*python -m spacy download"):
        ActionLabeler(model="en_core_web_nonexistent")


def test_pickle_reloads_the_pipeline(labeler: ActionLabeler) -> None:
    clone = pickle.loads(pickle.dumps(labeler))
    assert clone.nlp is not labeler.nlp
    assert "ner" not in clone.nlp.pipe_names and {"tagger", "parser", "lemmatizer"} <= set(
        clone.nlp.pipe_names
    )
    assert one(clone, "close the drawer").label == "close/none"


# --------------------------------------------------------------------------- dictionary


def test_packaged_directions() -> None:
    directions = load_directions()
    assert directions["from left to right"] == "right"
    assert directions["from right to left"] == "left"
    assert directions["in front of"] == "front"
    assert directions["to the left of"] == "left"
    assert directions["on top of"] == "onto"
    assert directions["towards the camera"] == "toward"
    assert directions["away from the camera"] == "away"
    assert directions["on"] == "onto" and directions["off"] == "off"  # quoted YAML 1.1 booleans
    assert directions["in half"] == "none"
    assert all("/" not in v for v in directions.values())


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("left: [left\n", "not valid YAML"),
        ("- left\n- right\n", "non-empty YAML mapping"),
        ("", "non-empty YAML mapping"),
        ("on: onto\n", "quote YAML 1.1 booleans"),
        ("left: 3\n", "must map a string to a string"),
        ("left: up/left\n", "no '/'"),
        ("'!!!': left\n", "no ASCII letters"),
        ("Left: left\nleft: right\n", "maps to both"),
    ],
)
def test_malformed_directions_file(tmp_path: Path, content: str, match: str) -> None:
    path = tmp_path / "dirs.yaml"
    path.write_text(content)
    with pytest.raises(ValueError, match=match) as info:
        load_directions(path)
    assert str(path) in str(info.value)


def test_missing_directions_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        load_directions(tmp_path / "nope.yaml")


# --------------------------------------------------------------------------- consolidation


def test_consolidate_merges_rare_classes() -> None:
    counts = {"put/into": 42, "open/none": 13, "lift/none": 1, "fold/up": 2, UNCERTAIN: 5}
    assert consolidate(counts, 3) == {
        "put/into": "put/into",
        "open/none": "open/none",
        "lift/none": UNCERTAIN,
        "fold/up": UNCERTAIN,
        UNCERTAIN: UNCERTAIN,
    }
    assert consolidate(counts, 13)["open/none"] == "open/none"  # exactly min_count is kept
    assert consolidate({}, 5) == {}


@pytest.mark.parametrize("min_count", [1, 0, -3])
def test_consolidate_min_count_one_keeps_all(min_count: int) -> None:
    counts = {"put/into": 42, "lift/none": 1}
    assert consolidate(counts, min_count) == {"put/into": "put/into", "lift/none": "lift/none"}


def test_consolidate_rejects_non_int() -> None:
    with pytest.raises(TypeError):
        consolidate({"a/none": 1}, 2.5)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- real data

# Real instructions from bridge_instructions_unique.txt with the label a person would give.
BRIDGE_EXPECTED = [
    ("close brown1fbox flap", "close", "none"),
    ("close fridge", "close", "none"),
    ("close the drawer", "close", "none"),
    ("closed the drawer", "close", "none"),
    ("open microwave", "open", "none"),
    ("opened the drawer", "open", "none"),
    ("flip cup upright", "flip", "upright"),
    ("flip pot upright in sink", "flip", "upright"),
    ("flip pot upright which is in sink", "flip", "upright"),
    ("fold cloth in half", "fold", "none"),
    ("fold the cloth from left to right", "fold", "right"),
    ("fold the cloth from the bottom to the top", "fold", "up"),
    ("fold the cloth from top right to bottom left", "fold", "down-left"),
    ("unfold the cloth from right to left", "unfold", "left"),
    ("unfold the cloth from bottom left to top right", "unfold", "up-right"),
    ("lift bowl", "lift", "none"),
    ("pick up glass cup", "pick up", "none"),
    ("pick up pan from stove", "pick up", "none"),
    ("pour almonds in pot", "pour", "into"),
    ("put banana on plate", "put", "onto"),
    ("put broccoli in pot or pan", "put", "into"),
    ("put cup from counter or drying rack into sink", "put", "into"),
    ("put corn in pot which is in sink", "put", "into"),
    ("put sweet_potato in pan which is on stove", "put", "into"),
    ("put big spoon from basket to tray", "put", "none"),
    ("put pot or pan from sink into drying rack", "put", "into"),
    ("put the blue figure on the top edge of the cloth", "put", "onto"),
    ("stack the green block on the yellow block", "stack", "onto"),
    ("sweep into pile", "sweep", "into"),
    ("take broccoli out of pan", "take", "out"),
    ("take lid off pot or pan", "take", "off"),
    ("topple basil bottle cardboard fence", "topple", "none"),
    ("upright metal pot cardboard fence", "upright", "none"),
    ("turn faucet front to left (in the eyes of the robot)", "turn", "left"),
    ("turn lever vertical to front", "turn", "forward"),
    ("twist knob start vertical _clockwise90", "twist", "clockwise"),
    ("end effector reaching pot or pan", "reach", "none"),
]


@pytest.fixture(scope="module")
def bridge_lines() -> list[str]:
    return [line.strip() for line in BRIDGE_INSTRUCTIONS.read_text().splitlines() if line.strip()]


@pytest.mark.real_data
@needs_bridge
@pytest.mark.parametrize(("text", "verb", "direction"), BRIDGE_EXPECTED)
def test_real_bridge_instruction(
    labeler: ActionLabeler, bridge_lines: list[str], text: str, verb: str, direction: str
) -> None:
    assert text in bridge_lines, "the table must quote the real file"
    out = one(labeler, text)
    assert (out.verb, out.direction) == (verb, direction), out


@pytest.mark.real_data
@needs_bridge
@pytest.mark.parametrize(
    "text",
    [
        "pick up blue pen and put into drawer",
        "take the eggplant and put it between the two right burners",
        "take the silver pot and place it on the top left burner",
    ],
)
def test_real_bridge_two_actions_dropped(labeler: ActionLabeler, text: str) -> None:
    assert one(labeler, text).reason.startswith(
        "contains a conjunction ('and'): describes more than one action"
    )


@pytest.mark.real_data
@needs_bridge
def test_real_bridge_vocabulary(labeler: ActionLabeler, bridge_lines: list[str]) -> None:
    outs = labeler.label(bridge_lines)
    for o in outs:  # the full table, for `pytest -s`
        print(f"{o.instruction:60s} -> {o.label or '--- ' + str(o.reason)}")
    labeled = [o for o in outs if o.label]
    labels = Counter(o.label for o in labeled)
    verbs = sorted({o.verb for o in labeled})
    print(f"labeled {len(labeled)}/{len(outs)}, {len(labels)} labels, verbs: {verbs}")
    assert len(outs) == 155
    assert len(labeled) / len(outs) >= 0.9
    assert set(verbs) <= MANIPULATION_VERBS
    assert len(labels) < 60
    assert labels.most_common(2) == [("put/into", 42), ("put/onto", 23)]
    rejects = {o.instruction: o.reason for o in outs if not o.label}
    # "end effector transition from object to object" has no verb a person would name
    assert rejects.pop("end effector transition from object to object") == "no valid verb found"
    assert all(reason.startswith("contains a conjunction ('and')") for reason in rejects.values())


@pytest.fixture(scope="module")
def ssv2_templates() -> list[str]:
    return list(json.loads(SSV2_LABELS.read_text()))


@pytest.mark.real_data
@needs_ssv2
def test_real_ssv2_templates(labeler: ActionLabeler, ssv2_templates: list[str]) -> None:
    assert len(ssv2_templates) == 174
    outs = labeler.label(ssv2_templates)
    by_text = {o.instruction: o for o in outs}
    labeled = [o for o in outs if o.label]
    print(f"SSv2: labeled {len(labeled)}/{len(outs)}, {len({o.label for o in labeled})} labels")
    assert len(labeled) / len(outs) >= 0.9
    assert all(o.reason.startswith("contains a conjunction") for o in outs if not o.label)
    expected = {
        "Pushing something from left to right": ("push", "right"),
        "Pushing something from right to left": ("push", "left"),
        "Pulling something from left to right": ("pull", "right"),
        "Moving something away from the camera": ("move", "away"),
        "Moving something towards the camera": ("move", "toward"),
        "Moving something up": ("move", "up"),
        "Closing something": ("close", "none"),
        "Picking something up": ("pick up", "none"),
        "Turning something upside down": ("turn", "upside-down"),
        "Turning the camera left while filming something": ("turn", "left"),
        "Putting something into something": ("put", "into"),
        "Putting something in front of something": ("put", "front"),
        "Taking something out of something": ("take", "out"),
        "Pretending to put something behind something": ("pretend", "behind"),
    }
    for text, (verb, direction) in expected.items():
        assert (by_text[text].verb, by_text[text].direction) == (verb, direction), by_text[text]
    assert by_text["Throwing something in the air and catching it"].label is None
