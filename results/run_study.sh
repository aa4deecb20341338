#!/usr/bin/env bash
# The study behind results/: every command, by step. Each step is resumable: finished stages are cache
# hits and an interrupted COMBO stage resumes from its checkpoint, so a stopped step continues when it
# is run again. Each step ends with the report of the runs it made (into results/NAME).
#
#   bash results/run_study.sh list           the steps and what each runs (also --help)
#   bash results/run_study.sh STEP [STEP...] run those steps, in that order
#   bash results/run_study.sh all            every step of the study (not the budget study), in list order
#
# STUDY (default ~/combou-study, outside the checkout) holds the code snapshots and, unless COMBOU_HOME
# is set, the store and MLflow records ($STUDY/home). WORKERS (default 2) is the number of runs at a
# time: never more than the machine's cores (results/README.md, "Per-seed diagnostics"). Install first
# (`make install`: the checkout's .venv).
#
# The steps run from a snapshot of this checkout's HEAD ($STUDY/code-<commit>), so editing the checkout
# never reaches a running worker; artifact keys hash configs, not code, so a new snapshot reuses every
# cached stage. Reports are written into this checkout's results/.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"

# name|what it runs (the `list` text; each step's body is below, in do_STEP)
STEPS=(
  "pushdown|hopper b1, v3, seeds 0-1 under both readings of combo.push_down_states (study, study-pushdown-variant)"
  "grid|Table 1: hopper and walker2d, b1 b2 v1 v2 v3, seeds 0-2, --profile study --name study"
  "baselines|cql_uds, cds_uds and bc on both envs, seeds 0-2, in the study grid"
  "starts|the rollout-start ablations v1_ustarts and v2_lstarts, walker2d seeds 2 and 1, in the study grid"
  "parity|hopper b1 seeds 0-2 with bf16 products (--name study-bf16 --set run.matmul_precision=bf16)"
  "candidates|the 256x256 candidate of the study profile: hopper b1 seed 0, 50 epochs (--name study-candidates)"
  "walker-horizon1|walker2d b1 b2 v1 seed 0 with 1-step rollouts (--name walker-horizon1)"
  "cds-top|CDS+UDS with the UTDS code's top-fraction rule, seed 0 on both envs (--name study-cds-top)"
  "label-budget|hopper b1 v3 seeds 0-1 at 1k and 100k labels (--name label-budget; 10k is the study grid's)"
  "u-quality|hopper b1 v3 seeds 0-1 with 62k U from random, medium, medium-replay (--name u-quality)"
  "crosscheck|behaviour cloning (MSE) on L, seeds 0-2, and d3rlpy 1.1.1's COMBO (b1, UDS), seeds 0-1, both envs"
  "report|every report above again, from the store and the committed folders (results/*)"
  "budget-walker2d|walker2d b1 v1 v2 v3 seed 0, --profile budget --name budget (1000 epochs); report at epochs 100 300 1000"
  "budget-hopper|hopper b1 v1 v2 v3 seed 0, --profile budget --name budget (1000 epochs); report at epochs 100 300 1000"
  "budget-seed1|seed 1 of b1 b2 v1 v2 v3 on both envs, --profile budget --name budget --set combo.epochs=300"
  "budget-b2|b2 seed 0 on both envs, --profile budget --name budget --set combo.epochs=300"
  "budget-width|walker2d b1 v2 seed 0 with the paper profile's nets (256x256x256, 10 actions), --profile budget --name budget-width, to 300 epochs"
  "budget-export|the budget runs' artifacts and checkpoints into results/budget/state (commit it to move the study)"
  "budget-import|results/budget/state into COMBOU_HOME's store: a fresh machine resumes the budget runs from it"
  "triplets|hopper and walker2d b1 seeds 0-1, --profile study --name study-triplets --set combo.conservative_form=triplets"
  "bf16-walker2d|walker2d b1 v1 seeds 0-1, --profile study --name study-bf16-walker2d --set run.matmul_precision=bf16"
)
ALL="pushdown grid baselines starts parity candidates walker-horizon1 cds-top label-budget u-quality crosscheck report"

