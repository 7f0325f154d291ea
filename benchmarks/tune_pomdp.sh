#!/usr/bin/env bash
# Tune ReMASTER (the MTSRNN policy) on one of rl-zoo3's POMDP envs with the zoo's own Optuna.
# Resumable: the study lives in an SQLite file under benchmarks/results/tuning/, and a rerun of
# the same command goes on until MAX_TRIALS trials have finished.
#
#   OMP_NUM_THREADS=1 benchmarks/tune_pomdp.sh PendulumNoVel-v1 40000 20
#
# Arguments: ENV_ID, env steps per trial, total trials, then any further arguments of the zoo's train
# (e.g. -params learning_starts:100). $TUNING_DIR moves the study and its logs, $PYTHON picks the
# interpreter (default: python on the PATH). TPE sampler (5 random trials first), median
# pruner, 4 evaluations of 5 deterministic episodes per trial. --seed 100 seeds the sampler and the
# trials' global RNG (the zoo does not seed the model itself): it is not one of the benchmark's
# evaluation seeds (0-2). The zoo writes its report CSV next to the logs when the study is done.
#
# benchmarks/enqueue_trial.py puts known configurations at the front of the study (a warm start).
# Stop a tuning run with kill -INT PID: Optuna then marks the trial in progress FAIL (its parameters
# can be enqueued again). A trial killed otherwise stays RUNNING in the study and counts toward
# MAX_TRIALS (optuna.Study.tell(n, state=FAIL) releases it). A second process on the same study
# (two cores) needs another sampler seed, given last: ... TRIALS --seed 101.
set -euo pipefail
env_id=${1:?ENV_ID}
steps=${2:?steps per trial}
max_trials=${3:?total trials}
shift 3
cd "$(dirname "$0")/.."
out=${TUNING_DIR:-benchmarks/results/tuning}
mkdir -p "$out"
exec "${PYTHON:-python}" -m sb3_remaster.zoo train --algo remaster --env "$env_id" -optimize \
    -n "$steps" --max-total-trials "$max_trials" --n-trials "$max_trials" \
    --sampler tpe --pruner median --n-startup-trials 5 --n-evaluations 4 --eval-episodes 5 \
    --seed 100 --num-threads 1 --no-optim-plots \
    --storage "sqlite:///$out/remaster_$env_id.db" --study-name "remaster_$env_id" \
    -f "$out/logs" "$@"
