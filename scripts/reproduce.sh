#!/usr/bin/env bash
# Regenerate outputs/reference/: every run of the paper's Figures 3-7 at a REDUCED budget,
# then the figures and the table. Not the paper's budget (train=paper eval=paper: days).
#
#   bash scripts/reproduce.sh                 # all runs, 2 jobs in parallel (joblib)
#   JOBS=1 bash scripts/reproduce.sh          # sequentially
#
# Budget: train=quick (512 episodes x 1000 slots, ~16k updates per model) and eval=reduced
# (200 episodes x 4000 slots per tested setting). Runs: fig3 6, fig4 24 (its with-age runs
# also give Fig. 5 and the fixed models of Fig. 6), fig67_varying 2, fig7_fixed 6 = 38
# models. About 20 min per system with 2 jobs on the project's 2-core CPU.
# Seed 0 everywhere, so every run scores its baselines on the same held-out episodes.
set -euo pipefail
cd "$(dirname "$0")/.."
JOBS="${JOBS:-2}"
SWEEP="multirun/reference"
LAUNCH=(hydra/launcher=local "hydra.launcher.n_jobs=${JOBS}")
# train.loss_units=measurement: the paper's loss, what outputs/reference/ was made with (the
# presets now default to increment units; see conf/train/quick.yaml and the README)
BUDGET=(train=quick eval=reduced train.progress=false train.save_buffer=false
  train.loss_units=measurement)
# SYSTEM=linear_vehicle restricts every sweep to one system (outputs/reference/ was made so).
if [ -n "${SYSTEM:-}" ]; then BUDGET+=("system=${SYSTEM}"); fi

for exp in fig3_known_control fig4_age_vs_noage fig67_varying fig7_fixed; do
  python scripts/run.py -m "+experiment=${exp}" "${BUDGET[@]}" "${LAUNCH[@]}" \
    "hydra.sweep.dir=${SWEEP}/${exp}"
done

python scripts/make_figures.py "${SWEEP}" --out outputs/reference
python scripts/collect_runs.py "${SWEEP}" outputs/reference/runs
python scripts/age_vs_rate.py --out outputs/reference/fig2_age_vs_rate
echo "figures and table in outputs/reference/ (runs in ${SWEEP}/)"
