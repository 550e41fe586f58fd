#!/usr/bin/env bash
# The GPU rows of benchmarks/RESULTS.md in one lent-GPU call (issue 10, item 6; issue 12, item 7).
#
#   bash benchmarks/gpu_suite.sh [suite | collect2 | table2 SCENE:VARIANT... | pretrain | compare SCENE... |
#                                 paper|paper1|paper2 [benchmark.py flags]]
#
# The device tool sends the session's checkout plus the ignored paths named in `carry` (64 MiB per
# call: with the wheels, move the VLA checkpoints' params.npz out of the checkout meanwhile). The
# wheels (what the device image lacks: ../shared/tools/gpu-wheels' set less mujoco-studio, plus brax,
# tyro and the rest of gpu_prepare.sh's list) go into an ignored
# .gpu/whl/; the 91 MB text encoder travels as the 0.3 MiB text pack
# benchmarks/gpu_pack_text_encoder.py writes (`bash benchmarks/gpu_prepare.sh` makes both and moves the
# params.npz out; `... restore` after). The command on the device, carry
# [".gpu/whl", ".gpu/vla/text_pack.npz"] (a following call on the warm machine needs only the pack):
#   python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site \
#     .gpu/whl/*.whl && export PYTHONPATH=/tmp/site:$PWD MJXBENCH_CACHE_DIR=/tmp/jaxcache \
#     MJXBENCH_TEXT_PACK=$PWD/.gpu/vla/text_pack.npz MPLBACKEND=Agg PYTHONUNBUFFERED=1; bash benchmarks/gpu_suite.sh suite
#
# table2 desk:pi0 ground:pi05 ...: Table 2 at the paper's 100 desk / 200 ground demonstrations, the
# heads in that order (each collects its scene's store if missing; a head a call stopped is trained
# again by the next call on the warm machine, the stores and finished heads kept). collect2: the stores only, then DQN throughput.
# suite: env physics throughput, a real DQN training run with thousands of envs, the evaluator on
# 1000 rollouts, trainer throughput. pretrain: the generated task corpus, then the pretrained head's
# artifact into $OUT/pretrained (PRETRAIN: experiments/pretrain_flow_head.py flags of both stages).
# compare desk ground: the few-shot comparison (scratch / full / LoRA) from the artifact INIT (carried,
# e.g. the pretrain call's $OUT/pretrained), one JSON per scene into $OUT (COMPARE: its flags).
# paper: experiments/benchmark.py at the paper's protocol (paper1 / paper2: one stage). Every step writes its JSON/log under $OUT as it goes and runs
# under `timeout`, so a call stopped at its limit still returns what finished; the whole call stays
# under SUITE_SECONDS (default 560, below the device's 600 s per command). $OUT comes back with at
# most 8 files, so the step logs go to one suite.log.
set -u
part=${1:-suite}
OUT=${OUT:-$PWD/gpu-out}
RUNS=${RUNS:-/tmp/runs}
mkdir -p "$OUT" "$RUNS"
END=$((SECONDS + ${SUITE_SECONDS:-560}))
LOG=$OUT/suite.log
export TQDM_MININTERVAL=${TQDM_MININTERVAL:-10}  # progress bars in a log file: a line every 10 s, not every step

log() { echo "[$(date -u +%T) +${SECONDS}s] $*" | tee -a "$LOG"; }

# step NAME LIMIT CMD...: run CMD for at most LIMIT seconds, and never past the call's END.
step() {
  local name=$1 limit=$2 left=$((END - SECONDS - 5))
  shift 2
  ((left < limit)) && limit=$left
  if ((limit < 20)); then
    log "skip $name: ${left}s left in this call"
    return
  fi
  log "start $name (timeout ${limit}s): $*"
  local t0=$SECONDS
  timeout -k 10 "$limit" "$@" 2>&1 | tee -a "$LOG"
  log "end $name: rc=${PIPESTATUS[0]} (124: timed out) after $((SECONDS - t0))s"
}

sysinfo() {
  {
    date -u
    nvidia-smi
    python3 -c 'import jax; print(jax.__version__, jax.devices())'
    python3 -m pip list 2>/dev/null | grep -Ei '^(jax|jaxlib|jax-cuda|flax|optax|orbax|chex|numpy|mujoco|brax|tyro|flashbax|scipy) '
    nproc; free -g
  } >"$OUT/sysinfo.txt" 2>&1
  tail -n 20 "$OUT/sysinfo.txt"
}

