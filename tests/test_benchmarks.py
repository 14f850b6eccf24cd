"""The benchmarks, so they cannot rot: the FLOP count behind the GPU script's MFU against torch's own
counter, the GPU script's dry run and its code path on CPU, the peak-memory sampler, and
``python -m benchmarks --quick`` writing its table with every row. No timing is asserted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.common import Figure, WorkerMemory, figures_of, finite_positive, markdown_table, row, steady
from benchmarks.flops import counted_flops, forward_flops, lam_step_flops
from conla.models.lam import lam_config

REPO = Path(__file__).resolve().parents[1]
REAL_CLIPS = REPO.parent / "shared" / "data" / "ssv2" / "webm_clips"
ENV = {**os.environ, "RAY_DATA_DISABLE_PROGRESS_BARS": "1", "PYTHONPATH": str(REPO)}


def run(args: list[str], cwd: Path, timeout: int) -> subprocess.CompletedProcess:
    done = subprocess.run(
        [sys.executable, *args], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=timeout
    )
    assert done.returncode == 0, (done.stdout[-2000:], done.stderr[-4000:])
    return done


# ----------------------------------------------------------------------------- FLOPs


def test_a_run_with_no_more_intervals_than_its_warm_up_still_gives_a_median():
    # A loaded machine's quick run: the figures of each timed interval, the first one warm-up.
    assert steady([3.0, 5.0, 7.0], "run") == [5.0, 7.0]
    assert steady([3.0], "run") == [3.0]  # rather than an empty list (no median for empty data)
    assert steady([3.0, 5.0], "run", warmup=2) == [3.0, 5.0]
    with pytest.raises(ValueError, match="plain loop.*no timed interval"):
        steady([], "plain loop")


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"disentangle": False},
        {"mlp_ratio": 2.0, "num_tokens": 8, "codebook_size": 16},
        {"quantizer": "nsvq"},
        {"image_size": 128},  # an 8x8 grid: the two-conv stack down to 2x2, as the paper preset
        {"image_size": 128, "disentangle": False},
    ],
)
@pytest.mark.parametrize("reverse", [True, False])
def test_flop_formula_equals_flop_counter_on_small_presets(overrides, reverse):
    cfg = lam_config("debug", **overrides)
    assert forward_flops(cfg, 6, reverse=reverse) == counted_flops(cfg, 6, reverse=reverse)


def test_flop_formula_at_the_paper_preset_matches_the_counter_on_meta():
    cfg = lam_config("paper")
    assert forward_flops(cfg, 12, losses=False) == counted_flops(cfg, 12, device="meta")
    parts = forward_flops(cfg, 96, detail=True)
    assert parts["total"] == sum(v for k, v in parts.items() if k != "total")
    assert lam_step_flops(cfg, 96) == 3 * parts["total"]
    # Training counts 3 x forward; torch's counter on a real backward gives a little less (the frames
    # need no gradient, nor does the nearest-code search).
    small = lam_config("debug")
    ratio = counted_flops(small, 4, backward=True) / counted_flops(small, 4)
    assert 2.5 < ratio <= 3.0


# ----------------------------------------------------------------------------- the GPU script on CPU


def test_gpu_dry_run_prints_flops_and_plan_without_a_gpu(tmp_path):
    done = run(["benchmarks/gpu_bench.py", "--dry-run", "--out", str(tmp_path)], REPO, 300)
    plan = json.loads((tmp_path / "gpu_plan.json").read_text())
    assert plan == json.loads(done.stdout)
    assert plan["flop_check"]["agree"]
    assert plan["attention_audit"]["uses_sdpa"], plan["attention_audit"]
    step = plan["flops"]["96"]["step_tflop"]
    assert step == pytest.approx(lam_step_flops(lam_config("paper"), 96) / 1e12)
    stage2 = plan["stage2"]
    assert 7.0e9 < stage2["params_total"] < 7.1e9  # LLaVA-1.5-7B, on the meta device
    assert stage2["params_trained"] < stage2["params_total"] / 5
    assert stage2["full_adamw_model_states_gib"] > 80  # why the step freezes most layers
    assert len(plan["steps"]) == 2


@pytest.mark.slow
def test_gpu_bench_code_path_runs_on_cpu_with_tiny_presets(tmp_path):
    run(
        [
            "benchmarks/gpu_bench.py",
            "--device=cpu",
            "--lam-preset=debug",
            "--policy-preset=debug",
            "--batches=2",
            "--warmup=1",
            "--max-steps=3",
            "--seconds=1",
            "--stage2-train-layers=1",
            "--stage2-batch=2",
            "--stage2-steps=1",
            f"--out={tmp_path}",
        ],
        REPO,
        600,
    )
    results = json.loads((tmp_path / "gpu_results.json").read_text())
    eager, synced = results["stage1"]  # the batch, then again with the worker loop's device syncs
    assert [eager["variant"], synced["variant"]] == ["eager", "eager + trainer's syncs"]
    for r in (eager, synced):
        assert r["attention"] == "flash" and finite_positive([r["samples_per_s"], r["step_tflop"]])
        assert r["engine"] == "DeepSpeedEngine"  # conla stage1's worker loop, not a loop of its own
    assert results["stage1_kernels"]["attention"]
    assert results["stage2"]["status"] == "done" and results["stage2"]["step_s_median"] > 0
    assert "## Stage 2" in (tmp_path / "gpu_results.md").read_text()


def test_gpu_script_is_valid_bash():
    subprocess.run(["bash", "-n", str(REPO / "benchmarks" / "gpu.sh")], check=True)


# ----------------------------------------------------------------------------- helpers


def test_worker_memory_reads_the_high_water_mark_of_ray_processes(tmp_path):
    # A child whose process title starts with "ray::" (as Ray's workers' do) touches 150 MiB, frees it.
    code = "import time; b = b'1' * (150 * 2**20); del b; time.sleep(1.5)"
    with WorkerMemory(interval=0.1) as mem:
        subprocess.run(["bash", "-c", f'exec -a "ray::FakeWorker" {sys.executable} -c "{code}"'], check=True)
    assert mem.peak_mib("FakeWorker") >= 150
    assert mem.peak_mib("NoSuchRole") is None


def test_table_rows_and_figures():
    ratio = Figure.of([1.5, 1.7, 1.6])
    assert (ratio.median, ratio.low, ratio.high, ratio.n) == (1.6, 1.5, 1.7, 3)
    r = row("k", "g", "thing", "work", Figure.of([2.0]), "s", Figure.of([3.2]), ratio, goal=1.6)
    assert r["met"] and finite_positive(figures_of(r))
    table = markdown_table([r, row("m", "g", "memory", "w", Figure.of([512.0]), "MiB")])
    assert "| thing | work | 2.00 s | 3.20 s | 1.60x (1.50-1.70) | >= 1.60x | yes |" in table
    assert "| memory | w | 512 MiB | - | - | - | - |" in table


@pytest.mark.parametrize(
    "script",
    [
        "bench_prepare.py",
        "bench_stage1.py",
        "bench_gather.py",
        "bench_latents.py",
        "bench_decoding.py",
        "bench_serve.py",
        "gpu_bench.py",
        "bench_input.py",
        "bench_paper_cpu.py",
        "bench_bridge.py",
        "bench_policy_cpu.py",
        "bench_allreduce.py",
        "bench_conv_stack.py",
    ],
)
def test_each_benchmark_still_runs_on_its_own(script, tmp_path):
    assert "usage:" in run([str(REPO / "benchmarks" / script), "--help"], tmp_path, 120).stdout


def test_input_path_benchmark_gives_cores_per_gpu_for_both_stages(tmp_path):
    out = tmp_path / "input.json"
    run([str(REPO / "benchmarks" / "bench_input.py"), "--seconds=0.05", f"--out={out}"], tmp_path, 300)
    result = json.loads(out.read_text())
    demand = result["demand"]
    # One H100 at 40% MFU of 989.4 TFLOP/s, over the paper preset's FLOPs a pair a step.
    per_pair = lam_step_flops(lam_config("paper"), 96) / 96
    assert demand["stage1_samples_per_s"] == pytest.approx(0.4 * 989.4e12 / per_pair)
    assert {r["stage"] for r in result["rows"]} == {"stage1", "stage2"}
    for r in result["rows"]:
        assert finite_positive([r["samples_per_s_per_core"], r["kib_per_frame"]]), r
        want = demand[f"{r['stage']}_samples_per_s"]
        assert r["cores_per_gpu"] == pytest.approx(want / r["samples_per_s_per_core"])
    raw = [r for r in result["rows"] if r["path"].startswith("raw")]
    assert raw and all(r["kib_per_frame"] == 192.0 for r in raw)  # 256 x 256 x 3 bytes, undecoded


BRIDGE_SAMPLE = REPO.parent / "shared" / "data" / "bridge"


@pytest.mark.skipif(not (BRIDGE_SAMPLE / "raw_sample").is_dir(), reason="needs ../shared/data/bridge")
def test_bridge_decode_benchmark_counts_the_frames_each_pair_needs(tmp_path):
    out = tmp_path / "bridge.json"
    run([str(REPO / "benchmarks" / "bench_bridge.py"), "--rounds=1", f"--out={out}"], tmp_path, 300)
    result = json.loads(out.read_text())
    for name in ("stored", "640x480"):
        r = result[name]
        # 25 trajectories of 10 frames; at k = 5 every start gives a pair: 5 pairs from 10 frames each.
        assert (r["trajectories"], r["pairs"], r["frames_decoded"]) == (25, 125, 250), r
        assert r["frames_per_pair"] == 2.0
        assert finite_positive([r["pairs_per_core_s"], r["cpu_s"]])
    # The second pass decodes V2-sized camera frames, the first the sample's own (no timing asserted).
    assert result["stored"]["stored_size"] == [64, 64] and result["640x480"]["stored_size"] == [640, 480]


def test_the_7b_step_is_extrapolated_from_the_shortened_copies_layer_by_layer():
    from benchmarks.bench_policy_cpu import LM_LAYERS, VISION_LAYERS, extrapolate

    # t(L, V) = 2 + 3 L + 0.5 V, measured at (1, 1), (2, 1), (1, 2).
    rows = [
        {"text_layers": t, "vision_layers": v, "cpu_s": 2 + 3 * t + 0.5 * v}
        for t, v in ((1, 1), (2, 1), (1, 2))
    ]
    e = extrapolate(rows, "cpu_s")
    assert (e["fixed"], e["per_text_layer"], e["per_vision_layer"]) == pytest.approx((2, 3, 0.5))
    assert e["full_step"] == pytest.approx(2 + 3 * LM_LAYERS + 0.5 * VISION_LAYERS)
    assert (LM_LAYERS, VISION_LAYERS) == (32, 24)  # Llama-2-7B, CLIP ViT-L/14


# ----------------------------------------------------------------------------- the whole table, quick mode


@pytest.mark.slow
def test_python_m_benchmarks_quick_writes_every_row(tmp_path):
    done = run(["-m", "benchmarks", "--quick", "--out", str(tmp_path)], REPO, 900)
    report = json.loads((tmp_path / "results.json").read_text())
    markdown = (tmp_path / "results.md").read_text()
    assert not report["errors"], report["errors"]
    keys = {r["key"] for r in report["rows"]}
    expected = {
        "decode_synthetic",
        "label",
        "memory_decode_synthetic",
        "memory_label",
        "stage1_debug",
        "stage1_debug_2v1",
        "memory_train_debug_1w",
        "memory_train_debug_2w",
        "latents_debug",
        "memory_latents_debug",
        "stage1_gather_debug",
        "decoding_debug_latent_b1",
        "decoding_debug_action_b1",
        "serve_debug",
    }
    if REAL_CLIPS.is_dir():
        expected |= {"decode_real", "memory_decode_real"}
    assert expected <= keys, expected - keys
    goals = {r["key"]: r["goal"] for r in report["rows"]}
    assert goals["decode_synthetic"] == 1.6 and goals["label"] == 1.5
    assert goals["stage1_debug"] == 0.9 and goals["latents_debug"] == 0.9
    for r in report["rows"]:
        assert finite_positive(figures_of(r)), r
        assert r["what"] in markdown
        if r["key"].startswith("memory_"):
            assert r["unit"] == "MiB" and r["pipeline"]["median"] > 50  # a Python process with torch or spaCy
        else:
            assert r["ratio"] is not None
    assert markdown_table(report["rows"]) in markdown and markdown_table(report["rows"]) in done.stdout
    assert report["machine"]["cores"] >= 1 and report["repeats"] == 1


def test_the_laq_shaped_model_costs_what_issue_18_counts_for_lapas_laq_and_trains():
    # The LAQ side of the paper-preset comparison (bench_paper_cpu.py --laq) is only fair if it does
    # LAQ's work: 463 GFLOP a batch-2 step, as issue 18 counted LAPA's own code.
    import torch

    from benchmarks.laq_shape import LAQShape, LAQShapedModel, step_flops

    assert step_flops() / 1e9 == pytest.approx(463, rel=0.005)
    torch.manual_seed(0)
    tiny = LAQShape(
        dim=32, heads=2, dim_head=16, image_size=64, patch_size=8, spatial_depth=1, temporal_depth=1
    )
    model = LAQShapedModel(tiny)
    o_t = torch.rand(2, 3, 64, 64)
    o_tk = (o_t + 0.1).clamp(0, 1)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        loss = model(o_t, o_tk)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.25 * losses[0]
    # Every weight trains, but the context norms of the self-attention layers (LAQ's have them too).
    unused = [n for n, p in model.named_parameters() if p.grad is None]
    assert unused and all(n.endswith(".attn.context_norm.gain") for n in unused)
