#!/usr/bin/env bash
# The study behind results/: every command, in the order they were run; rerunnable at any point
# (finished stages are cache hits, an interrupted COMBO stage resumes from its checkpoint), so a
# killed machine continues with `bash results/run_study.sh` again.
#
#   STUDY=~/combou-study bash results/run_study.sh [pushdown|grid|parity|candidates|stability|crosscheck|baselines|starts|cdstop|sweeps|report|all]
#   (default all: every step, in that order)
#
# It runs from a snapshot of this checkout's HEAD ($STUDY/code-<commit>, one per commit, so steps run at
# once or a step still running keep theirs; artifact keys hash configs, not code, so a new snapshot
# reuses every cached stage) so that editing the checkout
# never reaches a running worker, with the checkout's .venv
# (`make install` first). Two jobs at a time on a 2-core machine, niced, one torch thread each.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
STUDY="${STUDY:-$HOME/combou-study}"
PY="$ROOT/.venv/bin/python"
WORKERS="${WORKERS:-2}"
mkdir -p "$STUDY"
head="$(git -C "$ROOT" rev-parse HEAD)"
CODE="$STUDY/code-${head:0:12}"  # one snapshot per commit: a step still running keeps its own
(
  flock 9  # steps started at once make the snapshot once
  if [ ! -f "$CODE/.commit" ]; then
    rm -rf "$CODE.tmp" && mkdir -p "$CODE.tmp"
    git -C "$ROOT" archive --format=tar HEAD | tar -x -C "$CODE.tmp"
    echo "$head" > "$CODE.tmp/.commit"
    ln -sfn "$ROOT/bench/.venv-d3rlpy" "$CODE.tmp/bench/.venv-d3rlpy"
    mv "$CODE.tmp" "$CODE"
  fi
) 9>"$STUDY/.snapshot.lock"
cd "$CODE"
export COMBOU_HOME="${COMBOU_HOME:-$STUDY/home}" PYTHONPATH="$CODE" OMP_NUM_THREADS=1 OMP_WAIT_POLICY=PASSIVE
# `nice` orders processes within one session only while the kernel groups them by session
# (/proc/sys/kernel/sched_autogroup_enabled = 1 on these machines): a study started with setsid,
# niced, took half the cores from a test suite in another session (measured: results/README.md). A
# study launched in a session of its own (`setsid nohup bash results/run_study.sh ...` or a chain_*.sh)
# lowers its session's group too; run from a terminal it leaves the terminal's group alone.
leader="$(ps -o args= -p "$(ps -o sid= -p $$ | tr -d ' ')" 2>/dev/null || true)"
case "$leader" in
  *results/run_study.sh*|*results/chain_*) [ -w /proc/self/autogroup ] && echo 10 > /proc/self/autogroup ;;
esac
combou() { nice -n 10 "$PY" -m flows.cli "$@"; }
what="${1:-all}"

if [ "$what" = pushdown ] || [ "$what" = all ]; then
  # The push-down comparison: hopper b1 and v3, seeds 0 and 1, under both readings of
  # combo.push_down_states. The "batch" runs (the default) are the main grid's own runs (same keys).
  for seed in 0 1; do
    combou grid --envs hopper --variants b1 v3 --seeds $seed --profile study --name study \
      --runner process --workers 1 &
    combou grid --envs hopper --variants b1 v3 --seeds $seed --profile study --name study-pushdown-variant \
      --set combo.push_down_states=variant --runner process --workers 1
    wait
  done
fi
if [ "$what" = grid ] || [ "$what" = all ]; then
  # The 30-run grid (hopper's b1/v3 seeds 0-1 are cache hits from the comparison) in one launch, so both
  # workers stay busy to the end; each MLflow run is FINISHED as it lands, so `report` shows the runs
  # done so far. (Sessions 5-6 ran it as one launch per (seed, env), from when a grid marked its runs
  # FINISHED only at its end; the cache and checkpoints are the same either way.)
  # GRID_ENVS / GRID_VARIANTS / GRID_SEEDS pick a part of it (session 8 began on a fresh machine:
  # walker2d first, and hopper b1's fp32 seeds 1-2 before the parity step makes their models).
  combou grid --envs ${GRID_ENVS:-hopper walker2d} --variants ${GRID_VARIANTS:-all} --seeds ${GRID_SEEDS:-0 1 2} --profile study \
    --name study --runner process --workers "$WORKERS"
