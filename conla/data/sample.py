"""Synthetic sample data in the real SSv2 and BridgeData V2 layouts, with recorded ground-truth motion.

Each clip shows one object moved in one known direction (left, right, up, down, toward or away from
the camera) by a hand (SSv2) or a gripper (Bridge) among distractors: a textured background that drifts
and changes tint, a global illumination ramp with flicker, per-frame camera shake of a few pixels and
one or two distractor shapes with their own motion. Everything is drawn with numpy + cv2 and is
deterministic from ``seed``: same seed, byte-identical JPEGs, JSON and pickles (VP9 bytes may differ,
the drawn frames do not). Sets whose clips share exactly the scene or exactly the motion (for the
counterfactual measure of ``conla evaluate``) are :mod:`conla.data.counterfactual`.

Layout written by :func:`generate_sample` under ``out``::

    README.md
    ssv2/labels.json                  {"Moving something up": "2", ...}   (template without brackets -> index)
    ssv2/train.json                   [{"id", "label", "template", "placeholders"}, ...]
    ssv2/videos/<id>.webm             VP9 WebM (default 48 frames, 12 fps, 160x120)
    ssv2/videos/<id>.motion.json      ground truth (below)
    ssv2/corrupt.json                 {id: kind} of the intentionally bad entries (corrupt > 0)
    bridge/<scene>/<task>/<date>/raw/traj_group0/traj<N>/
        images0/im_<t>.jpg  lang.txt  policy_out.pkl  obs_dict.pkl  agent_data.pkl  motion.json
    bridge/corrupt.json               {trajectory path relative to bridge/: kind}
    manifest/clips.csv                path,instruction,label,start,end: segments of long videos (seconds)
    manifest/videos/long<N>.webm      VP9 WebM, 3 scenes of ``frames`` frames back to back, one per segment
    manifest/corrupt.json             {CSV line: kind} of the intentionally bad rows (corrupt > 0)

Axis convention (``unit_vector``, Bridge ``state`` and ``actions`` xyz), camera-aligned:
x = image right, y = away from the camera (depth), z = up. So left = (-1, 0, 0), right = (1, 0, 0),
up = (0, 0, 1), down = (0, 0, -1), toward = (0, -1, 0), away = (0, 1, 0). Pixel quantities
(``object_xy``, ``hand_xy``, ``shake_xy``) are image coordinates: x right, y DOWN, in pixels.
``object_xy`` is the object centre in the scene before camera shake; where it appears in the frame is
``object_xy_image = object_xy + shake_xy``. ``object_scale`` is the object's size relative to its
size at scale 1 (``half_size_px``); toward grows it, away shrinks it, at a fixed image position.
``hand_xy`` is the palm centre (SSv2) or the gripper's wrist (Bridge), in scene pixels like
``object_xy``; ``illumination`` is the per-frame gain applied to the whole frame (the object's colour in
frame t is about ``illumination[t] * object.bgr``).

Bridge ``state`` is [x, y, z, roll, pitch, yaw, gripper] of the end effector, which holds the object.
With (u, v) = ``object_xy``: x = (u - W/2) * metres_per_px, z = (H/2 - v) * metres_per_px and
y = depth_m / object_scale (the camera distance, pinhole model); rpy is constant; gripper 1 = open,
0 = closed (open at the first and last step). ``actions[t]`` = [state[t+1, :6] - state[t, :6],
state[t+1, 6]]: xyz delta, rpy delta, gripper.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from conla.config import UserError
from conla.data.scene import DIRECTIONS, Scene, balanced_directions

# Real SSv2 templates, one per direction; our own small vocabulary indexed 0..5 in DIRECTIONS order.
SSV2_TEMPLATES = {
    "left": "Pushing [something] from right to left",
    "right": "Pushing [something] from left to right",
    "up": "Moving [something] up",
    "down": "Moving [something] down",
    "toward": "Moving [something] towards the camera",
    "away": "Moving [something] away from the camera",
}
# The templates of a hand that pulls (Scene.pulls, only with hidden cues); up and down keep "Moving".
SSV2_PULL_TEMPLATES = {
    "left": "Pulling [something] from right to left",
    "right": "Pulling [something] from left to right",
}
BRIDGE_INSTRUCTIONS = {
    "left": ("move the {} to the left", "push the {} left", "slide the {} to the left side"),
    "right": ("push the {} to the right", "move the {} right", "slide the {} to the right side"),
    "up": ("lift the {} up", "raise the {}", "pick up the {}"),
    "down": ("put the {} down", "lower the {}", "place the {} down on the table"),
    "toward": ("pull the {} toward the camera", "bring the {} closer", "pull the {} back"),
    "away": ("push the {} forward", "push the {} away from the camera", "move the {} away"),
}
BRIDGE_SCENE = "synthetic_kitchen"
BRIDGE_DATE = "2026-01-01_00-00-00"
BRIDGE_EPOCH = 1767225600.0  # 2026-01-01T00:00:00Z
BRIDGE_FPS = 5
CORRUPT_KINDS = ("empty", "truncated", "not_video", "missing", "too_short")
TOO_SHORT_FRAMES = 10


def write_json(path: Path, obj: Any, indent: int | None = 1) -> None:
    path.write_text(json.dumps(obj, indent=indent) + "\n")


def write_webm(path: Path, frames: list[np.ndarray], fps: int) -> None:
    """Write BGR frames as VP9 WebM."""
    from conla.logs import quiet_native_stderr

    h, w = frames[0].shape[:2]
    # OpenCV's FFmpeg backend prints "tag 'VP90' is not supported with codec id ... 'webm / WebM'"
    # from C for any fourcc (WebM has no codec tags) and then writes VP9 all the same.
    with quiet_native_stderr():
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"VP90"), fps, (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"cv2 cannot write VP9 WebM to {path}")
    for f in frames:
        writer.write(f)
    writer.release()


def _ssv2_clip(
    videos: Path,
    i: int,
    kind: str | None,
    direction: str,
    seed: int,
    size,
    frames: int,
    fps: int,
    hide_cues: bool = False,
    constant_light: bool = False,
):
    """Write SSv2 clip ``i`` (good, or bad of the given ``kind``) and return its train.json entry."""
    n = TOO_SHORT_FRAMES if kind == "too_short" else frames
    rng = np.random.default_rng([seed, 1, i])
    scene = Scene(rng, direction, size, n, "hand", hide_cues=hide_cues, constant_light=constant_light)
    clip_id = str(100000 + i)
    path = videos / f"{clip_id}.webm"
    if kind in (None, "too_short", "truncated"):
        write_webm(path, [scene.frame(t) for t in range(n)], fps)
    if kind is None:
        write_json(videos / f"{clip_id}.motion.json", scene.motion("ssv2", clip_id, fps))
    elif kind == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: int(0.3 * len(data))])
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "not_video":
        path.write_text("this is a text file, not a video\n")
    return ssv2_entry(clip_id, scene)


def ssv2_entry(clip_id: str, scene: Scene) -> dict[str, Any]:
    """The train.json entry of a clip showing ``scene``: the template of its direction, filled with its object."""
    pulled = SSV2_PULL_TEMPLATES.get(scene.direction) if scene.pulls else None
    template = pulled or SSV2_TEMPLATES[scene.direction]
    label = template.replace("[something]", scene.name).lower()
    return {"id": clip_id, "label": label, "template": template, "placeholders": [scene.name]}


def ssv2_labels(hide_cues: bool = False) -> dict[str, str]:
    """The sample's labels.json: template without brackets -> index, in DIRECTIONS order (with
    ``hide_cues`` the two pulling templates follow, as 6 and 7)."""
    templates = [SSV2_TEMPLATES[d] for d in DIRECTIONS]
    templates += list(SSV2_PULL_TEMPLATES.values()) if hide_cues else []
    return {t.replace("[", "").replace("]", ""): str(i) for i, t in enumerate(templates)}


def _ssv2(
    root: Path,
    clips: int,
    seed: int,
    corrupt: int,
    size,
    frames: int,
    fps: int,
    workers: int,
    hide_cues: bool = False,
    constant_light: bool = False,
):
    videos = root / "videos"
    videos.mkdir(parents=True)
    write_json(root / "labels.json", ssv2_labels(hide_cues))
    dirs = balanced_directions(clips, np.random.default_rng([seed, 1])) + [
        DIRECTIONS[k % 6] for k in range(corrupt)
    ]
    kinds = [None] * clips + [CORRUPT_KINDS[k % len(CORRUPT_KINDS)] for k in range(corrupt)]
    # VP9 encoding dominates and cv2 releases the GIL while encoding, so clips are written in threads.
    with ThreadPoolExecutor(max(1, workers)) as pool:
        jobs = [
            pool.submit(
                _ssv2_clip, videos, i, kind, dirs[i], seed, size, frames, fps, hide_cues, constant_light
            )
            for i, kind in enumerate(kinds)
        ]
        entries = [j.result() for j in jobs]
    write_json(root / "train.json", entries)
    bad = {e["id"]: kind for e, kind in zip(entries, kinds, strict=True) if kind is not None}
    if corrupt:
        write_json(root / "corrupt.json", bad)
    return {"root": str(root), "videos": clips, "entries": len(entries), "corrupt": len(bad)}


MANIFEST_VIDEOS = 2
SEGMENTS_PER_VIDEO = 3


def _manifest(root: Path, seed: int, corrupt: int, size, frames: int, fps: int) -> dict[str, Any]:
    """Long videos of several scenes cut together and a CSV manifest with one segment per scene, in
    seconds (Ego4D / EPIC-Kitchens style). With ``corrupt`` two bad rows follow: a segment that ends
    after its video and one whose start is not before its end."""
    import csv

    videos = root / "videos"
    videos.mkdir(parents=True)
    n = MANIFEST_VIDEOS * SEGMENTS_PER_VIDEO
    dirs = balanced_directions(n, np.random.default_rng([seed, 3]))
    rows: list[dict[str, Any]] = []
    for v in range(MANIFEST_VIDEOS):
        name = f"videos/long{v}.webm"
        drawn = []
        for s in range(SEGMENTS_PER_VIDEO):
            i = v * SEGMENTS_PER_VIDEO + s
            scene = Scene(np.random.default_rng([seed, 3, i]), dirs[i], size, frames, "hand")
            drawn += [scene.frame(t) for t in range(frames)]
            entry = ssv2_entry(f"long{v}-{s}", scene)
            rows.append(
                {
                    "path": name,
                    "instruction": entry["label"],
                    "label": entry["template"].replace("[", "").replace("]", ""),
                    "start": round(s * frames / fps, 3),
                    "end": round((s + 1) * frames / fps, 3),
                }
            )
        write_webm(root / name, drawn, fps)
    bad = {}
    if corrupt:
        length = round(SEGMENTS_PER_VIDEO * frames / fps, 3)
        extra = [
            ("past_the_end", {**rows[0], "start": length - 1, "end": length + 2}),
            ("start_after_end", {**rows[1], "start": 2.0, "end": 1.0}),
        ]
        for kind, row in extra:
            rows.append(row)
            bad[str(len(rows) + 1)] = kind  # the CSV line: the header is line 1
    with open(root / "clips.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["path", "instruction", "label", "start", "end"])
        writer.writeheader()
        writer.writerows(rows)
    if corrupt:
        write_json(root / "corrupt.json", bad)
    return {
        "root": str(root),
        "videos": MANIFEST_VIDEOS,
        "segments": len(rows) - len(bad),
        "corrupt": len(bad),
    }


def task_folder(instruction: str) -> str:
    """'move the red block to the left' -> 'move_the_red_block_to_the_left'."""
    return re.sub(r"[^a-z0-9]+", "_", instruction.lower()).strip("_")


def _bridge(root: Path, clips: int, seed: int, corrupt: int, size, frames: int) -> dict[str, Any]:
    root.mkdir(parents=True)
    w, h = size
    mpp = 0.3 / w  # the frame spans 30 cm
    depth = 0.4  # camera distance of the object at scale 1
    dirs = balanced_directions(clips, np.random.default_rng([seed, 2])) + (["left"] if corrupt else [])
    per_task: dict[str, int] = {}
    bad = {}
    for i, direction in enumerate(dirs):
        rng = np.random.default_rng([seed, 2, i])
        scene = Scene(rng, direction, size, frames, "gripper")
        instruction = str(rng.choice(BRIDGE_INSTRUCTIONS[direction])).format(
            scene.name.replace("box", "block")
        )
        task = task_folder(instruction)
        n = per_task[task] = per_task.get(task, -1) + 1
        rel = f"{BRIDGE_SCENE}/{task}/{BRIDGE_DATE}/raw/traj_group0/traj{n}"
        traj = root / rel
        (traj / "images0").mkdir(parents=True)
        for t in range(frames):
            cv2.imwrite(str(traj / "images0" / f"im_{t}.jpg"), scene.frame(t))
        (traj / "lang.txt").write_text(f"{instruction}\nconfidence: 1\n")

        state = np.zeros((frames, 7))
        state[:, 0] = (scene.x - w / 2) * mpp
        state[:, 1] = depth / scene.scale
        state[:, 2] = (h / 2 - scene.y) * mpp
        state[:, 3:6] = rng.uniform(-0.05, 0.05, 3)
        state[:, 6] = 0.0
        state[[0, -1], 6] = 1.0
        actions = [
            {"actions": np.concatenate([state[t + 1, :6] - state[t, :6], state[t + 1, 6:]])}
            for t in range(frames - 1)
        ]
        obs = {
            "state": state,
            "full_state": state.copy(),
            "time_stamp": [BRIDGE_EPOCH + i * 60.0 + t / BRIDGE_FPS for t in range(frames)],
        }
        for name, obj in (("obs_dict", obs), ("agent_data", {"traj_ok": True}), ("policy_out", actions)):
            with open(traj / f"{name}.pkl", "wb") as f:
                pickle.dump(obj, f, protocol=4)
        motion = scene.motion("bridge", rel, BRIDGE_FPS)
        motion.update(
            {
                "instruction": instruction,
                "metres_per_px": mpp,
                "depth_m": depth,
                "actions": "xyz delta (m, axes above), rpy delta (rad), gripper (1 open, 0 closed)",
            }
        )
        write_json(traj / "motion.json", motion)
        if i >= clips:
            (traj / "policy_out.pkl").unlink()
            bad[rel] = "missing_policy_out"
    if corrupt:
        write_json(root / "corrupt.json", bad)
    return {"root": str(root), "trajectories": len(dirs), "corrupt": len(bad)}


README = """# Synthetic ConLA sample data

