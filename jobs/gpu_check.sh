#!/usr/bin/env bash
# The CUDA path in one call (issue 15, item 6), on a machine with one CUDA GPU and this
# repository, in under 10 minutes.  Installs nothing: it uses the project's environment
# (.venv/bin/python, or $PYTHON) and refuses, exit 2, where that environment or CUDA is
# missing.
#
#   jobs/gpu_check.sh [OUT]          (default OUT: gpu_check/)
#
# 1. lists the CUDA tests (pytest -m cuda) and runs them  -> OUT/cuda_tests.txt, cuda_tests.xml
# 2. builds small synthetic shards and trains 50 steps of the synthetic recipe under bf16;
#    checks that the per-step loss is finite, never skipped, and falls -> OUT/training.json
# 3. jobs/benchmark_model.py at 448x800 with MobileSAM (bf16, channels-last): the paper's
#    Table V figures (inference time and peak GPU memory per six-camera frame, training
#    samples per second) -> OUT/benchmark_model.json
#    (GPU_CHECK_COMPILE=1 adds the same with torch.compile -> OUT/benchmark_model_compile.json)
# 4. OUT/gpu_check.json: everything above, with issue 15's targets marked met or not.
# Exit 0 when the CUDA tests passed and the training check held; 1 otherwise.
#
# GPU_CHECK_DRY_RUN=1 runs steps 2-4 on the CPU at toy sizes (fp32, stand-in SAM): only to
# test this script's plumbing (tests/test_gpu_check.py); its numbers mean nothing.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-gpu_check}
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
DRY=${GPU_CHECK_DRY_RUN:-0}
if [ -n "${PYTHON:-}" ]; then PY=$PYTHON
elif [ -x .venv/bin/python ]; then PY=.venv/bin/python
else PY=python3; fi
export MLFLOW_DISABLE_TELEMETRY=true PYTHONUNBUFFERED=1
t_start=$(date +%s)
log() { echo "[gpu_check +$(( $(date +%s) - t_start ))s] $*"; }

if ! "$PY" -c "import torch, semismd, pipeline, accelerate, mlflow, webdataset" 2>"$OUT/import_error.txt"; then
    echo "gpu_check: $PY cannot import the project and its dependencies ($(tail -1 "$OUT/import_error.txt"));" \
         "install it first: python3.11 -m venv .venv && .venv/bin/pip install -e '.[dev]' (or set PYTHON=...)" >&2
    exit 2
fi

# The CUDA tests, listed wherever this runs (they skip cleanly without a GPU).
"$PY" -m pytest -q -m cuda -n 0 --collect-only -p no:cacheprovider tests/ 2>/dev/null | grep '::' > "$OUT/cuda_tests.txt"
log "CUDA tests ($(wc -l < "$OUT/cuda_tests.txt")):"
sed 's/^/    /' "$OUT/cuda_tests.txt"

if ! "$PY" - > "$OUT/environment.json" <<'EOF'
import json, sys, torch
info = {"torch": torch.__version__, "cuda": torch.version.cuda, "cuda_available": torch.cuda.is_available()}
if torch.cuda.is_available():
    info.update(device=torch.cuda.get_device_name(0), bf16=torch.cuda.is_bf16_supported(),
                memory_gib=torch.cuda.get_device_properties(0).total_memory / 2**30)
print(json.dumps(info))
sys.exit(0 if torch.cuda.is_available() else 3)
EOF
then
    if [ "$DRY" != "1" ]; then
        echo "gpu_check: torch $("$PY" -c 'import torch; print(torch.__version__)') sees no CUDA device:" \
             "nothing was run (run this on a machine with one CUDA GPU)" >&2
        exit 2
    fi
    log "GPU_CHECK_DRY_RUN=1: no CUDA device; running the plumbing on the CPU at toy sizes"
fi
log "environment: $(cat "$OUT/environment.json")"

# 1. CUDA tests
if [ "$DRY" = "1" ]; then
    log "1/3 CUDA tests: skipped (dry run)"
else
    log "1/3 CUDA tests"
    timeout 200 "$PY" -m pytest -q -m cuda -n 0 -p no:cacheprovider -rA --junitxml="$OUT/cuda_tests.xml" tests/ \
        > "$OUT/cuda_tests.log" 2>&1
    log "    pytest exit code $? ($(tail -1 "$OUT/cuda_tests.log"))"
fi

# 2. 50 steps of the synthetic recipe under bf16 (the demo's world, lr and warm-up)
log "2/3 training 50 steps of the synthetic recipe"
SHARDS="$OUT/shards"
for split in train val; do
    if [ "$split" = train ]; then scenes=4; frames=8; else scenes=2; frames=4; fi
    if [ ! -f "$SHARDS/$split/manifest.json" ]; then
        timeout 120 "$PY" jobs/build_shards.py synthetic --split "$split" --out "$SHARDS/$split" --scenes $scenes \
            --frames-per-scene $frames --height 64 --width 96 --samples-per-shard 4 --workers 2 --no-progress \
            >> "$OUT/shards.log" 2>&1 || { log "    building the $split shards failed (see $OUT/shards.log)"; }
    fi
done
precision=bf16
[ "$DRY" = "1" ] && precision=auto  # fp32 on a CPU
rm -rf "$OUT/runs"
timeout 300 "$PY" jobs/train_synthetic.py --shards "$SHARDS" --run gpu-check --set runs_dir="$OUT/runs" \
    --set tracking.tracking_uri="sqlite:///$OUT/mlflow.db" --set train.max_steps=50 --set train.epochs=2 \
    --set train.mixed_precision=$precision --set train.log_every=1 --set optim.lr=5e-4 \
    --set schedule.warmup_epochs=0.5 --set data.num_workers=2 > "$OUT/training.log" 2>&1
log "    trainer exit code $? ($(grep -c '^step ' "$OUT/training.log") step lines; log in $OUT/training.log)"
"$PY" jobs/gpu_check_report.py training --tracking-uri "sqlite:///$OUT/mlflow.db" --run gpu-check \
    --json "$OUT/training.json" 2>&1 | sed 's/^/    /'

# 3. the paper's Table V figures
log "3/3 benchmark (Table V figures)"
if [ "$DRY" = "1" ]; then
    bench=(--quick --devices cpu)
else
    bench=(--devices cuda --sizes 448x800 --sam mobilesam --channels-last --repeats 10 --warmup 3 --timeout-s 200)
fi
timeout 240 "$PY" jobs/benchmark_model.py "${bench[@]}" --json "$OUT/benchmark_model.json" \
    > "$OUT/benchmark_model.log" 2>&1
log "    benchmark exit code $?"
sed 's/^/    /' "$OUT/benchmark_model.log" | grep -v '^    measuring' | head -20
if [ "${GPU_CHECK_COMPILE:-0}" = "1" ] && [ "$DRY" != "1" ]; then
    timeout 240 "$PY" jobs/benchmark_model.py "${bench[@]}" --compile --json "$OUT/benchmark_model_compile.json" \
        > "$OUT/benchmark_model_compile.log" 2>&1
    log "    benchmark with torch.compile: exit code $?"
fi

"$PY" jobs/gpu_check_report.py summary --out "$OUT"
rc=$?
log "done: $OUT/gpu_check.json (exit $rc)"
exit $rc
