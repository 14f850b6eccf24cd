"""Bad input at every door a user has: the ``conla`` commands and their configs, and the three readers.

A user mistake ends in one ``conla <command>: error: ...`` line naming the file or key and the reason,
exit status 2 and no traceback; a bad clip among good ones ends in a reject row naming its file, and
every good clip is kept. The HTTP endpoint's bad requests are in tests/test_serve.py, the config
loader's own cases in tests/test_config.py.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from conla.cli import main
from conla.config import ConfigError, build, load_config
from conla.data.clips import Clip, Reject
from conla.data.config import PrepareConfig
from conla.data.prepare import prepare
from conla.data.readers import BridgeReader, ManifestReader, SSv2Reader
from conla.data.readers.ssv2 import DatasetError
from conla.data.sample import dataset_section, generate_sample

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs" / "local"

# A Y4M header is plain text, so a clip can claim any frame size without the bytes to back it.
HUGE_Y4M = b"YUV4MPEG2 W5000 H4000 F12:1 Ip A1:1 C420jpeg\nFRAME\n" + b"\x80" * 1000
NO_FRAMES_Y4M = b"YUV4MPEG2 W96 H72 F12:1 Ip A1:1 C420jpeg\n"  # a valid header and not one frame
GARBAGE = np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes()


# ----------------------------------------------------------------------------- helpers


def run_cli(capsys, args: list[str]) -> tuple[int, str, str]:
    """``conla ARGS`` in this process: (exit status, stdout, stderr of the command alone)."""
    capsys.readouterr()  # drop what fixtures printed while they were set up (Ray Data's progress logs)
    try:
        status = main(args)
    except SystemExit as exit_:  # argparse's own errors
        status = exit_.code
    out, err = capsys.readouterr()
    return status, out, err


def assert_one_error_line(status: int, err: str, command: str, fragments: list[str]) -> str:
    assert status == 2, err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"conla {command}: error: ") or lines[0].startswith("conla: error: "), err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def write(path: Path, data: bytes | str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


def split(records) -> tuple[list[Clip], list[Reject]]:
    records = list(records)
    return [r for r in records if isinstance(r, Clip)], [r for r in records if isinstance(r, Reject)]


@pytest.fixture(autouse=True)
def _scratch_cwd(tmp_path, monkeypatch):
    """Relative outputs and the default mlflow.db of a command land in the test's folder, not the repo."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """Bad files and wrong exports, written once: what a user might point a command at by mistake."""
    import torch

    from conla.models.actions import ActionBins
    from conla.models.io import LAM_KIND, save_export
    from conla.models.lam import LatentActionModel, lam_config
    from conla.models.policy import ConLAPolicy

    root = tmp_path_factory.mktemp("bad-files")
    torch.manual_seed(0)
    save_export(
        root / "lam", LAM_KIND, lam_config("debug"), LatentActionModel(lam_config("debug")).state_dict()
    )
    policy = ConLAPolicy.build("debug")
    policy.save_pretrained(root / "stage2-export")  # latent head
    actions = np.random.default_rng(0).normal(size=(64, 7))
    actions[:, 6] = actions[:, 6] > 0
    policy.set_action_head(ActionBins.fit(actions))
    policy.save_pretrained(root / "stage3-export")  # action head
    # A DeepSpeed checkpoint folder as Ray Train stores it (no export in it).
    write(root / "stage2-checkpoint" / "latest", "model")
    write(root / "stage2-checkpoint" / "state.json", json.dumps({"step": 10}))
    (root / "bridge-empty" / "scene" / "raw").mkdir(parents=True)  # folders, not one trajectory
    weights = (root / "lam" / "model.safetensors").read_bytes()
    write(root / "truncated" / "model.safetensors", weights[: len(weights) // 2])
    write(root / "truncated" / "export.json", (root / "lam" / "export.json").read_text())
    # The same weights under an export.json edited to another width.
    info = json.loads((root / "lam" / "export.json").read_text())
    write(root / "misfit" / "model.safetensors", weights)
    write(root / "misfit" / "export.json", json.dumps({**info, "config": {**info["config"], "width": 128}}))
    return {
        "lam": root / "lam",
        "stage2": root / "stage2-export",
        "stage3": root / "stage3-export",
        "checkpoint": root / "stage2-checkpoint",
        "truncated": root / "truncated",
        "misfit": root / "misfit",
        "text": write(root / "notes.txt", "not a model\n"),
        "latin1_yaml": write(root / "latin1.yaml", b"optim:\n  steps: 3 # caf\xe9\n"),
        "latin1_labels": write(root / "labels-latin1.json", b'{"Caf\xe9 something": "0"}'),
        "list_labels": write(root / "labels-list.json", '["Closing something"]'),
        "object_annotations": write(root / "annotations-object.json", '{"id": "1"}'),
        "empty_annotations": write(root / "annotations-empty.json", "[]"),
        "empty_bridge": root / "bridge-empty",
        "header_only_csv": write(root / "header-only.csv", "path,instruction,label\n"),
        "no_path_csv": write(root / "no-path.csv", "file,text\na.webm,push it\n"),
        "garbage_parquet": write(root / "garbage.parquet", GARBAGE),
    }


def _fill(value: str, paths: dict[str, str]) -> str:
    return value.format(**paths)


# ----------------------------------------------------------------------------- every command, in process

# case -> (command and args, fragments its one error line must hold). Placeholders: {C} (configs/local),
# {tmp}, a name from the ``files`` fixture, or a session fixture's folder: {prepared}, {latents},
# {bridge} (bridge_prepared), and {ssv2}, which expands to the sample's SSv2 ``dataset.*`` overrides.
CLI_JOBS = {"prepare", "stage1", "label-latents", "stage2", "stage3", "plan-memory", "serve", "pipeline"}
CLI_CASES = {
    # generate-sample
    "sample: OUT is a file": (["generate-sample", "{text}"], ["notes.txt", "is a file, not a folder"]),
    "sample: --clips 0": (["generate-sample", "{tmp}/s", "--clips", "0"], ["--clips must be >= 1"]),
    "sample: --clips not a number": (
        ["generate-sample", "{tmp}/s", "--clips", "many"],
        ["argument --clips: invalid int value: 'many'"],
    ),
    "sample: negative --corrupt": (["generate-sample", "{tmp}/s", "--corrupt", "-1"], ["corrupt >= 0"]),
    # prepare
    "prepare: unknown key": (
        ["prepare", "-c", "{C}/prepare.yaml", "decode.max_pixel=64"],
        ["unknown key 'decode.max_pixel'", "did you mean 'decode.max_pixels'?"],
    ),
    "prepare: wrong type": (
        ["prepare", "-c", "{C}/prepare.yaml", "decode.max_pixels=huge"],
        ["decode.max_pixels: expected an integer, got 'huge'"],
    ),
    "prepare: max_pixels too small": (
        ["prepare", "-c", "{C}/prepare.yaml", "decode.max_pixels=10"],
        ["decode.max_pixels: must be >= 64"],
    ),
    "prepare: missing labels file": (
        ["prepare", "-c", "{C}/prepare.yaml", "{ssv2}", "dataset.labels={tmp}/nope.json"],
        ["dataset.labels:", "nope.json", "does not exist"],
    ),
    "prepare: labels JSON not UTF-8": (
        ["prepare", "-c", "{C}/prepare.yaml", "{ssv2}", "dataset.labels={latin1_labels}"],
        ["labels-latin1.json: labels JSON is not valid JSON", "can't decode byte 0xe9"],
    ),
    "prepare: labels JSON a list": (
        ["prepare", "-c", "{C}/prepare.yaml", "{ssv2}", "dataset.labels={list_labels}"],
        ["labels-list.json: labels JSON must be a non-empty object"],
    ),
    "prepare: annotations an object": (
        ["prepare", "-c", "{C}/prepare.yaml", "{ssv2}", "dataset.annotations={object_annotations}"],
        ["annotations-object.json: annotations must be a JSON list"],
    ),
    "prepare: empty annotations": (
        ["prepare", "-c", "{C}/prepare.yaml", "{ssv2}", "dataset.annotations={empty_annotations}"],
        ["annotations-empty.json: the annotations list no clips"],
    ),
    "prepare: fraction keeps no clip": (
        ["prepare", "-c", "{C}/prepare.yaml", "{ssv2}", "dataset.fraction=0.000001"],
        ["dataset.fraction=1e-06", "keeps none of the 17 clips"],
    ),
    "prepare: empty Bridge folder": (
        ["prepare", "-c", "{C}/prepare.yaml", "dataset.format=bridge", "dataset.root={empty_bridge}"],
        ["bridge-empty: no trajectories found", "traj_group*/traj*"],
    ),
    "prepare: Bridge root is a file": (
        ["prepare", "-c", "{C}/prepare.yaml", "dataset.format=bridge", "dataset.root={text}"],
        ["notes.txt: is a file, not the Bridge root folder"],
    ),
    "prepare: manifest with a header only": (
        [
            "prepare",
            "-c",
            "{C}/prepare.yaml",
            "dataset.format=manifest",
            "dataset.root=",
            "dataset.manifest={header_only_csv}",
        ],
        ["header-only.csv: the manifest has no rows"],
    ),
    "prepare: manifest without a path column": (
        [
            "prepare",
            "-c",
            "{C}/prepare.yaml",
            "dataset.format=manifest",
            "dataset.root=",
            "dataset.manifest={no_path_csv}",
        ],
        ["no-path.csv: manifest lacks column(s) instruction, path"],
    ),
    "prepare: manifest not Parquet": (
        [
            "prepare",
            "-c",
            "{C}/prepare.yaml",
            "dataset.format=manifest",
            "dataset.root=",
            "dataset.manifest={garbage_parquet}",
        ],
        ["garbage.parquet: manifest cannot be read"],
    ),
    "prepare: output.dir is a file": (
        ["prepare", "-c", "{C}/prepare.yaml", "{ssv2}", "output.dir={text}"],
        ["output.dir:", "notes.txt' is a file, not a folder"],
    ),
    "prepare: config file not UTF-8": (
        ["prepare", "-c", "{latin1_yaml}"],
        ["latin1.yaml' is not valid YAML"],
    ),
    # stage1
    "stage1: unknown key": (
        ["stage1", "-c", "{C}/stage1.yaml", "optim.step=3"],
        ["unknown key 'optim.step'", "did you mean 'optim.steps'?"],
    ),
    "stage1: wrong type": (
        ["stage1", "-c", "{C}/stage1.yaml", "optim.lr=fast"],
        ["optim.lr: expected a number"],
    ),
    "stage1: missing data": (
        ["stage1", "-c", "{C}/stage1.yaml", "data.dir={tmp}/none"],
        ["data.dir:", "holds no pairs/*.parquet", "conla prepare"],
    ),
    "stage1: latents given as data": (
        ["stage1", "-c", "{C}/stage1.yaml", "data.dir={latents}"],
        ["holds no pairs/*.parquet"],
    ),
    "stage1: frame size of the data": (
        ["stage1", "-c", "{C}/stage1.yaml", "data.dir={prepared}", "model.image_size=32"],
        ["data.dir holds 64 px pairs but the model takes 32 px", "pairs.size=32"],
    ),
    "stage1: init.from a stage-2 export": (
        ["stage1", "-c", "{C}/stage1.yaml", "data.dir={prepared}", "init.from={stage2}"],
        ["init.from:", "stage2-export is a policy export (stage 2 or 3), not a conla-lam export"],
    ),
    "stage1: init.from a DeepSpeed checkpoint": (
        ["stage1", "-c", "{C}/stage1.yaml", "data.dir={prepared}", "init.from={checkpoint}"],
        ["stage2-checkpoint: no model.safetensors export found (a DeepSpeed checkpoint folder?"],
    ),
    "stage1: init.from a text file": (
        ["stage1", "-c", "{C}/stage1.yaml", "data.dir={prepared}", "init.from={text}"],
        ["notes.txt: not a model export"],
    ),
    "stage1: init.from a truncated export": (
        ["stage1", "-c", "{C}/stage1.yaml", "data.dir={prepared}", "init.from={truncated}"],
        ["truncated/model.safetensors: not a readable model export (truncated or corrupt"],
    ),
    "stage1: output.dir below a file": (
        ["stage1", "-c", "{C}/stage1.yaml", "output.dir={text}/run"],
        ["output.dir:", "notes.txt' is a file, not a folder"],
    ),
    # label-latents
    "label-latents: unknown key": (
        ["label-latents", "-c", "{C}/label-latents.yaml", "inference.batchsize=4"],
        ["unknown key 'inference.batchsize'", "did you mean 'inference.batch_size'?"],
    ),
    "label-latents: init.from a stage-2 export": (
        ["label-latents", "-c", "{C}/label-latents.yaml", "data.dir={prepared}", "init.from={stage2}"],
        ["init.from:", "is a policy export (stage 2 or 3), not a conla-lam export"],
    ),
    "label-latents: init.from missing": (
        ["label-latents", "-c", "{C}/label-latents.yaml", "data.dir={prepared}", "init.from={tmp}/gone"],
        ["init.from:", "gone: no model.safetensors export found (the path does not exist)"],
    ),
    "label-latents: init.from a text file": (
        ["label-latents", "-c", "{C}/label-latents.yaml", "data.dir={prepared}", "init.from={text}"],
        ["notes.txt: not a model export"],
    ),
    "label-latents: init.from weights that do not fit export.json": (
        ["label-latents", "-c", "{C}/label-latents.yaml", "data.dir={prepared}", "init.from={misfit}"],
        [
            "init.from:",
            "misfit/model.safetensors: the weights do not fit the model of export.json: "
            "encoder.spatial_pos is (1, 16, 64) in the file, (1, 16, 128) in the model",
        ],
    ),
    "label-latents: latents given as data": (
        ["label-latents", "-c", "{C}/label-latents.yaml", "data.dir={latents}", "init.from={lam}"],
        ["data.dir:", "holds no pairs/*.parquet"],
    ),
    # stage2
    "stage2: wrong type": (
        ["stage2", "-c", "{C}/stage2.yaml", "data.val_fraction=half"],
        ["data.val_fraction: expected a number, got 'half'"],
    ),
    "stage2: prepared pairs given as latents": (
        ["stage2", "-c", "{C}/stage2.yaml", "data.dir={prepared}"],
        ["holds no latents/*.parquet", "conla label-latents"],
    ),
    "stage2: init.from a stage-1 export": (
        ["stage2", "-c", "{C}/stage2.yaml", "data.dir={latents}", "init.from={lam}"],
        ["init.from:", "lam is a stage-1 latent action model export, not a policy"],
    ),
    "stage2: init.from a stage-3 export": (
        ["stage2", "-c", "{C}/stage2.yaml", "data.dir={latents}", "init.from={stage3}"],
        ["stage3-export is a stage-3 (action head) export"],
    ),
    "stage2: init.from a DeepSpeed checkpoint": (
        ["stage2", "-c", "{C}/stage2.yaml", "data.dir={latents}", "init.from={checkpoint}"],
        ["stage2-checkpoint: no policy.json; give the export/ folder"],
    ),
    "stage2: config file not UTF-8": (["stage2", "-c", "{latin1_yaml}"], ["is not valid YAML"]),
    # stage3
    "stage3: init.from a stage-1 export": (
        ["stage3", "-c", "{C}/stage3.yaml", "data.dir={bridge}", "init.from={lam}"],
        ["init.from:", "is a stage-1 latent action model export, not a policy"],
    ),
    "stage3: latents given as robot data": (
        ["stage3", "-c", "{C}/stage3.yaml", "data.dir={latents}"],
        ["holds no pairs/*.parquet"],
    ),
    "stage3: data without robot actions": (
        ["stage3", "-c", "{C}/stage3.yaml", "data.dir={prepared}", "init.from=null"],
        ["has no robot actions"],
    ),
    # plan-memory
    "plan-memory: unknown preset value": (
        ["plan-memory", "-c", str(REPO / "configs" / "stage2_7b.yaml"), "model.preset=llava-70b"],
        ["model.preset: must be one of 'debug', 'llava-7b'", "did you mean 'llava-7b'?"],
    ),
    "plan-memory: unknown key": (
        ["plan-memory", "-c", str(REPO / "configs" / "stage2_7b.yaml"), "scaling.gpus=8"],
        ["unknown key 'scaling.gpus'"],
    ),
    # serve
    "serve: a stage-2 (latent head) export": (
        ["serve", "-c", "{C}/serve.yaml", "init.from={stage2}"],
        ["'latent' head (a stage-2 export)", "conla stage3"],
    ),
    "serve: a stage-1 export": (
        ["serve", "-c", "{C}/serve.yaml", "init.from={lam}"],
        ["is a stage-1 latent action model export, not a policy"],
    ),
    "serve: missing export": (
        ["serve", "-c", "{C}/serve.yaml", "init.from={tmp}/gone"],
        ["init.from:", "gone does not exist"],
    ),
    "serve: port not a number": (
        ["serve", "-c", "{C}/serve.yaml", "http.port=http"],
        ["http.port: expected an integer"],
    ),
    # pipeline
    "pipeline: unknown nested key": (
        ["pipeline", "stage1.optim.step=3"],
        ["unknown key 'stage1.optim.step'", "did you mean 'stage1.optim.steps'?"],
    ),
    "pipeline: unknown dataset": (
        ["pipeline", "datasets=[kinetics]"],
        ["datasets[0]: must be one of 'ssv2', 'bridge'"],
    ),
    "pipeline: a stage without its input": (["pipeline", "stages=[stage2]"], ["stage2 needs label-latents"]),
    "pipeline: output.dir is a file": (
        ["pipeline", "output.dir={text}"],
        ["output.dir:", "is a file, not a folder"],
    ),
    # no such command, no config
    "no such command": (["stage9"], ["invalid choice: 'stage9'"]),
    "config missing": (["stage1"], ["the following arguments are required: -c/--config"]),
}
NEEDS = {"prepared": "prepared", "latents": "latents", "bridge": "bridge_prepared", "ssv2": "sample_dir"}


@pytest.mark.parametrize("case", list(CLI_CASES), ids=list(CLI_CASES))
def test_every_command_refuses_bad_input_with_one_line(case, files, tmp_path, capsys, request):
    args, fragments = CLI_CASES[case]
    paths = {k: str(v) for k, v in files.items()} | {"C": str(CONFIGS), "tmp": str(tmp_path)}
    for placeholder, fixture in NEEDS.items():
        if any(f"{{{placeholder}}}" in a for a in args):
            value = request.getfixturevalue(fixture)
            paths[placeholder] = str(value)
    if "ssv2" in paths:  # the sample's SSv2 layout as overrides, so one key can be made wrong
        section = dataset_section(paths["ssv2"], "ssv2")
        args = [
            a
            for arg in args
            for a in ([f"dataset.{k}={v}" for k, v in section.items()] if arg == "{ssv2}" else [arg])
        ]
    args = [_fill(a, paths) for a in args]
    status, _, err = run_cli(capsys, args)
    command = args[0] if args[0] in {"generate-sample", *CLI_JOBS} else ""
    line = assert_one_error_line(status, err, command, [_fill(f, paths) for f in fragments])
    assert len(line) < 600, line  # one line a user reads, not a dump


@pytest.mark.parametrize("value", ["0", "-2"])
def test_a_micro_batch_below_one_is_refused_by_name(value):
    from conla.train.config import Stage1Config

    with pytest.raises(ConfigError, match=r"optim\.micro_batch_size: must be >= 1"):
        load_config(Stage1Config, None, [f"optim.micro_batch_size={value}"])


# ----------------------------------------------------------------------------- DeepSpeed's batch rule


def _stage_classes():
    from conla.train.config import Stage1Config
    from conla.train.policy_config import Stage2Config, Stage3Config

    return {"stage1": Stage1Config, "stage2": Stage2Config, "stage3": Stage3Config}


@pytest.mark.parametrize("stage", ["stage1", "stage2", "stage3"])
@pytest.mark.parametrize(
    "overrides, shown",
    [
        (["optim.batch_size=10", "scaling.num_workers=4"], "optim.batch_size=10 must be a multiple of"),
        (["optim.batch_size=16", "optim.micro_batch_size=3"], "(3 x 2)"),
        (["optim.batch_size=3", "scaling.num_workers=4"], "optim.batch_size=3"),
    ],
)
def test_a_batch_deepspeed_would_reject_fails_at_config_validation(stage, overrides, shown, tmp_path, capsys):
    """Caught when the config is built: before any data is read, any Ray work or any output."""
    with pytest.raises(ConfigError, match="DeepSpeed requires train_batch_size") as err:
        load_config(_stage_classes()[stage], CONFIGS / f"{stage}.yaml", overrides)
    assert shown in str(err.value)
    out = tmp_path / "never"
    status, _, stderr = run_cli(
        capsys, [stage, "-c", str(CONFIGS / f"{stage}.yaml"), *overrides, f"output.dir={out}"]
    )
    assert_one_error_line(status, stderr, stage, [shown])
    assert not out.exists()


# ----------------------------------------------------------------------------- a few as a user runs them


SUBPROCESS_CASES = {
    "generate-sample into a file": (["generate-sample", "{text}"], "is a file, not a folder"),
    "label-latents from a policy export": (
        ["label-latents", "-c", "{C}/label-latents.yaml", "init.from={stage2}"],
        "not a conla-lam export",
    ),
    "serve a stage-2 export": (["serve", "-c", "{C}/serve.yaml", "init.from={stage2}"], "'latent' head"),
    "stage2 with a batch DeepSpeed rejects": (
        ["stage2", "-c", "{C}/stage2.yaml", "optim.batch_size=10", "scaling.num_workers=4"],
        "must be a multiple of",
    ),
}


@pytest.mark.parametrize("case", list(SUBPROCESS_CASES), ids=list(SUBPROCESS_CASES))
def test_user_mistakes_through_the_real_command(case, files, tmp_path):
    args, message = SUBPROCESS_CASES[case]
    paths = {k: str(v) for k, v in files.items()} | {"C": str(CONFIGS)}
    env = {**os.environ, "MLFLOW_TRACKING_URI": f"sqlite:///{tmp_path / 'mlflow.db'}"}
    done = subprocess.run(
        [sys.executable, "-m", "conla.cli", *[_fill(a, paths) for a in args]],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert done.returncode == 2, done.stdout + done.stderr
    assert "Traceback" not in done.stderr
    errors = [line for line in done.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and errors[0].startswith(f"conla {args[0]}: error: ") and message in errors[0], (
        done.stderr
    )


# ----------------------------------------------------------------------------- readers, one bad thing each


def _ssv2_reader(tmp_path: Path, sample_dir: Path, **replace: Path) -> SSv2Reader:
    section = dataset_section(sample_dir, "ssv2")
    return SSv2Reader(
        replace.get("root", section["root"]),
        replace.get("labels", section["labels"]),
        replace.get("annotations", section["annotations"]),
    )


def _entry(template: str = "Moving [something] up", **fields) -> dict:
    return {
        "id": "100000",
        "label": "moving a box up",
        "template": template,
        "placeholders": ["a box"],
        **fields,
    }


# (what is wrong, annotations to write, expected (clip id or path suffix, reason fragment) rejects)
SSV2_ENTRIES = {
    "entry without an id": (
        [{"label": "x", "template": "Moving [something] up"}],
        [("train.json[0]", "lacks 'id' or 'template'")],
    ),
    "entry not an object": (["100000"], [("train.json[0]", "lacks 'id' or 'template'")]),
    "template not in the labels": (
        [_entry("Juggling [something]")],
        [("100000.webm", "template 'Juggling [something]' is not in the labels JSON")],
    ),
    "video missing": ([_entry(id="999999")], [("999999.webm", "video file not found")]),
}


@pytest.mark.parametrize("case", list(SSV2_ENTRIES), ids=list(SSV2_ENTRIES))
def test_ssv2_reader_rejects_one_bad_entry_and_keeps_the_good_one(case, sample_dir, tmp_path):
    entries, expected = SSV2_ENTRIES[case]
    good = _entry(id="100001")
    annotations = write(tmp_path / "train.json", json.dumps([*entries, good]))
    clips, rejects = split(_ssv2_reader(tmp_path, sample_dir, annotations=annotations).read())
    assert [c.clip_id for c in clips] == ["100001"]
    assert len(rejects) == len(expected)
    for (where, reason), reject in zip(expected, rejects, strict=True):
        assert reject.path.endswith(where) and reason in reject.reason, reject


SSV2_FILES = {
    "labels not UTF-8": (
        "labels",
        b'{"Moving something up": "0", "caf\xe9": "1"}',
        "labels JSON is not valid JSON",
    ),
    "labels with a non-integer index": (
        "labels",
        '{"Moving something up": "zero"}',
        "non-integer index 'zero'",
    ),
    "labels empty": ("labels", "{}", "labels JSON must be a non-empty object"),
    "annotations truncated": (
        "annotations",
        '[{"id": "1", "template": "Mov',
        "annotations JSON is not valid JSON",
    ),
    "annotations not UTF-8": (
        "annotations",
        b'[{"id": "1", "label": "caf\xe9"}]',
        "annotations JSON is not valid JSON",
    ),
}


@pytest.mark.parametrize("case", list(SSV2_FILES), ids=list(SSV2_FILES))
def test_ssv2_reader_refuses_an_unusable_file_by_name(case, sample_dir, tmp_path):
    which, content, message = SSV2_FILES[case]
    path = write(tmp_path / f"{which}.json", content)
    with pytest.raises(DatasetError, match=r"\S") as err:
        list(_ssv2_reader(tmp_path, sample_dir, **{which: path}).read())
    assert str(path) in str(err.value) and message in str(err.value)


def test_bridge_reader_refuses_a_missing_or_file_root(tmp_path):
    with pytest.raises(DatasetError, match="Bridge root folder not found") as err:
        list(BridgeReader(tmp_path / "none").read())
    assert str(tmp_path / "none") in str(err.value)
    with pytest.raises(DatasetError, match="is a file, not the Bridge root folder"):
        list(BridgeReader(write(tmp_path / "root.txt", "x")).read())
    assert list(BridgeReader(tmp_path).read()) == []  # a folder without trajectories: prepare says so


MANIFEST_ROWS = {
    # suffix, raw bytes after the good row, expected (reject path suffix, reason fragment)
    "CSV: instruction not UTF-8": (
        ".csv",
        b"b.webm,push the caf\xe9 cup\n",
        ("b.webm", "row 3: instruction is not valid UTF-8"),
    ),
    "CSV: empty path": (".csv", b",push it\n", ("m.csv:3", "row has an empty path")),
    "CSV: duplicate clip": (".csv", b"a.webm,push it again\n", ("a.webm", "duplicate clip id 'a'")),
    "JSONL: line not UTF-8": (
        ".jsonl",
        b'{"path": "b.webm", "instruction": "caf\xe9"}\n',
        ("m.jsonl:2", "line 2 is not valid UTF-8"),
    ),
    "JSONL: line not JSON": (
        ".jsonl",
        b'{"path": "b.webm", "instr\n',
        ("m.jsonl:2", "line 2 is not valid JSON"),
    ),
    "JSONL: line not an object": (
        ".jsonl",
        b'["b.webm", "push"]\n',
        ("m.jsonl:2", "line 2 is not a JSON object"),
    ),
}


@pytest.mark.parametrize("case", list(MANIFEST_ROWS), ids=list(MANIFEST_ROWS))
def test_manifest_reader_rejects_one_bad_row_and_keeps_the_good_one(case, tmp_path):
    suffix, bad, (where, reason) = MANIFEST_ROWS[case]
    (tmp_path / "a.webm").write_bytes(b"x")
    (tmp_path / "b.webm").write_bytes(b"x")
    if suffix == ".csv":
        content = b"path,instruction\na.webm,push the cup left\n" + bad
    else:
        content = b'{"path": "a.webm", "instruction": "push the cup left"}\n' + bad
    clips, rejects = split(ManifestReader(write(tmp_path / f"m{suffix}", content)).read())
    assert [(c.clip_id, c.instruction) for c in clips] == [("a", "push the cup left")]  # text, not b'...'
    assert len(rejects) == 1 and rejects[0].path.endswith(where) and reason in rejects[0].reason, rejects


# ----------------------------------------------------------------------------- prepare: good and bad clips mixed


def _prepare(dataset: dict, out: Path, **sections) -> tuple[list[dict], dict[str, dict], dict]:
    cfg = build(
        PrepareConfig,
        {
            "dataset": dataset,
            "pairs": {"size": 32, "per_clip": 2},
            "decode": {"workers": 2, "clips_per_task": 2},
            "labeling": {"min_class_count": 1},
            "output": {"dir": str(out)},
            "tracking": {"enabled": False},
            **sections,
        },
    )
    result = prepare(cfg)
    pairs = pq.read_table(out / "pairs", columns=["clip_id", "instruction"]).to_pylist()
    rejects = pq.read_table(out / "rejects.parquet").to_pylist()
    by_id: dict[str, dict] = {}
    for row in rejects:
        key = row["clip_id"] or row["path"]
        assert key not in by_id, f"{key} rejected twice"
        by_id[key] = row
    return pairs, by_id, result.summary


# kind -> (what the reject row's path ends with, the stage, a fragment of its reason)
SSV2_BAD = {
    "empty": ("{id}.webm", "decode", "file is empty (0 bytes)"),
    "truncated": ("{id}.webm", ("decode", "pair"), ""),  # no readable frame, or too few of them
    "not_video": ("{id}.webm", "decode", "cannot open the file"),
    "missing": ("{id}.webm", "read", "video file not found"),
    "too_short": ("{id}.webm", "pair", "clip has 10 frames, needs at least 31 for frame interval 30"),
    "no_frames": ("{id}.webm", "decode", "the clip has no frames"),
    "huge": ("{id}.webm", "decode", "frames are 5000x4000, above decode.max_pixels=16777216"),
    "garbage": ("{id}.webm", "decode", "cannot open the file"),
    "template_not_in_labels": ("{id}.webm", "read", "is not in the labels JSON"),
    "entry_without_id": ("train.json[{index}]", "read", "lacks 'id' or 'template'"),
}


@pytest.mark.parametrize("backend", ["decord", "opencv"])
def test_ssv2_folder_of_good_and_bad_clips(ray_cluster, tmp_path, backend):
    generate_sample(tmp_path / "s", clips=4, corrupt=5, bridge=False, video_size=(96, 72), workers=1)
    root = tmp_path / "s" / "ssv2"
    corrupt = json.loads(
        (root / "corrupt.json").read_text()
    )  # empty, truncated, not_video, missing, too_short
    entries = json.loads((root / "train.json").read_text())
    good = {e["id"] for e in entries} - set(corrupt)
    bad = dict(corrupt)
    donor = entries[0]
    for n, (kind, data) in enumerate(
        [
            ("no_frames", NO_FRAMES_Y4M),
            ("huge", HUGE_Y4M),
            ("garbage", GARBAGE),
            ("template_not_in_labels", None),
        ]
    ):
        clip_id = str(200000 + n)
        video = root / "videos" / f"{clip_id}.webm"
        if data is None:
            shutil.copy(root / "videos" / f"{donor['id']}.webm", video)  # a good video, a wrong label
            entries.append({**donor, "id": clip_id, "template": "Juggling [something]"})
        else:
            video.write_bytes(data)
            entries.append({**donor, "id": clip_id})
        bad[clip_id] = kind
    entries.append({"label": "no id", "template": donor["template"]})
    bad[f"{root / 'train.json'}[{len(entries) - 1}]"] = "entry_without_id"
    (root / "train.json").write_text(json.dumps(entries))

    pairs, rejects, summary = _prepare(
        dataset_section(tmp_path / "s", "ssv2"), tmp_path / "out", decode={"backend": backend, "workers": 2}
    )
    assert {r["clip_id"] for r in pairs} == good  # every good clip kept
    assert len(pairs) == 2 * len(good)
    assert set(rejects) == set(bad)  # every bad entry is one reject row
    for key, kind in bad.items():
        suffix, stage, fragment = SSV2_BAD[kind]
        row = rejects[key]
        assert row["path"].endswith(suffix.format(id=key, index=len(entries) - 1)), (kind, row)
        stages = (stage,) if isinstance(stage, str) else stage
        assert row["stage"] in stages and fragment in row["reason"] and row["reason"], (kind, row)
    assert (summary["clips_kept"], summary["clips_rejected"]) == (len(good), len(bad))
    print(json.dumps({bad[k]: r["reason"] for k, r in rejects.items()}, indent=1))


def test_bridge_folder_of_good_and_bad_trajectories(ray_cluster, tmp_path):
    generate_sample(tmp_path / "s", clips=3, corrupt=1, ssv2=False, bridge_size=(48, 48), bridge_frames=12)
    root = tmp_path / "s" / "bridge"
    corrupt = json.loads((root / "corrupt.json").read_text())  # one trajectory without policy_out.pkl
    trajs = sorted(p.parent.relative_to(root).as_posix() for p in root.rglob("lang.txt"))
    good = set(trajs) - set(corrupt)
    donor = root / sorted(good)[0]
    group = donor.parent

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    spoilers = {
        "lang_not_utf8": (
            lambda t: (t / "lang.txt").write_bytes(b"move the caf\xe9 block left\n"),
            "read",
            "lang.txt is not valid UTF-8",
        ),
        "lang_empty": (lambda t: (t / "lang.txt").write_text("\n"), "label", "empty instruction"),
        "no_camera": (lambda t: shutil.rmtree(t / "images0"), "read", "camera folder images0/ not found"),
        "no_frames": (
            lambda t: [p.unlink() for p in (t / "images0").glob("*.jpg")],
            "decode",
            "no im_<t>.jpg frames",
        ),
        "frame_gap": (lambda t: (t / "images0" / "im_5.jpg").unlink(), "decode", "frames missing in"),
        "corrupt_frame": (
            lambda t: (t / "images0" / "im_0.jpg").write_bytes(GARBAGE),
            "decode",
            "im_0.jpg is not a readable image",
        ),
        "actions_mismatch": (
            lambda t: (t / "policy_out.pkl").write_bytes(pickle.dumps([{"actions": np.zeros(7)}] * 4)),
            "decode",
            "policy_out.pkl has 4 actions for 12 frames (expected 11)",
        ),
        "actions_run_code": (
            lambda t: (t / "policy_out.pkl").write_bytes(pickle.dumps([{"actions": Evil()}])),
            "decode",
            "refusing to load posix.system",
        ),
    }
    expected = {rel: ("decode", "policy_out.pkl not found") for rel in corrupt}
    for n, (kind, (spoil, stage, reason)) in enumerate(spoilers.items()):
        traj = group / f"traj{100 + n}_{kind}"
        shutil.copytree(donor, traj)
        spoil(traj)
        expected[traj.relative_to(root).as_posix()] = (stage, reason)

    pairs, rejects, summary = _prepare({"format": "bridge", "root": str(root)}, tmp_path / "out")
    assert {r["clip_id"] for r in pairs} == good
    assert set(rejects) == set(expected)
    for rel, (stage, reason) in expected.items():
        row = rejects[rel]
        assert rel in row["path"] and row["stage"] == stage and reason in row["reason"], (rel, row)
    assert (summary["clips_kept"], summary["clips_rejected"]) == (len(good), len(expected))


def test_manifest_of_good_and_bad_clips(ray_cluster, tmp_path):
    generate_sample(tmp_path / "s", clips=3, bridge=False, video_size=(96, 72), workers=1)
    videos = tmp_path / "s" / "ssv2" / "videos"
    clips = tmp_path / "clips"
    clips.mkdir()
    good = []
    for n, video in enumerate(sorted(videos.glob("*.webm"))):
        shutil.copy(video, clips / f"good{n}.webm")
        good.append(f"good{n}")
    write(clips / "empty.webm", b"")
    write(clips / "huge.webm", HUGE_Y4M)
    write(clips / "noframes.webm", NO_FRAMES_Y4M)
    shutil.copy(clips / "good0.webm", clips / "latin1.webm")
    shutil.copy(clips / "good0.webm", clips / "blank.webm")
    lines = [b"path,instruction,label"]
    lines += [f"{c}.webm,push the box left,push/left".encode() for c in good]
    bad = {
        "empty": (b"empty.webm,push it,push/left", "decode", "file is empty (0 bytes)"),
        "huge": (b"huge.webm,push it,push/left", "decode", "frames are 5000x4000, above decode.max_pixels"),
        "noframes": (b"noframes.webm,push it,push/left", "decode", "the clip has no frames"),
        "gone": (b"gone.webm,push it,push/left", "read", "video file not found"),
        "latin1": (b"latin1.webm,push the caf\xe9 box,", "read", "instruction is not valid UTF-8"),
        "blank": (b"blank.webm,,", "label", "empty instruction"),
    }
    lines += [line for line, _, _ in bad.values()]
    lines += [b",push it,push/left"]  # a row without a path: no clip id
    manifest = write(tmp_path / "clips.csv", b"\n".join(lines) + b"\n")

    pairs, rejects, summary = _prepare(
        {"format": "manifest", "manifest": str(manifest), "root": str(clips)}, tmp_path / "out"
    )
    assert {r["clip_id"] for r in pairs} == set(good)
    assert {r["instruction"] for r in pairs} == {"push the box left"}
    assert set(rejects) == set(bad) | {f"{manifest}:{len(lines)}"}
    for clip_id, (_, stage, reason) in bad.items():
        row = rejects[clip_id]
        assert (
            row["path"].endswith(f"{clip_id}.webm") and row["stage"] == stage and reason in row["reason"]
        ), row
    assert rejects[f"{manifest}:{len(lines)}"]["reason"] == "row has an empty path"
    assert summary["clips_kept"] == len(good)


def test_a_config_file_of_the_wrong_shape_names_its_key(tmp_path, capsys):
    """A YAML mapping whose section is a scalar, and a list where a number goes."""
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"pairs": 64, "dataset": {"format": "bridge", "root": "."}}))
    status, _, err = run_cli(capsys, ["prepare", "-c", str(path)])
    assert_one_error_line(status, err, "prepare", ["pairs: expected a mapping of PairsConfig fields, got 64"])
    path.write_text(yaml.safe_dump({"optim": {"betas": 0.9}}))
    status, _, err = run_cli(capsys, ["stage1", "-c", str(path)])
    assert_one_error_line(status, err, "stage1", ["optim.betas: expected a list, got 0.9"])