Generated by `conla.data.sample.generate_sample(seed={seed})`: NOT real data. Each clip shows one object
moved in one known direction (left, right, up, down, toward, away from the camera) by a hand (ssv2/) or
a gripper (bridge/), among distractors (drifting, tinted background texture; illumination ramp and
flicker; camera shake; independently moving shapes). The ground truth of every clip is in its
`motion.json`; conventions are in the docstring of `conla/data/sample.py`.

- `ssv2/`: Something-Something v2 layout: `labels.json`, `train.json`, `videos/<id>.webm` (VP9),
  `videos/<id>.motion.json`; {ssv2_clips} clips of {frames} frames, {w}x{h} at {fps} fps.
- `bridge/`: BridgeData V2 raw layout:
  `{scene}/<task>/{date}/raw/traj_group0/traj<N>/` with `images0/im_<t>.jpg`, `lang.txt`,
  `policy_out.pkl`, `obs_dict.pkl`, `agent_data.pkl`, `motion.json`; {bridge_clips} trajectories of
  {bridge_frames} frames, {bw}x{bh}.
- `manifest/`: a manifest over long videos: `clips.csv` (path, instruction, label, start, end in
  seconds) with one segment per scene of `videos/long<N>.webm`: {manifest_videos} videos, each of
  {segments} scenes of {frames} frames cut together ({w}x{h} at {fps} fps).
