#!/usr/bin/env bash
# GPU check: the smoke grid and reward learning on CUDA, in under 10 minutes on one GPU machine.
#
# How to run it, from the repository root of a checkout on a machine with an NVIDIA GPU:
#
#     bash benchmarks/gpu_check.sh [OUT]
#
# OUT (default: a new folder under /tmp) receives the results, the cache, one log per step and
# summary.txt. Python: $PY if set, else .venv/bin/python if it exists (`make install`), else python3.
# When that python cannot import genil, or its torch is a CPU-only build, the script installs both into
# OUT/venv (needs the network; your .venv/ is left alone): torch from $TORCH_SPEC (default: the
# CUDA 12.4 wheels), then the project (`pip install -e .[dev]`). To try the script without a GPU:
# DEVICE=cpu runs the steps on the CPU, METHODS="random_reward" narrows the grid, and
# SKIP="cnn_breakout ..." leaves steps out.
#
# Steps, each under its own time limit (9.5 minutes in all, the install aside):
#   1. the environment: torch build, CUDA, the GPU's name (stops here when there is no GPU);
#   2. `python -m genil grid --tasks halfcheetah --seeds 0 --preset smoke --stage all --device cuda --jobs 4`
#      (every method: the demonstrator, reward learning, PPO and BC on the GPU), then a check that
#      every run directory says it used cuda and every tidy row names the GPU;
#   3. `python -m genil run --task breakout --method genil --preset smoke --stage all --device cuda`
#      (the CNN reward net and CNN PPO, what the GPU is for);
#   4. reward learning on the CPU and the GPU from the same rng
#      (`pytest benchmarks/test_bench_reward_device.py --benchmark-only`: seconds per epoch, held-out
#      Spearman within 0.05 of the CPU's).
# Exit status: 0 when every step passed, else 1; summary.txt lists each step's status and time.
set -uo pipefail
cd "$(dirname "$0")/.."

OUT=${1:-$(mktemp -d /tmp/genil-gpu-check.XXXXXX)}
DEVICE=${DEVICE:-cuda}
METHODS=${METHODS:-}  # empty: the grid's default, every method but the calibration rows
SKIP=${SKIP:-}
TORCH_SPEC=${TORCH_SPEC:-"torch --index-url https://download.pytorch.org/whl/cu124"}
mkdir -p "$OUT"
export GENIL_CACHE_DIR="$OUT/cache"
RESULTS="$OUT/results"
SUMMARY="$OUT/summary.txt"
: > "$SUMMARY"
failed=0

if [[ -n "${PY:-}" ]]; then :; elif [[ -x .venv/bin/python ]]; then PY=.venv/bin/python; else PY=python3; fi
cuda_build=$([[ "$DEVICE" == cuda ]] && echo "torch.version.cuda" || echo "True")
if ! "$PY" -c "import sys, genil, torch; sys.exit(0 if $cuda_build else 1)" 2>/dev/null; then
    echo "installing torch ($TORCH_SPEC) and genil-bench into $OUT/venv (log: $OUT/install.log)" | tee -a "$SUMMARY"
    python3 -m venv "$OUT/venv" && PY="$OUT/venv/bin/python"
    # shellcheck disable=SC2086  # TORCH_SPEC is a pip argument list
    { "$PY" -m pip install $TORCH_SPEC && "$PY" -m pip install -e ".[dev]"; } > "$OUT/install.log" 2>&1 \
        || { echo "install failed (no network?); install a CUDA torch and the project, then rerun" | tee -a "$SUMMARY"; exit 1; }
fi

step() {  # step NAME SECONDS COMMAND...: run COMMAND under a time limit, log it, record its status
    local name=$1 limit=$2 started status
    shift 2
    if [[ " $SKIP " == *" $name "* ]]; then
        echo "skipped $name" | tee -a "$SUMMARY"
        return 0
    fi
    started=$(date +%s)
    timeout "$limit" "$@" > "$OUT/$name.log" 2>&1
    status=$?
    local took=$(( $(date +%s) - started ))
    if [[ $status -eq 0 ]]; then
        echo "ok      $name (${took}s)" | tee -a "$SUMMARY"
    else
        [[ $status -eq 124 ]] && why="over ${limit}s" || why="exit $status"
        echo "FAILED  $name (${took}s, $why; last lines of $OUT/$name.log below)" | tee -a "$SUMMARY"
        tail -n 15 "$OUT/$name.log" | sed 's/^/        /' | tee -a "$SUMMARY"
        failed=1
    fi
    return $status
}

step environment 30 "$PY" - "$DEVICE" <<'EOF' || exit 1
import sys
from genil.infra.devices import select_device
from genil.infra.errors import GenilError
from genil.infra.provenance import hardware
try:
    device = select_device(sys.argv[1])
except GenilError as error:  # `cuda` without a GPU: its one error line, and the check stops
    sys.exit(f"error: {error}")
print({"requested": sys.argv[1], "device": device, **hardware(device)})
EOF
cat "$OUT/environment.log" >> "$SUMMARY" 2>/dev/null

step smoke_grid 270 "$PY" -m genil grid --tasks halfcheetah --seeds 0 --preset smoke --stage all --device "$DEVICE" \
    ${METHODS:+--methods $METHODS} --jobs 4 --results-dir "$RESULTS" --quiet
step recorded 30 "$PY" - "$RESULTS" "$GENIL_CACHE_DIR" "$DEVICE" <<'EOF'
import json, sys
from pathlib import Path
from genil.infra.results import load_runs
results, cache, device = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
configs = sorted((cache / "runs" / "smoke" / "halfcheetah").glob("*/*/config.json"))
used = {json.loads(p.read_text())["device"]["used"] for p in configs}
rows = load_runs(results, "smoke")
devices = set(rows["device"])
print(f"{len(configs)} run directories used {used}; {len(rows)} rows name {devices}")
assert configs and used == {device}, used
assert all(d.split(" ")[0] == device for d in devices), devices
EOF

step cnn_breakout 150 "$PY" -m genil run --task breakout --method genil --seed 0 --preset smoke --stage all \
    --device "$DEVICE" --results-dir "$RESULTS" --quiet

step reward_benchmark 90 "$PY" -m pytest benchmarks/test_bench_reward_device.py --benchmark-only -s -q \
    -p no:cacheprovider --benchmark-json "$OUT/reward_benchmark.json"
grep -h "reward learning on" "$OUT/reward_benchmark.log" >> "$SUMMARY" 2>/dev/null

echo "summary: $SUMMARY" >&2
exit $failed
