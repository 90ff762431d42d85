#!/usr/bin/env bash
# One pass of the GPU checks, on a machine with one CUDA GPU and the project's venv installed
# (no network needed). Run it from anywhere:
#
#     bash benchmarks/gpu_check.sh            # results in $OUT (default ./gpu_results)
#     OUT=/tmp/gpu PY=/path/to/python bash benchmarks/gpu_check.sh
#
# Steps, each bounded by `timeout` (seconds, overridable: T_LOSS, T_TREE_TINY, T_TREE_FLUX, T_T2I),
# about 8 minutes in all at most (the defaults add up to 450 s):
#   1. nvidia-smi (and torch's view of the GPU)        -> nvidia-smi.txt, torch_cuda.json
#   2. benchmarks/bench_loss.py --device cuda            -> bench_loss.json
#   3. benchmarks/bench_tree.py --config tiny --device cuda (float32)
#                                                        -> bench_tree_tiny.json
#   4. benchmarks/bench_tree.py --config flux_size --device cuda --dtype bfloat16
#                                                        -> bench_tree_flux_size_bf16.json
#   5. examples/t2i_digits.py --quick --device cuda --out $OUT/t2i
#                                                        -> t2i/ (the example's own outputs)
# A step whose script lacks a flag it needs (--device, --dtype, --config) is skipped with a
# message; a step that fails or times out is recorded and the next one runs. Each step's
# stdout/stderr go to <step>.log, and summary.txt lists every step's status and wall time
# (nvidia-smi is recorded again at the end: nvidia-smi-end.txt).
set -u -o pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
PY="${PY:-$ROOT/.venv/bin/python}"
OUT="${OUT:-./gpu_results}"
mkdir -p "$OUT"
OUT="$(cd "$OUT" && pwd)"
SUMMARY="$OUT/summary.txt"
: > "$SUMMARY"
export PYTHONUNBUFFERED=1

note() { echo "[gpu_check] $*" | tee -a "$SUMMARY"; }

# has_flags SCRIPT FLAG...: whether SCRIPT's --help lists every FLAG (each script's --help read once).
declare -A HELP=()
has_flags() {
    local script="$1" help
    shift
    if [ -z "${HELP[$script]+set}" ]; then
        if ! help="$(timeout 60 "$PY" "$script" --help 2>&1)"; then
            note "skip: $script --help failed: ${help: -300}"
            return 1
        fi
        HELP[$script]="$help"
    fi
    help="${HELP[$script]}"
    local flag
    for flag in "$@"; do
        grep -q -- "$flag" <<<"$help" || { note "skip: $script has no $flag flag"; return 1; }
    done
}

# step NAME SECONDS COMMAND...: runs COMMAND under `timeout`, logs it, records its status.
step() {
    local name="$1" limit="$2" start rc status
    shift 2
    note "run:  $name (timeout ${limit}s): $*"
    start=$(date +%s)
    timeout --kill-after=10 "$limit" "$@" >"$OUT/$name.log" 2>&1
    rc=$?
    case $rc in
        0) status="ok" ;;
        124|137) status="TIMEOUT after ${limit}s" ;;
        *) status="FAILED (exit $rc; see $name.log)" ;;
    esac
    note "done: $name: $status in $(( $(date +%s) - start ))s"
}

if [ ! -x "$PY" ]; then
    note "no python at $PY (set PY=... or build the venv: make install)"
    exit 1
fi
if command -v nvidia-smi >/dev/null 2>&1; then
    nvidia-smi >"$OUT/nvidia-smi.txt" 2>&1
    nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.max.sm --format=csv >>"$OUT/nvidia-smi.txt" 2>&1
else
    note "nvidia-smi not found"
fi
if ! "$PY" - >"$OUT/torch_cuda.json" 2>&1 <<'EOF'
import json, torch
assert torch.cuda.is_available(), "torch sees no CUDA device"
print(json.dumps({"torch": torch.__version__, "cuda": torch.version.cuda, "device_count": torch.cuda.device_count(),
                  "device_name": torch.cuda.get_device_name(0),
                  "memory_gib": round(torch.cuda.get_device_properties(0).total_memory / 2**30, 1)}))
EOF
then
    note "torch sees no CUDA device (torch_cuda.json): nothing to check"
    exit 1
fi
note "torch: $(cat "$OUT/torch_cuda.json")"
TOTAL_START=$(date +%s)

# 2. The loss overhead benchmark (its own default rounds and sizes).
if has_flags benchmarks/bench_loss.py --device; then
    step bench_loss "${T_LOSS:-90}" "$PY" benchmarks/bench_loss.py --device cuda --out "$OUT/bench_loss.json"
fi

# 3-4. The tree benchmark: the tiny models in float32, the FLUX-size transformer under bf16 autocast.
if has_flags benchmarks/bench_tree.py --device --config; then
    step bench_tree_tiny "${T_TREE_TINY:-110}" "$PY" benchmarks/bench_tree.py --config tiny --device cuda \
        --out "$OUT/bench_tree_tiny.json"
fi
if has_flags benchmarks/bench_tree.py --device --dtype --config; then
    step bench_tree_flux_size_bf16 "${T_TREE_FLUX:-160}" "$PY" benchmarks/bench_tree.py --config flux_size \
        --device cuda --dtype bfloat16 --out "$OUT/bench_tree_flux_size_bf16.json"
fi

# 5. One short example run.
if has_flags examples/t2i_digits.py --device --quick; then
    step t2i_digits_quick "${T_T2I:-90}" "$PY" examples/t2i_digits.py --quick --device cuda --out "$OUT/t2i"
fi

if command -v nvidia-smi >/dev/null 2>&1; then
    nvidia-smi >"$OUT/nvidia-smi-end.txt" 2>&1
fi
note "total: $(( $(date +%s) - TOTAL_START ))s; results in $OUT"