- `*/corrupt.json`: the entries that are bad on purpose ({corrupt} SSv2 entries, kinds cycling through
  {kinds}; one Bridge trajectory without `policy_out.pkl`; two manifest rows: a segment that ends
  after its video, one whose start is not before its end).
"""


def dataset_section(out: str | Path, layout: str) -> dict[str, str]:
    """The prepare job's ``dataset`` section for one layout (``ssv2`` or ``bridge``) of a sample in ``out``."""
    root = Path(out) / layout
    if layout == "ssv2":
        return {
            "format": "ssv2",
            "root": str(root / "videos"),
            "labels": str(root / "labels.json"),
            "annotations": str(root / "train.json"),
        }
    return {"format": "bridge", "root": str(root)}


def run_isolated(function: str, root: Path, *args: Any) -> dict[str, Any]:
    """``function(root, *args)`` (a dotted name; JSON-able arguments and result), in a fresh interpreter
    when decord is loaded: decord bundles its own FFmpeg/libvpx, and once it is loaded cv2's VP9 encoder
    fails in the same process ("ABI version mismatch")."""
    import importlib
    import subprocess

    module, name = function.rsplit(".", 1)
    if "decord" not in sys.modules:
        return getattr(importlib.import_module(module), name)(root, *args)
    code = (
        "import importlib, json, sys; from pathlib import Path; a = json.loads(sys.argv[1]); "
        "f = getattr(importlib.import_module(a[0]), a[1]); print(json.dumps(f(Path(a[2]), *a[3:])))"
    )
    payload = json.dumps([module, name, str(root), *[list(a) if isinstance(a, tuple) else a for a in args]])
    done = subprocess.run([sys.executable, "-c", code, payload], capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"writing the SSv2 videos failed: {done.stderr.strip()[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def generate_sample(
    out: str | Path,
    clips: int = 24,
    seed: int = 0,
    *,
    ssv2: bool = True,
    bridge: bool = True,
    manifest: bool | None = None,
    corrupt: int = 0,
    video_size: tuple[int, int] = (160, 120),
    frames: int = 48,
    fps: int = 12,
    bridge_size: tuple[int, int] = (128, 128),
    bridge_frames: int = 24,
    workers: int | None = None,
    hide_cues: bool = False,
    constant_light: bool = False,
) -> dict[str, Any]:
    """Write ``clips`` SSv2 clips and ``clips`` Bridge trajectories under ``out``, replacing earlier ones,
    and (``manifest``, by default with the SSv2 layout) the manifest of segments of long videos.

    Sizes are (width, height). ``corrupt > 0`` adds that many bad SSv2 entries and one bad Bridge
    trajectory, listed in ``<dataset>/corrupt.json``. ``workers`` threads encode the SSv2 videos
    (default: all cores; the output does not depend on it). ``hide_cues`` draws the SSv2 clips so that
    the first frame does not tell the motion (:class:`conla.data.scene.Scene`; the pulled lateral moves
    get SSv2's "Pulling" templates, so labels.json has 8 classes); ``constant_light`` holds the SSv2
    clips' illumination gain at 1 (a diagnosis, :class:`conla.data.scene.Scene`). Returns a summary with paths,
    counts, seconds.
    """
    workers = workers or os.cpu_count() or 1
    start = time.perf_counter()
    out = Path(out)
    if clips < 1 or corrupt < 0:
        raise UserError(f"clips must be >= 1 and corrupt >= 0, got clips={clips}, corrupt={corrupt}")
    above = next((p for p in (out, *out.parents) if p.exists()), None)
    if above is not None and not above.is_dir():
        raise UserError(f"{above} is a file, not a folder; give a folder for the sample")
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"out": str(out), "seed": seed, **({"cues": "hidden"} if hide_cues else {})}
    summary.update({"light": "constant"} if constant_light else {})
    manifest = ssv2 if manifest is None else manifest
    for name, wanted in (("ssv2", ssv2), ("bridge", bridge), ("manifest", manifest)):
        if wanted and (out / name).exists():
            shutil.rmtree(out / name)
        if wanted and name == "ssv2":
            args = (clips, seed, corrupt, video_size, frames, fps, workers, hide_cues, constant_light)
            summary[name] = run_isolated("conla.data.sample._ssv2", out / name, *args)
        elif wanted and name == "manifest":
            args = (seed, corrupt, video_size, frames, fps)
            summary[name] = run_isolated("conla.data.sample._manifest", out / name, *args)
        elif wanted:
            summary[name] = _bridge(out / name, clips, seed, corrupt, bridge_size, bridge_frames)
    (out / "README.md").write_text(
        README.format(
            seed=seed,
            ssv2_clips=clips if ssv2 else 0,
            frames=frames,
            w=video_size[0],
            h=video_size[1],
            fps=fps,
            scene=BRIDGE_SCENE,
            date=BRIDGE_DATE,
            bridge_clips=clips if bridge else 0,
            bridge_frames=bridge_frames,
            bw=bridge_size[0],
            bh=bridge_size[1],
            corrupt=corrupt,
            kinds=", ".join(CORRUPT_KINDS),
            manifest_videos=MANIFEST_VIDEOS if manifest else 0,
            segments=SEGMENTS_PER_VIDEO,
        )
    )
    summary["seconds"] = round(time.perf_counter() - start, 3)
    return summary
