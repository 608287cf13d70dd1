"""The LAA's step as a file that runs with torch alone (``torch.export``).

:func:`export_laa_step` writes the one-slot cell of a trained LAA,
``(prev, y_tilde, age, h, c) -> (estimate, h, c)`` (every tensor ``[K, ...]`` float32 with
any ``K``), as a ``torch.export`` program (``.pt2``), with the model's description in the
file's ``laa_rl.json`` entry. Loading it needs torch only::

    import json, torch
    extra = {"laa_rl.json": ""}
    program = torch.export.load("laa_step.pt2", extra_files=extra)
    meta = json.loads(extra["laa_rl.json"])    # sizes, dt, system, known control, ...
    step = program.module()
    estimate, h, c = step(prev, y_tilde, age, h, c)

The caller keeps the state and the episode-start rule (``docs/online.md``): at a stream's
first slot ``prev = y_tilde[:, :target_dim]`` and ``h = c = 0``; ``age`` is ``[K, 2]`` in
slots (read only when ``meta["use_age"]``); with ``meta["carry_lstm_state"]`` false, ``h``
and ``c`` are zeros every slot. :class:`laa_rl.online.OnlineEstimator` does all of that and
runs from the file (:func:`load_exported_step`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from torch import nn

META_NAME = "laa_rl.json"


class LAAStep(nn.Module):
    """The LAA's :meth:`~laa_rl.estimators.laa.LAA.step` as a plain module of tensors."""

    def __init__(self, laa: nn.Module) -> None:
        super().__init__()
        self.laa = laa
        self.use_age = bool(laa.use_age)

    def forward(self, prev, y_tilde, age, h, c):
        return self.laa.step(prev, y_tilde, age if self.use_age else None, h, c)


def export_laa_step(laa: nn.Module, path: str | Path, **meta: Any) -> Path:
    """Export ``laa``'s step to ``path`` (``.pt2``) with its description (sizes, use of age,
    LSTM state carry; ``meta`` adds e.g. ``dt``, ``system``, ``known_control``,
    ``components``)."""
    path = Path(path)
    dtype = next(laa.parameters()).dtype
    batch = 3  # any K: the batch dim is dynamic
    example = (
        torch.zeros(batch, laa.target_dim, dtype=dtype),
        torch.zeros(batch, laa.measurement_dim, dtype=dtype),
        torch.zeros(batch, 2, dtype=dtype),
        torch.zeros(batch, laa.hidden_size, dtype=dtype),
        torch.zeros(batch, laa.hidden_size, dtype=dtype),
    )
    k = torch.export.Dim("streams")
    shapes = tuple({0: k} for _ in example)
    module = LAAStep(laa).eval()
    with torch.no_grad():
        program = torch.export.export(module, example, dynamic_shapes=shapes)
    description = {
        "format": 1,
        "measurement_dim": int(laa.measurement_dim),
        "target_dim": int(laa.target_dim),
        "hidden_size": int(laa.hidden_size),
        "use_age": bool(laa.use_age),
        "carry_lstm_state": bool(laa.carry_lstm_state),
        "dtype": str(dtype).removeprefix("torch."),
        **meta,
    }
    torch.export.save(program, path, extra_files={META_NAME: json.dumps(description)})
    return path


class ExportedStep:
    """An exported LAA step loaded from a file, with its description as attributes
    (``measurement_dim``, ``target_dim``, ``hidden_size``, ``use_age``,
    ``carry_lstm_state``, ``dtype``; ``meta`` holds the whole description)."""

    def __init__(self, path: str | Path) -> None:
        extra = {META_NAME: ""}
        program = torch.export.load(Path(path), extra_files=extra)
        if not extra[META_NAME]:
            raise ValueError(f"{path} is not an exported laa-rl step (no {META_NAME} entry)")
        self.meta = json.loads(extra[META_NAME])
        self.path = Path(path)
        self.cell_step = program.module()
        self.measurement_dim = int(self.meta["measurement_dim"])
        self.target_dim = int(self.meta["target_dim"])
        self.hidden_size = int(self.meta["hidden_size"])
        self.use_age = bool(self.meta["use_age"])
        self.carry_lstm_state = bool(self.meta["carry_lstm_state"])
        self.dtype = getattr(torch, self.meta["dtype"])


def load_exported_step(path: str | Path) -> ExportedStep:
    """The exported step of ``path`` (:func:`export_laa_step`)."""
    return ExportedStep(path)
