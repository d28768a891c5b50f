#!/usr/bin/env bash
# GPU readiness check (issue 11, section 6): one script, sized for < 10 minutes on one H100.
#
#   benchmarks/gpu_check.sh                  # on the GPU machine (CUDA torch preinstalled, no network)
#   benchmarks/gpu_check.sh --device cpu     # dry run of the same steps at toy sizes (a few minutes on a CPU)
#   benchmarks/gpu_check.sh --fetch-wheels   # here, with PyPI: put the wheels the GPU image lacks into .whl/
#
# Steps (each timed; a failing step prints FAILED with the tail of its log, later steps that need it are
# skipped, the script exits 1 and summary.md lists every step's status):
#   env         a fresh venv that sees the machine's own (CUDA) torch: `python3 -m venv --without-pip`, a .pth
#               naming the host interpreter's site-packages, the wheels in .whl/ (if any), then this repo with
#               `pip install --no-index --no-deps --no-build-isolation -e .` (README's command needs PyPI and
#               would bring a CPU torch); checks CUDA and the imports
#   bench-bf16  benchmarks/bench_model.py --dtype bfloat16: latency of the three caching strategies + training step
#   bench-fp32  the same in float32 with --check-equality 1e-5 (fast path == joint path)
#   world       navsim-bridge synth: a small synthetic world (navtrain + navtest)
#   backbone    benchmarks/mid_backbone.py: a random Qwen3-VL with the 8B text widths, 6 layers, bf16
#   sft         diffadapter-train: one optimizer step over the mid backbone in bf16 (K = 4), then a check that
#               the checkpoint's weights and AdamW moments are float32
#   rft         diffadapter-rft: one DiffGRPO step from that SFT checkpoint
#   eval        pdms-eval of 20 navtest scenes with the SFT checkpoint, every row valid
#
# Environment: OUT (results folder; default ./gpu-check-out), GPU_CHECK_WORK (scratch; default
# /tmp/gpu-check-<device>), GPU_CHECK_PYTHON (the interpreter whose torch is used; default python3).
# Results in $OUT (flat, at most 7 files): gpu_check.log, summary.md, bench_{bfloat16,float32}.{md,json},
# eval_scores.csv.
set -uo pipefail

usage() { sed -n '2,26p' "$0" | sed 's/^# \{0,1\}//'; }

DEVICE=cuda
FETCH=0
while [ $# -gt 0 ]; do
    case "$1" in
        --device) [ $# -ge 2 ] || { echo "gpu_check.sh: error: --device needs a value (cuda or cpu)" >&2; exit 2; }
                  DEVICE=$2; shift 2 ;;
        --fetch-wheels) FETCH=1; shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "gpu_check.sh: error: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
done
case "$DEVICE" in cuda|cpu) ;; *) echo "gpu_check.sh: error: --device must be cuda or cpu, got '$DEVICE'" >&2; exit 2 ;; esac

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
HOST_PY=${GPU_CHECK_PYTHON:-python3}

if [ "$FETCH" = 1 ]; then
    # shapely is the one required dependency the GPU image lacks (KINDS.md's package list); its Python is 3.12.
    mkdir -p "$REPO/.whl"
    exec "$HOST_PY" -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
        -d "$REPO/.whl" "shapely==2.2.0"
fi

OUTDIR=${OUT:-$PWD/gpu-check-out}
WORK=${GPU_CHECK_WORK:-/tmp/gpu-check-$DEVICE}
VENV=$WORK/venv
mkdir -p "$OUTDIR" "$WORK/logs" || { echo "gpu_check.sh: error: cannot create $OUTDIR or $WORK" >&2; exit 1; }
: > "$OUTDIR/gpu_check.log"
exec > >(tee -a "$OUTDIR/gpu_check.log") 2>&1

# ------------------------------------------------------------------------------------------------- sizes
if [ "$DEVICE" = cuda ]; then
    BENCH_SIZES="tiny mid"; BENCH_LAYERS=8; BENCH_LATE=4; BENCH_REPS=5
    BENCH_LENGTHS_BF16="256 1024 2048"; BENCH_LENGTHS_FP32="256 1024"; BENCH_TRAIN_LEN=1024
    WORLD_SCENES=60; WORLD_WORKERS=8; IMAGE=320x180  # 320x180 fits the tiny processor unresized
    MID_LAYERS=6; MID_HIDDEN=4096; LATE=4
    SFT_SCENES=8; SFT_BATCH=4; RFT_SCENES=2; RFT_GROUP=8; EVAL_SCENES=20
else  # dry run: every step at toy size
    BENCH_SIZES="tiny"; BENCH_LAYERS=3; BENCH_LATE=2; BENCH_REPS=1
    BENCH_LENGTHS_BF16="256"; BENCH_LENGTHS_FP32="256"; BENCH_TRAIN_LEN=256
    WORLD_SCENES=24; WORLD_WORKERS=2; IMAGE=320x180
    MID_LAYERS=3; MID_HIDDEN=256; LATE=2
    SFT_SCENES=4; SFT_BATCH=2; RFT_SCENES=1; RFT_GROUP=2; EVAL_SCENES=4