usage() {
  sed -n '2,13p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
  echo
  echo "steps:"
  local s
  for s in "${STEPS[@]}"; do printf '  %-16s %s\n' "${s%%|*}" "${s#*|}"; done
  cat <<'EOF'

Parts of a step (environment variables): GRID_ENVS GRID_VARIANTS GRID_SEEDS (grid); BASE_ENVS
BASE_VARIANTS BASE_SEEDS (baselines); STARTS_ENVS STARTS_SEEDS (starts); PAR_SEEDS (parity);
CAND_SEEDS (candidates); CDS_ENVS CDS_SEEDS (cds-top); SWEEP_VARIANTS SWEEP_SEEDS LB_POINTS UQ_POINTS
(label-budget, u-quality); CROSS_ENVS CROSS_SEEDS CROSS_VARIANTS (crosscheck); BUDGET_VARIANTS
BUDGET_SEEDS BUDGET_EPOCHS (budget-walker2d, budget-hopper: e.g.
BUDGET_VARIANTS="v2 v3" brings those two to a milestone first; BUDGET_SEEDS="0 1 2" BUDGET_EPOCHS=300
WORKERS=1 trains three seeds as one batch to epoch 300, and a larger BUDGET_EPOCHS extends them).
Add --dry-run to a step's `combou grid` line to see what a store lacks without running anything.
EOF
}

case "${1:-}" in
  ""|list|-h|--help|help) usage; exit 0 ;;
  all) set -- $ALL ;;
esac
for what in "$@"; do  # check every name before anything runs
  known=0
  for s in "${STEPS[@]}"; do [ "${s%%|*}" = "$what" ] && known=1; done
  [ "$known" = 1 ] || { echo "run_study.sh: no step '$what' (bash results/run_study.sh list)" >&2; exit 2; }
done

STUDY="${STUDY:-$HOME/combou-study}"
PY="${PY:-$ROOT/.venv/bin/python}"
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
# `nice` orders processes only within one scheduler group while the kernel groups them by login
# session (/proc/sys/kernel/sched_autogroup_enabled = 1): a niced study started with setsid took half
# the cores from a test suite started elsewhere (`python bench/autogroup_nice.py`: a niced busy loop
# started with setsid got half of a shared core; with its group niced too, 1%). So a study launched
# with setsid (`setsid nohup bash results/run_study.sh STEP ...`) lowers its own group's priority;
# run from a terminal it leaves the terminal's group alone.
leader="$(ps -o args= -p "$(ps -o sid= -p $$ | tr -d ' ')" 2>/dev/null || true)"
case "$leader" in
  *results/run_study.sh*) [ -w /proc/self/autogroup ] && echo 10 > /proc/self/autogroup ;;
esac
combou() { nice -n 10 "$PY" -m flows.cli "$@"; }

report() {  # GRID_NAME RESULTS_DIR [more `combou report` arguments]
  # Keeps the runs already committed that this store lacks: --include of the folder itself and of
  # results/earlier/ (the first store's reports, Intel Xeon, 2026-12-15 and 2026-12-16). The paths are
  # the snapshot's, that is, what is committed.
  local args=() d
  for d in "results/$2" "results/earlier/$2"; do
    if [ -f "$d/runs.csv" ]; then args+=(--include "$d"); fi
  done
  combou report --name "$1" --out "$ROOT/results/$2" ${args[@]+"${args[@]}"} "${@:3}"
}
budget_report() { combou report --name budget --out "$ROOT/results/budget" --at-epochs 100 300 1000; }