fi
if [ "$what" = parity ] || [ "$what" = all ]; then
  # Issue 18: COMBO's bf16 learning parity at the study profile. Hopper b1, seeds 0-2, with bf16
  # products; the fp32 arm is the main grid's hopper b1 runs (same keys but train_combo's, which holds
  # the precision; the dynamics and reward models, whose parity is shown, are the grid's own). Run it
  # after the grid: a model the grid has not made yet would be made here in bf16 and, its key being
  # the same, reused by the grid's fp32 runs (session 7 ran seeds 0 1 beside the grid, 2 after it).
  # PAR_SEEDS picks seeds (session 8: 1 2; seed 0's run, from session 7, is in results/README.md).
  combou grid --envs hopper --variants b1 --seeds ${PAR_SEEDS:-0 1 2} --profile study --name study-bf16 \
    --set run.matmul_precision=bf16 --runner process --workers 1
fi
if [ "$what" = candidates ] || [ "$what" = all ]; then
  # Issue 13: a second candidate for the study profile at the same wall time as the chosen one:
  # 256x256 nets (36 ms a step against 14) for 50k steps, evaluated every epoch so that it has as many
  # evaluations (50) and its final window is the same share of the run. The chosen candidate's curve is
  # the main grid's hopper b1 seed 0.
  combou grid --envs hopper --variants b1 --seeds 0 --profile study --name study-candidates \
    --set combo.sac.actor_hidden=[256,256] --set combo.sac.critic_hidden=[256,256] \
    --set combo.epochs=50 --set combo.eval_every=1 --set combo.checkpoint_every=1 --runner process --workers 1
fi
if [ "$what" = stability ] || [ "$what" = all ]; then
  # Walker2d's rollout length. Until session 8 the study profile had OfflineRL-Kit's 1 step on
  # Walker2d; with it, b1 seed 0 diverged at epoch 28 (its policy's entropy collapsed at epoch 21, then
  # Q passed 1e6). The same run with 5 steps was first run as `--name walker-horizon5 --set
  # combo.rollout.horizon=5` (the main grid's walker2d b1 seed 0 now: the same key) and held Q at ~185,
  # so the profile now rolls out 5 steps on both envs. This is the 1-step arm, kept for the comparison.
  combou grid --envs walker2d --variants b1 b2 v1 --seeds 0 --profile study --name walker-horizon1 \
    --set 'env_overrides={"walker2d": {"combo.rollout.horizon": 1}}' --runner process --workers "$WORKERS"
fi
if [ "$what" = crosscheck ] || [ "$what" = all ]; then
  # BC on L (3 seeds) and d3rlpy 1.1.1's COMBO (b1, UDS; 2 seeds), same splits, same 100k steps.
  # crosscheck.py appends rows; a (method, env, variant, seed) that already has its row is skipped.
  # A fresh machine starts from the committed rows (the snapshot's results/crosscheck.csv).
  [ -f "$STUDY/crosscheck.csv" ] || cp results/crosscheck.csv "$STUDY/crosscheck.csv"
  have() { grep -q "^$1,$2,$3,$4," "$STUDY/crosscheck.csv" 2>/dev/null; }
  bash "$ROOT/bench/setup_d3rlpy.sh"
  for env in ${CROSS_ENVS:-hopper walker2d}; do  # CROSS_ENVS / CROSS_SEEDS / CROSS_VARIANTS pick a part of it
    for seed in 0 1 2; do
      have bc_mse $env L $seed || nice -n 10 "$PY" bench/crosscheck.py bc --env $env --seeds $seed --steps 100000 \
        --make-split --out "$STUDY/crosscheck.csv"
    done
    for seed in ${CROSS_SEEDS:-0 1}; do
      for v in ${CROSS_VARIANTS:-b1 uds}; do  # a d3rlpy run does not resume: pick what fits the time left
        # --make-split: a fresh store has no split yet (two of these at once: one makes it, one waits)
        have d3rlpy_combo $env $v $seed || nice -n 10 "$PY" bench/crosscheck.py d3rlpy --env $env --seeds $seed \
          --variants $v --steps 100000 --make-split --out "$STUDY/crosscheck.csv"
      done
    done
  done
fi
if [ "$what" = baselines ] || [ "$what" = all ]; then
  # Issue 15: CQL+UDS, CDS+UDS and BC in the grid's experiment, so the report's table has their rows.
  # BASE_VARIANTS, BASE_ENVS and BASE_SEEDS pick a part (session 8 ran bc first: minutes a run;
  # session 11 began with walker2d, whose L and U were cached).
  combou grid --envs ${BASE_ENVS:-hopper walker2d} --variants ${BASE_VARIANTS:-cql_uds cds_uds bc} --seeds ${BASE_SEEDS:-0 1 2} --profile study --name study \
    --runner process --workers "$WORKERS"
