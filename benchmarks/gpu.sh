#!/usr/bin/env bash
# The GPU path, one prepared run of under 9 minutes on one H100 (see benchmarks/gpu_bench.py):
#   1. stage-1 training of the paper LAM: samples/s and MFU at batch 12 (the paper's per GPU), 48, 96, 192
#   2. the same through torch.compile, at batch 96 (each new batch size would compile again)
#   3. one stage-2 step of the 7B-shaped policy (bf16, built on the GPU): step time and peak memory
#   4. the stage-1 and stage-2 input paths per CPU core of this host, pinned (benchmarks/bench_input.py;
#      needs OpenCV as well; OUT_DIR/input_path.json)
#
#   bash benchmarks/gpu.sh [OUT_DIR]        (default: benchmarks/gpu_results)
#
# Needs torch with CUDA, DeepSpeed and transformers (no Ray or install of this package: the repo root
# goes on PYTHONPATH). Each part runs in its own process under its own time limit; results are written
# to OUT_DIR/gpu_results.{json,md} after every measurement, so a part that runs out of time still
# leaves its numbers. Set PYTHON to choose the interpreter, GPU_BENCH_ARGS to pass more options
# (e.g. "--peak-tflops 756" on an H100 PCIe).
set -u
cd "$(dirname "$0")/.."
OUT=${1:-benchmarks/gpu_results}
PY=${PYTHON:-python3}
EXTRA=${GPU_BENCH_ARGS:-}
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
mkdir -p "$OUT"
rm -f "$OUT/gpu_results.json"
status=0

part() {  # part LIMIT_SECONDS ARGS...: SIGINT at the limit (the script saves and exits), KILL 10 s later
    local limit=$1
    shift
    echo "== gpu_bench.py $* (limit ${limit}s)"
    # shellcheck disable=SC2086
    timeout --signal=INT --kill-after=10 "$limit" "$PY" benchmarks/gpu_bench.py --out "$OUT" "$@" $EXTRA
    local rc=$?
    if [ "$rc" -ne 0 ]; then
        echo "   ended with status $rc (124/130: time limit); what it measured is in $OUT"
        status=1
    fi
}

nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv,noheader || true
# Worst case 110 + 160 + 160 + 60 s and 4 x 10 s of grace: 8.8 minutes.
part 110 --part stage1
part 160 --part stage1 --compile --batches 96
part 160 --part stage2
echo "== bench_input.py (limit 60s)"
timeout --kill-after=10 60 "$PY" benchmarks/bench_input.py --seconds 1 --out "$OUT/input_path.json" ||
    { echo "   the input-path figures did not finish"; status=1; }
"$PY" benchmarks/gpu_bench.py --out "$OUT" --render
exit $status
