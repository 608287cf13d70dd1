"""Export a checkpoint's LAA step to a file that runs with torch alone (``docs/online.md``).

    python scripts/export_step.py CHECKPOINT_OR_NAME OUT.pt2

``CHECKPOINT_OR_NAME``: a checkpoint file, a run directory, or a name of
``outputs/reference/models.json``. The file stores the model's sizes, ``dt``, system,
known-control flag, components and its error table (``error_by_age.json`` beside the
checkpoint, when there is one); ``OnlineEstimator.from_export(OUT.pt2)`` runs from it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from laa_rl.online import OnlineEstimator
from laa_rl.online.export import export_laa_step


def online_model(source: str) -> OnlineEstimator:
    """The online LAA of a checkpoint path or a reference model name."""
    if Path(source).exists():
        return OnlineEstimator.from_checkpoint(source)
    return OnlineEstimator.from_name(source)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", help="checkpoint file, run directory or reference model name")
    parser.add_argument("out", type=Path, help="the .pt2 file to write")
    args = parser.parse_args()
    online = online_model(args.source)
    info = online.info
    meta = {
        "dt": online.dt,
        "system": info["system"],
        "known_control": online.known_control,
        "components": info["components"],
        "checkpoint": Path(info["checkpoint"]).name,
    }
    if online.error_table is not None:
        meta["error_by_age"] = online.error_table.as_dict()
    export_laa_step(online.estimator, args.out, **meta)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
