#!/usr/bin/env bash
# Regenerate outputs/reference/: every run of the paper's Figures 3-7 at a REDUCED budget,
# then the figures and the table. Not the paper's budget (train=paper eval=paper: days).
#
#   bash scripts/reproduce.sh                 # all runs, 2 jobs in parallel (joblib)
#   JOBS=1 bash scripts/reproduce.sh          # sequentially
#
# Budget: train=quick (512 episodes x 1000 slots, ~16k updates per model; the cartpole's as
# 128 x 4000, its system's minimum episode length) and eval=reduced
# (200 episodes x 4000 slots per tested setting); the with-age fixed models and the varying
# model are also evaluated on LONG_EPISODES (50) episodes of the paper's 40000 slots, and the
# with-age fixed models with the per-slot noisy age (Fig. 5), and the unweighted-loss ablation
# (the varying and six fixed with-age models, 14 more). Runs: fig3 6, fig4 24 (its with-age runs
# also give Fig. 5 and the fixed models of Fig. 6), fig67_varying 2, fig7_fixed 6 = 38
# models (the cartpole's, with the UKF baselines, cost the most).
# Seed 0 everywhere, so every run scores its baselines on the same held-out episodes.
set -euo pipefail
cd "$(dirname "$0")/.."
JOBS="${JOBS:-2}"
SWEEP="multirun/reference"
LAUNCH=(hydra/launcher=local "hydra.launcher.n_jobs=${JOBS}")
# the presets' defaults (age-balanced loss, increment units, per-packet noisy age)
BUDGET=(train=quick eval=reduced train.progress=false train.save_buffer=false)
# SYSTEM=linear_vehicle restricts every sweep to one system (outputs/reference/ was made so).
if [ -n "${SYSTEM:-}" ]; then BUDGET+=("system=${SYSTEM}"); fi

for exp in fig3_known_control fig4_age_vs_noage fig67_varying fig7_fixed; do
  python scripts/run.py -m "+experiment=${exp}" "${BUDGET[@]}" "${LAUNCH[@]}" \
    "hydra.sweep.dir=${SWEEP}/${exp}"
done

# the paper's episode length: the six fixed with-age models and the varying one, evaluated on
# LONG_EPISODES held-out episodes of 40000 slots (the paper: 200)
LONG_EPISODES="${LONG_EPISODES:-50}"
for run in "${SWEEP}"/fig4_age_vs_noage/*/ "${SWEEP}"/fig67_varying/*/; do
  grep -q "use_age: false" "${run}.hydra/config.yaml" && continue
  if [ -n "${SYSTEM:-}" ] && ! grep -q "name: ${SYSTEM}" "${run}.hydra/config.yaml"; then continue; fi
  out="${SWEEP}_40000/$(basename "$(dirname "${run}")")/$(basename "${run}")"
  [ -f "${out}/metrics.json" ] && continue
  # the paths are quoted for Hydra's override parser: sweep directory names hold = and ,
  python scripts/run.py +experiment=evaluate "checkpoint='${run}checkpoint.pt'" \
    "eval.num_episodes=${LONG_EPISODES}" eval.episode_len=40000 "hydra.run.dir='${out}'"
done

# Fig. 5's second noisy-age model: each with-age fixed model of Fig. 4 tested with the per-slot
# noisy age too (the sweeps test the default, per packet)
for run in "${SWEEP}"/fig4_age_vs_noage/*/; do
  grep -q "use_age: false" "${run}.hydra/config.yaml" && continue
  if [ -n "${SYSTEM:-}" ] && ! grep -q "name: ${SYSTEM}" "${run}.hydra/config.yaml"; then continue; fi
  out="${SWEEP}_per_slot/$(basename "${run}")"
  [ -f "${out}/metrics.json" ] && continue
  python scripts/run.py +experiment=evaluate +baselines=network_control \
    "checkpoint='${run}checkpoint.pt'" eval=reduced 'eval.age_keys=[noisy_age]' \
    eval.noisy_age_model=per_slot "hydra.run.dir='${out}'"
done

# the ablation of the loss: Algorithm 1's unweighted mean (train.loss_weighting=none) for the
# varying model and the six with-age fixed models; their metrics only (no model shipped)
for exp in fig67_varying fig4_age_vs_noage; do
  python scripts/run.py -m "+experiment=${exp}" estimator.use_age=true train.loss_weighting=none \
    "${BUDGET[@]}" "${LAUNCH[@]}" "hydra.sweep.dir=${SWEEP}_unweighted/${exp}"
done
python scripts/collect_runs.py "${SWEEP}_unweighted" outputs/reference/runs_unweighted --metrics-only

python scripts/make_figures.py "${SWEEP}" "${SWEEP}_per_slot" --out outputs/reference
python scripts/make_figures.py "${SWEEP}_40000" --out outputs/reference/episodes_40000
python scripts/collect_runs.py "${SWEEP}" outputs/reference/runs
python scripts/age_vs_rate.py --out outputs/reference/fig2_age_vs_rate
echo "figures and table in outputs/reference/ (runs in ${SWEEP}/)"