fi
WORLD=$WORK/world
MID=$WORK/mid-backbone

# ------------------------------------------------------------------------------------------------- steps
declare -A STATUS SECONDS_OF
ORDER=()

step() {  # step NAME NEEDS COMMAND...   (NEEDS: a step that must have passed, or "-")
    local name=$1 needs=$2
    shift 2
    ORDER+=("$name")
    if [ "$needs" != - ] && [ "${STATUS[$needs]:-}" != ok ]; then
        STATUS[$name]="skipped (needs $needs)"; SECONDS_OF[$name]=0
        echo "=== [$name] SKIPPED: step '$needs' did not pass"
        return
    fi
    echo "=== [$name] $(date -u +%H:%M:%S) $*"
    local t0 t1 rc
    t0=$(date +%s.%N)
    "$@" 2>&1 | tee "$WORK/logs/$name.log"
    rc=${PIPESTATUS[0]}
    t1=$(date +%s.%N)
    SECONDS_OF[$name]=$(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.1f", b - a }')
    if [ "$rc" = 0 ]; then
        STATUS[$name]=ok
        echo "=== [$name] ok in ${SECONDS_OF[$name]} s"
    else
        STATUS[$name]="FAILED (exit $rc)"
        echo "!!! [$name] FAILED (exit $rc) after ${SECONDS_OF[$name]} s; last lines of its log:"
        tail -n 25 "$WORK/logs/$name.log" | sed 's/^/!!!   /'
    fi
}

setup_env() {
    rm -rf "$VENV"
    "$HOST_PY" -m venv --without-pip "$VENV" || return 1
    local site
    site=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])') || return 1
    # the host's packages (its CUDA torch above all) after the venv's own
    "$HOST_PY" -c 'import site; print("\n".join(site.getsitepackages()))' > "$site/_gpu_check_host.pth" || return 1
    local pip=("$VENV/bin/python" -m pip install -q --no-index --no-deps --ignore-installed --no-compile)
    if compgen -G "$REPO/.whl/*.whl" > /dev/null; then
        "${pip[@]}" "$REPO"/.whl/*.whl || return 1
    fi
    "${pip[@]}" --no-build-isolation -e "$REPO" || return 1
    "$VENV/bin/python" - "$DEVICE" <<'PY'
import importlib, sys
device = sys.argv[1]
missing = []
for name in ("torch", "transformers", "tokenizers", "safetensors", "numpy", "shapely", "scipy", "pandas", "PIL",
             "yaml", "tqdm", "matplotlib", "diffadapter_agent", "navsim_bridge", "pdms"):
    try:
        module = importlib.import_module(name)
        print(f"  {name} {getattr(module, '__version__', '')} ({getattr(module, '__file__', '')})")
    except Exception as err:  # noqa: BLE001 - report every missing import at once
        missing.append(f"{name} ({type(err).__name__}: {err})")
if missing:
    sys.exit("missing imports: " + "; ".join(missing) + ". Carry wheels: run `benchmarks/gpu_check.sh "
             "--fetch-wheels` where PyPI is reachable and carry .whl/")
import torch, transformers
if int(transformers.__version__.split(".")[0]) != 5:
    sys.exit(f"transformers {transformers.__version__}: this project needs 5.x")
if device == "cuda":
    if not torch.cuda.is_available():
        sys.exit(f"torch {torch.__version__} sees no CUDA device")
    p = torch.cuda.get_device_properties(0)
    print(f"  cuda: {torch.cuda.get_device_name(0)}, {p.total_memory / 2**30:.0f} GiB, torch {torch.__version__}, "
          f"CUDA {torch.version.cuda}")
PY
}

check_sft_checkpoint() {
    "$VENV/bin/python" - "$WORK/sft" <<'PY'
import sys
from safetensors.torch import load_file
from diffadapter_agent.model.checkpoint import resolve_checkpoint
ckpt = resolve_checkpoint(sys.argv[1])
weights = load_file(str(ckpt / "model.safetensors"))
moments = {k: v for k, v in load_file(str(ckpt / "optimizer.safetensors")).items() if "exp_avg" in k}
dtypes = {str(v.dtype) for v in list(weights.values()) + list(moments.values())}
n = sum(v.numel() for v in weights.values())
print(f"  {ckpt}: {len(weights)} tensors, {n / 1e6:.1f} M trainable, {len(moments)} AdamW moments; dtypes {dtypes}")
if dtypes != {"torch.float32"} or not moments:
    sys.exit(f"the checkpoint must hold float32 weights and AdamW moments, got {dtypes}")
PY
}

check_eval() {
    "$VENV/bin/python" - "$WORK/eval/scores.csv" "$EVAL_SCENES" <<'PY'
import sys
import pandas as pd
table = pd.read_csv(sys.argv[1])
rows = table[table["token"] != "average"]
valid = rows["valid"].astype(str).str.lower() == "true"
print(f"  {len(rows)} scenes, {int(valid.sum())} valid, mean PDMS {rows.loc[valid, 'score'].mean():.3f}")
if len(rows) != int(sys.argv[2]) or not valid.all():
    sys.exit(f"expected {sys.argv[2]} valid rows, got {len(rows)} rows ({int(valid.sum())} valid); see failures.csv")
PY
}

bench() {  # bench DTYPE LENGTHS EXTRA...
    local dtype=$1 lengths=$2
    shift 2
    # shellcheck disable=SC2086 # word splitting of the size lists is intended
    "$VENV/bin/python" "$REPO/benchmarks/bench_model.py" --device "$DEVICE" --dtype "$dtype" --sizes $BENCH_SIZES \
        --mid-layers "$BENCH_LAYERS" --mid-late "$BENCH_LATE" --lengths $lengths --reps "$BENCH_REPS" \
        --train-length "$BENCH_TRAIN_LEN" --out-md "$OUTDIR/bench_$dtype.md" --out-json "$OUTDIR/bench_$dtype.json" "$@"
}

echo "gpu_check.sh: device $DEVICE, repo $REPO, work $WORK, results $OUTDIR, $(date -u +%FT%TZ)"
if [ "$DEVICE" = cuda ]; then nvidia-smi || echo "(nvidia-smi failed)"; fi
export PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 TOKENIZERS_PARALLELISM=false
export PATH="$VENV/bin:$PATH"
cd "$WORK" || exit 1
rm -rf "$WORLD" "$MID" "$WORK/sft" "$WORK/rft" "$WORK/eval" "$WORK/feature_cache" "$WORK/metric_cache"

step env - setup_env
step bench-bf16 env bench bfloat16 "$BENCH_LENGTHS_BF16"
step bench-fp32 env bench float32 "$BENCH_LENGTHS_FP32" --check-equality 1e-5
step world env navsim-bridge synth --out "$WORLD" --scenes "$WORLD_SCENES" --test-fraction 0.5 \
    --image-size "$IMAGE" --workers "$WORLD_WORKERS"
step backbone env python "$REPO/benchmarks/mid_backbone.py" --out "$MID" --layers "$MID_LAYERS" \
    --hidden "$MID_HIDDEN" --dtype bfloat16
step sft backbone diffadapter-train --split navtrain --data-root "$WORLD" --exp-root "$WORK" --out "$WORK/sft" \
    --backbone "$MID" --backbone-dtype bfloat16 --num-late-layers "$LATE" --max-scenes "$SFT_SCENES" \
    --batch-size "$SFT_BATCH" --global-batch "$SFT_BATCH" --max-steps 1 --val-fraction 0 --val-every 0 \
    --pdms-every -1 --save-every 1 --device "$DEVICE" --no-resume --no-progress
step sft-fp32-state sft check_sft_checkpoint
step rft sft diffadapter-rft --sft-checkpoint "$WORK/sft" --split navtrain --data-root "$WORLD" \
    --exp-root "$WORK" --out "$WORK/rft" --feature-cache "$WORK/feature_cache/navtrain" \
    --max-scenes "$RFT_SCENES" --scenes-per-step "$RFT_SCENES" --group-size "$RFT_GROUP" --max-steps 1 \
    --device "$DEVICE" --no-resume --no-progress
step eval sft pdms-eval --split navtest --agent diffadapter --checkpoint "$WORK/sft" --data-root "$WORLD" \
    --exp-root "$WORK" --out "$WORK/eval" --device "$DEVICE" --max-scenes "$EVAL_SCENES" --batch-size 10 \
    --no-progress
step eval-rows eval check_eval
[ -f "$WORK/eval/scores.csv" ] && cp "$WORK/eval/scores.csv" "$OUTDIR/eval_scores.csv"

# ------------------------------------------------------------------------------------------------- summary
failed=0
{
    echo "# gpu_check.sh on $DEVICE, $(date -u +%FT%TZ)"
    echo
    echo "| step | status | seconds |"
    echo "|---|---|---|"
    for name in "${ORDER[@]}"; do
        echo "| $name | ${STATUS[$name]} | ${SECONDS_OF[$name]} |"
        [ "${STATUS[$name]}" = ok ] || failed=1
    done
} > "$OUTDIR/summary.md"
cat "$OUTDIR/summary.md"
if [ "$failed" = 1 ]; then
    echo "gpu_check.sh: FAILED: see the !!! lines above and $OUTDIR/gpu_check.log"
    exit 1
fi
echo "gpu_check.sh: all steps passed"
