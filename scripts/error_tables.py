"""Measure and write ``error_by_age.json`` beside the checkpoints of the reference models
(``outputs/reference/models.json``): the online estimator's error bar
(:mod:`laa_rl.error_by_age`, ``docs/online.md``).

    python scripts/error_tables.py [--episodes 64] [--slots 4000] [--names NAME ...]

Each model's LAA and its run's baselines are scored on ``--episodes`` held-out episodes of
``--slots`` slots of its training network (true age), seeded as the evaluation job seeds
its own (``seed + eval.seed_offset + ERROR_SEED_OFFSET``). A run's evaluation job
(``scripts/run.py``) writes the same file into its run directory with the eval budget.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from tqdm import tqdm

from laa_rl.error_by_age import ERROR_SEED_OFFSET, measure_error_tables
from laa_rl.online.error_table import ERROR_FILE_NAME, write_error_file
from laa_rl.online.models import MODELS_INDEX, REPO_ROOT, estimator_from_checkpoint, model_config
from laa_rl.settings import eval_settings
from laa_rl.storage.checkpoint import load_checkpoint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", type=Path, default=REPO_ROOT / MODELS_INDEX)
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--slots", type=int, default=4000)
    parser.add_argument("--names", nargs="*", help="only these models (default: all)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    entries = json.loads(args.models.read_text())
    if args.names:
        entries = [e for e in entries if e["name"] in set(args.names)]
    root = args.models.resolve().parents[2]
    for entry in tqdm(entries, desc="models"):
        path = root / entry["checkpoint"]
        cfg = model_config(load_checkpoint(path), path)
        laa, _ = estimator_from_checkpoint(path)
        seed = eval_settings(cfg).env_seed(cfg.seed) + ERROR_SEED_OFFSET
        start = time.perf_counter()
        header, tables = measure_error_tables(
            cfg, laa, num_episodes=args.episodes, episode_len=args.slots, seed=seed
        )
        write_error_file(path.parent / ERROR_FILE_NAME, header, tables)
        tqdm.write(f"{entry['name']}: {sorted(tables)} in {time.perf_counter() - start:.1f} s")


if __name__ == "__main__":
    main()