fi
if [ "$what" = starts ] || [ "$what" = all ]; then
  # Why b2, v2 and v3 fail on Walker2d: they put U's rows in the critic batch and branch rollouts from
  # U's states; b1 and v1 do neither. The ablations split the two (combou_core/variants.py): v2 with
  # rollouts from L only, v1 with rollouts from L∪U. In the grid's experiment, so the report's table
  # puts them beside v1 and v2 (and a seed whose v1/v2 runs are done is not run again); they reuse v1's
  # and v2's models (made here if the store lacks them). STARTS_ENVS / STARTS_SEEDS pick a part
  # (session 14 ran seed 2, just after that seed's grid runs; chain_rest.sh has seed 1 left).
  combou grid --envs ${STARTS_ENVS:-walker2d} --variants ablations --seeds ${STARTS_SEEDS:-2 1} \
    --profile study --name study --runner process --workers "$WORKERS"
fi
if [ "$what" = cdstop ] || [ "$what" = all ]; then
  # Issue 15: CDS+UDS with the public UTDS code's rule (keep the top tenth of a 10x oversampled U batch
  # by Q). The paper's percentile rule kept no U row on either env (cds/kept_fraction 0: random-policy
  # rows never reach the median Q of expert rows), which makes cds_uds CQL on L alone.
  combou grid --envs ${CDS_ENVS:-hopper walker2d} --variants cds_uds --seeds ${CDS_SEEDS:-0} --profile study \
    --name study-cds-top --set cds.rule=top_fraction --runner process --workers "$WORKERS"
fi
if [ "$what" = sweeps ] || [ "$what" = all ]; then
  # Issue 17: the label budget and U's quality (all three U sets at the size of Hopper's medium-replay
  # buffer, 62,000 transitions, so only their quality differs). n_labeled 10k is the main grid's point,
  # the same keys: its runs are in results/study, and the report adds them as that point
  # (`--include-at data.n_labeled=10000 results/study`) rather than a store without them making them again.
  # SWEEPS picks one of the two (two lanes of one worker each run one each); SWEEP_VARIANTS,
  # SWEEP_SEEDS, LB_POINTS and UQ_POINTS pick a part (a fresh store runs only what results/ lacks:
  # the report keeps the committed runs through --include, and a sweep's grids share one experiment).
  case " ${SWEEPS:-label-budget u-quality} " in *" label-budget "*)
    combou grid --envs hopper --variants ${SWEEP_VARIANTS:-b1 v3} --seeds ${SWEEP_SEEDS:-0 1} --profile study \
      --name label-budget --sweep data.n_labeled=${LB_POINTS:-1000,100000} --runner process --workers "$WORKERS" ;;
  esac
  case " ${SWEEPS:-label-budget u-quality} " in *" u-quality "*)
    combou grid --envs hopper --variants ${SWEEP_VARIANTS:-b1 v3} --seeds ${SWEEP_SEEDS:-0 1} --profile study \
      --name u-quality --set data.n_unlabeled=62000 \
      --sweep data.unlabeled_source=${UQ_POINTS:-random,medium,medium-replay} --runner process --workers "$WORKERS" ;;
  esac
fi
if [ "$what" = report ] || [ "$what" = all ]; then
  # Each report keeps the runs already committed that this store lacks: --include of its own folder
  # and of results/earlier/ (the reports of sessions 5-7's store, gone with that machine; session 8
  # began on a fresh one). The paths are the snapshot's, that is, what is committed.
  report() {  # GRID_NAME RESULTS_DIR [more `combou report` arguments]
    local args=() d
    for d in "results/$2" "results/earlier/$2"; do
      if [ -f "$d/runs.csv" ]; then args+=(--include "$d"); fi
    done
    combou report --name "$1" --out "$ROOT/results/$2" "${args[@]}" "${@:3}"
  }
  report study study
  report study-pushdown-variant pushdown-variant || true  # once this store has that grid
  report study-bf16 bf16-parity || true  # once the parity step ran
  report study-candidates candidates || true
  report walker-horizon1 walker-horizon1 || true
  # once the sweeps ran; the 10k point is the main grid's hopper b1 and v3 (same keys)
  report label-budget label-budget --include-at data.n_labeled=10000 results/study || true
  report u-quality u-quality || true
  report study-cds-top cds-top || true  # once the cdstop step ran
  [ -f "$STUDY/crosscheck.csv" ] && cp "$STUDY/crosscheck.csv" "$ROOT/results/crosscheck.csv"
fi