do_pushdown() {
  # Hopper b1 and v3, seeds 0 and 1, under both readings of combo.push_down_states. The "batch" runs
  # (the default) are the main grid's own runs (same keys).
  local seed
  for seed in 0 1; do
    combou grid --envs hopper --variants b1 v3 --seeds $seed --profile study --name study \
      --runner process --workers 1 &
    combou grid --envs hopper --variants b1 v3 --seeds $seed --profile study --name study-pushdown-variant \
      --set combo.push_down_states=variant --runner process --workers 1
    wait
  done
  report study-pushdown-variant pushdown-variant
}
do_grid() {
  # The 30-run grid in one launch, so both workers stay busy to the end; each MLflow run is FINISHED
  # as it lands, so `report` shows the runs done so far.
  combou grid --envs ${GRID_ENVS:-hopper walker2d} --variants ${GRID_VARIANTS:-all} --seeds ${GRID_SEEDS:-0 1 2} \
    --profile study --name study --runner process --workers "$WORKERS"
  report study study
}
do_baselines() {
  # CQL+UDS, CDS+UDS and BC in the grid's experiment, so Table 1 has their rows.
  combou grid --envs ${BASE_ENVS:-hopper walker2d} --variants ${BASE_VARIANTS:-cql_uds cds_uds bc} \
    --seeds ${BASE_SEEDS:-0 1 2} --profile study --name study --runner process --workers "$WORKERS"
  report study study
}
do_starts() {
  # Why b2, v2 and v3 fail on Walker2d: they put U's rows in the critic batch and branch rollouts from
  # U's states; b1 and v1 do neither. The ablations split the two (combou_core/variants.py): v2 with
  # rollouts from L only, v1 with rollouts from L∪U. They reuse v1's and v2's models.
  combou grid --envs ${STARTS_ENVS:-walker2d} --variants ablations --seeds ${STARTS_SEEDS:-2 1} \
    --profile study --name study --runner process --workers "$WORKERS"
  report study study
}
do_parity() {
  # COMBO's bf16 learning parity: hopper b1 with bf16 products; the fp32 arm is the main grid's hopper
  # b1 (train_combo's key holds the explicit precision; the dynamics and reward models are the grid's).
  # Run it after the grid: a model the grid has not made yet would otherwise be made here in bf16.
  combou grid --envs hopper --variants b1 --seeds ${PAR_SEEDS:-0 1 2} --profile study --name study-bf16 \
    --set run.matmul_precision=bf16 --runner process --workers 1
  report study-bf16 bf16-parity
}
do_candidates() {
  # A second candidate for the study profile at the chosen one's wall time: 256x256 nets for 50k steps,
  # evaluated every epoch (50 evaluations, as the chosen one). The chosen one's curve is the grid's
  # hopper b1 seed 0.
  combou grid --envs hopper --variants b1 --seeds ${CAND_SEEDS:-0} --profile study --name study-candidates \
    --set combo.sac.actor_hidden=[256,256] --set combo.sac.critic_hidden=[256,256] \
    --set combo.epochs=50 --set combo.eval_every=1 --set combo.checkpoint_every=1 --runner process --workers 1
  report study-candidates candidates
}
do_walker-horizon1() {
  # Walker2d's rollout length: the 1-step arm (OfflineRL-Kit's per-task setting, the study profile's
  # before 118dffa). The 5-step arm is the main grid's walker2d seed 0.
  combou grid --envs walker2d --variants b1 b2 v1 --seeds 0 --profile study --name walker-horizon1 \
    --set 'env_overrides={"walker2d": {"combo.rollout.horizon": 1}}' --runner process --workers "$WORKERS"
  report walker-horizon1 walker-horizon1
}
do_cds-top() {
  # CDS+UDS with the public UTDS code's rule (keep the top tenth of a 10x oversampled U batch by Q). The
  # paper's percentile rule kept almost no U row on either env, which makes cds_uds CQL on L alone.
  combou grid --envs ${CDS_ENVS:-hopper walker2d} --variants cds_uds --seeds ${CDS_SEEDS:-0} --profile study \
    --name study-cds-top --set cds.rule=top_fraction --runner process --workers "$WORKERS"
  report study-cds-top cds-top
}
do_label-budget() {
  # The label budget. n_labeled 10k is the main grid's point, the same keys: the report adds its runs
  # from results/study (--include-at) rather than a store without them making them again.
  combou grid --envs hopper --variants ${SWEEP_VARIANTS:-b1 v3} --seeds ${SWEEP_SEEDS:-0 1} --profile study \
    --name label-budget --sweep data.n_labeled=${LB_POINTS:-1000,100000} --runner process --workers "$WORKERS"
  report label-budget label-budget --include-at data.n_labeled=10000 results/study
}
do_u-quality() {
  # U's quality: all three U sets at the size of Hopper's medium-replay buffer, 62,000 transitions, so
  # only their source differs. b1 reads no U: one b1 run per seed serves all three points.
  combou grid --envs hopper --variants ${SWEEP_VARIANTS:-b1 v3} --seeds ${SWEEP_SEEDS:-0 1} --profile study \
    --name u-quality --set data.n_unlabeled=62000 \
    --sweep data.unlabeled_source=${UQ_POINTS:-random,medium,medium-replay} --runner process --workers "$WORKERS"
  report u-quality u-quality
}
do_crosscheck() {
  # BC on L (3 seeds) and d3rlpy 1.1.1's COMBO (b1, UDS; 2 seeds), same splits, same 100k steps.
  # crosscheck.py appends rows; a (method, env, variant, seed) that already has its row is skipped, and
  # a fresh machine starts from the committed rows. A d3rlpy run does not resume.
  [ -f "$STUDY/crosscheck.csv" ] || cp results/crosscheck.csv "$STUDY/crosscheck.csv"
  have() { grep -q "^$1,$2,$3,$4," "$STUDY/crosscheck.csv" 2>/dev/null; }
  bash "$ROOT/bench/setup_d3rlpy.sh"
  local env seed v
  for env in ${CROSS_ENVS:-hopper walker2d}; do
    for seed in 0 1 2; do
      have bc_mse $env L $seed || nice -n 10 "$PY" bench/crosscheck.py bc --env $env --seeds $seed --steps 100000 \
        --make-split --out "$STUDY/crosscheck.csv"
    done
    for seed in ${CROSS_SEEDS:-0 1}; do
      for v in ${CROSS_VARIANTS:-b1 uds}; do  # --make-split: a fresh store has no split yet
        have d3rlpy_combo $env $v $seed || nice -n 10 "$PY" bench/crosscheck.py d3rlpy --env $env --seeds $seed \
          --variants $v --steps 100000 --make-split --out "$STUDY/crosscheck.csv"
      done
    done
  done
  cp "$STUDY/crosscheck.csv" "$ROOT/results/crosscheck.csv"
}
do_report() {
  # A report whose grid this store lacks keeps its committed runs (--include) or fails; `|| true` lets
  # the others run.
  report study study
  report study-pushdown-variant pushdown-variant || true
  report study-bf16 bf16-parity || true
  report study-candidates candidates || true
  report walker-horizon1 walker-horizon1 || true
  report label-budget label-budget --include-at data.n_labeled=10000 results/study || true
  report u-quality u-quality || true
  report study-cds-top cds-top || true
  [ -f "$STUDY/crosscheck.csv" ] && cp "$STUDY/crosscheck.csv" "$ROOT/results/crosscheck.csv"
  return 0
}
do_budget-walker2d() {
  # The budget profile (pipeline/profiles/budget.toml): the study's data and nets on the paper's
  # 1000-epoch schedule, read at epochs 100, 300 and 1000 of one run.
  budget_grid walker2d
}
do_budget-hopper() { budget_grid hopper; }
budget_grid() {  # ENV: BUDGET_VARIANTS x BUDGET_SEEDS to BUDGET_EPOCHS
  # Seeds of one variant train as one seed batch (run.batch_seeds: the grid's choice, as many seeds a
  # batch as makes no more batches than WORKERS); each keeps its own key, and a larger BUDGET_EPOCHS
  # extends a batch's runs as one batch again.
  combou grid --envs "$1" --variants ${BUDGET_VARIANTS:-b1 v1 v2 v3} --seeds ${BUDGET_SEEDS:-0} \
    --profile budget --name budget --set combo.epochs="${BUDGET_EPOCHS:-1000}" --runner process --workers "$WORKERS"
  budget_report
}
do_budget-seed1() {
  # 300 epochs of the 1000-epoch schedule: the same command with a larger combo.epochs continues them.
  combou grid --envs hopper walker2d --variants b1 b2 v1 v2 v3 --seeds 1 --profile budget --name budget \
    --set combo.epochs=300 --runner process --workers "$WORKERS"
  budget_report
}
do_budget-b2() {
  combou grid --envs hopper walker2d --variants b2 --seeds 0 --profile budget --name budget \
    --set combo.epochs=300 --runner process --workers "$WORKERS"
  budget_report
}
do_budget-width() {
  # Width apart from budget: the budget profile with the paper profile's actor, critic and number of
  # sampled actions, beside the 128x128 runs' 300k milestone (results/budget).
  local wide='[256,256,256]'
  combou grid --envs walker2d --variants b1 v2 --seeds 0 --profile budget --name budget-width \
    --set combo.sac.actor_hidden="$wide" --set combo.sac.critic_hidden="$wide" --set combo.num_repeat=10 \
    --set combo.epochs="${BUDGET_EPOCHS:-300}" --runner process --workers "$WORKERS"
  combou report --name budget-width --out "$ROOT/results/budget-width" --at-epochs 100 300
}
budget_runs() {  # "SEED..." VARIANT...: ENV/VARIANT/SEED on both envs
  local seeds=$1 e v s; shift
  for e in hopper walker2d; do for v in "$@"; do for s in $seeds; do echo "$e/$v/$s"; done; done; done
}
do_budget-export() {
  # What resuming needs, without the 1M random data set and the L∪U split (regenerated) and without
  # the model buffers (refilled on resume): docs/signals.md, "Moving a run to another machine". Every
  # budget run of seeds 0-2 at 1,000, 300 and 100 epochs (BUDGET_EPOCHS); one not started is skipped.
  local out="$ROOT/results/budget/state" e
  for e in 1000 300 100; do
    combou export $(budget_runs "0 1 2" b1 b2 v1 v2 v3) "$out" --profile budget --set combo.epochs=$e
  done
}
do_budget-import() { combou import "$ROOT/results/budget/state"; }
do_triplets() {
  # The conservative term in OfflineRL-Kit's form (a logsumexp over each repeat's 3 values).
  combou grid --envs hopper walker2d --variants b1 --seeds 0 1 --profile study --name study-triplets \
    --set combo.conservative_form=triplets --runner process --workers "$WORKERS"
  report study-triplets study-triplets
}
do_bf16-walker2d() {
  # bf16 parity on Walker2d; the fp32 arm is the main grid's walker2d b1 and v1 seeds 0-1.
  combou grid --envs walker2d --variants b1 v1 --seeds 0 1 --profile study --name study-bf16-walker2d \
    --set run.matmul_precision=bf16 --runner process --workers "$WORKERS"
  report study-bf16-walker2d study-bf16-walker2d
}

# Bash reads a script as it runs it: one braced block, read whole before it starts, that exits at its
# end keeps an edit of this file (a commit, a pull) made while a step runs from running as more lines.
{
  for what in "$@"; do
    echo "== run_study.sh $what ($(date -u '+%Y-%m-%d %H:%M UTC'), code ${head:0:12}, COMBOU_HOME=$COMBOU_HOME)"
    "do_$what"
  done
  exit
}