# Stage II on a GPU: the paper's demonstrations collected 50 at a time, and heads trained longer than
# finetune_flow_head.py's CPU default (1000 steps at batch 32 is ~4 passes over 100 desk demos).
# Not --resume: it refuses a head with no checkpoint yet, and 4000 steps retrain in under a minute there.
# STAGE2_EXTRA: more benchmark.py flags for every head of the call (e.g. --demo-expert.carry-noise 0.3).
STAGE2_GPU=(--image-collect-batch 50 --vla-train.steps 4000 --vla-train.batch-size 64 --reuse ${STAGE2_EXTRA:-})

# The paper protocol's trainer runs and result JSONs; then archive() puts them, and the trained
# policies' artifacts (inference parameters, a few MiB each, shipped from the CPU), into one file
# under $OUT (its file limit).
paper_run() {
  step "benchmark --stage $*" $((END - SECONDS - 20)) python3 experiments/benchmark.py --stage "$@" \
    --out "$RUNS/results" --runs "$RUNS/bench" --data "$RUNS/data"
}
archive() {
  (cd "$RUNS" && find results bench \( -name '*.json' -o -name '*.png' -o -name '*.md' -o -path '*/artifact/*' \) \
    2>/dev/null | grep -v -e /checkpoints/ -e /demos/ -e /tensorboard/ | tar -czf "$OUT/paper_stage$1.tar.gz" -T -) 2>>"$LOG"
  log "archived $(tar -tzf "$OUT/paper_stage$1.tar.gz" | grep -c 'json$') JSON files"
}
paper() { paper_run "$@"; archive "$1"; }

log "part=$part on $(hostname), OUT=$OUT"
sysinfo
case $part in
  suite)
    step env_throughput 170 python3 benchmarks/env_throughput.py --scenes desk ground \
      --batches 32768 16384 4096 1024 --steps 20 --c-threads 16 --out "$OUT/env_gpu.json"
    # The GPU DQN recipe (benchmarks/RESULTS.md, session 15): 8 updates per online iteration of 4096
    # envs (at 1, pickup 67-100 % between seeds), the demonstrations collected in one program run.
    step train_dqn 150 python3 experiments/train_dqn.py --scene desk --n-demos 100 --collect-batch 100 \
      --dqn.num-envs 4096 --dqn.updates-per-iteration 8 --dqn.alphas 1.0 \
      --eval-rollouts 100 --out "$RUNS/dqn_gpu" --no-tensorboard
    cp "$RUNS/dqn_gpu/result.json" "$OUT/dqn_gpu.json" 2>/dev/null
    step eval_throughput 120 python3 benchmarks/eval_throughput.py --rollouts 1000 --scenes desk ground \
      --out "$OUT/eval_gpu.json"
    step train_throughput 110 python3 benchmarks/train_throughput.py --num-envs 1024 4096 --out "$OUT/train_gpu.json"
    ;;
  collect2)  # Stage II's image stores, then DQN throughput
    paper_run 2 --variants --scenes desk ground "${STAGE2_GPU[@]}" "${@:2}"
    step train_throughput 170 python3 benchmarks/train_throughput.py --num-envs 4096 8192 --out "$OUT/train_gpu.json"
    ;;
  table2)  # each argument one head as scene:variant (e.g. desk:pi0), in that order, while the call lasts
    for job in "${@:2}"; do
      paper_run 2 --scenes "${job%%:*}" --variants "${job##*:}" "${STAGE2_GPU[@]}"
    done
    archive 2
    ;;
  pretrain)
    pre=(python3 experiments/pretrain_flow_head.py --out "$RUNS/pretrain" ${PRETRAIN:-})
    step corpus $((END - SECONDS - ${PRETRAIN_SECONDS:-200})) "${pre[@]}" --stages corpus
    cp "$RUNS/pretrain/corpus/tally.json" "$OUT/corpus_tally.json" 2>/dev/null
    step pretrain $((END - SECONDS - 10)) "${pre[@]}" --stages pretrain --artifact "$OUT/pretrained"
    ;;
  compare)
    for scene in "${@:2}"; do
      step "compare $scene" $((END - SECONDS - 10)) python3 experiments/pretrain_flow_head.py --stages compare \
        --out "$RUNS/pretrain" --init "${INIT:?INIT: the pretrained artifact}" --scene "$scene" ${COMPARE:-} \
        --result "$OUT/${scene}_compare.json"
    done
    ;;
  paper) paper all "${@:2}" ;;
  paper1) paper 1 "${@:2}" ;;
  paper2) paper 2 "${@:2}" ;;
  *) log "unknown part $part (suite, collect2, table2, pretrain, compare, paper, paper1, paper2)"; exit 2 ;;
esac
log "done"
