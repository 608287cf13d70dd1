"""The error bar of an online estimate: an estimator's empirical RMSE by age, from a file.

A table is measured at evaluation time (:mod:`laa_rl.error_by_age`) on held-out simulated
episodes and written beside the checkpoint as ``error_by_age.json``: for each estimator of
the run and each bin of the state-group age (in slots), the root-mean-square error per
estimated component over every (episode, slot) whose age falls in the bin. It is an
**empirical** error of the estimator on the training network's traffic, not a posterior:
it says how wrong this estimator was, on average, at this age, on episodes like those it
was tested on; it knows nothing of the particular trajectory being estimated.

File layout (strict JSON)::

    {"format": 1, "system": ..., "components": [...], "dt": seconds per slot,
     "network": {...}, "age_key": "age", "num_episodes": E, "episode_len": T, "seed": s,
     "estimators": {name: {"age_lo": [...], "age_hi": [...], "count": [...],
                           "rmse": [[per component] per bin]}}}

Bin ``b`` holds the ages ``age_lo[b] <= age < age_hi[b]`` (slots); the last bin's upper end
is the largest age measured plus one. An age past it gets the last bin's value (the error
of a long outage is the least well measured: read ``count``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

ERROR_FILE_NAME = "error_by_age.json"
FORMAT_VERSION = 1


@dataclass
class ErrorByAge:
    """One estimator's empirical RMSE per component by state-group age bin.

    Attributes:
        age_lo, age_hi: int64 [B], bin ``b`` holds ``age_lo[b] <= age < age_hi[b]`` (slots).
        rmse: float64 [B, target_dim], RMSE per component in the components' units.
        count: int64 [B], the (episode, slot) samples behind each bin.
        components: the names of the estimated components.
    """

    age_lo: torch.Tensor
    age_hi: torch.Tensor
    rmse: torch.Tensor
    count: torch.Tensor
    components: tuple[str, ...]

    def __post_init__(self) -> None:
        bins = self.age_lo.numel()
        if bins == 0 or self.age_hi.numel() != bins or self.count.numel() != bins:
            raise ValueError(
                f"an error table needs B >= 1 bins with age_lo, age_hi, count of B entries, "
                f"got {self.age_lo.numel()}, {self.age_hi.numel()}, {self.count.numel()}"
            )
        if self.rmse.shape != (bins, len(self.components)):
            raise ValueError(
                f"rmse has shape {list(self.rmse.shape)}; expected [{bins}, "
                f"{len(self.components)}] (bins x components {list(self.components)})"
            )
        gaps = self.age_lo[1:] != self.age_hi[:-1]
        if bool((self.age_hi <= self.age_lo).any()) or bool(gaps.any()):
            raise ValueError("error table bins must be contiguous and non-empty: lo < hi = next lo")

    def at(self, age_slots: torch.Tensor) -> torch.Tensor:
        """The expected RMSE [K, target_dim] at state-group ages ``age_slots`` [K] (slots):
        the bin holding each age; past the last bin, the last bin's value."""
        age = torch.as_tensor(age_slots, dtype=torch.int64).reshape(-1)
        index = torch.searchsorted(self.age_hi, age, right=True).clamp_max(self.rmse.shape[0] - 1)
        return self.rmse.index_select(0, index)

    def as_dict(self) -> dict:
        """The JSON entry of this estimator."""
        return {
            "age_lo": self.age_lo.tolist(),
            "age_hi": self.age_hi.tolist(),
            "count": self.count.tolist(),
            "rmse": self.rmse.tolist(),
        }

    @classmethod
    def from_dict(cls, entry: Mapping, components: Sequence[str]) -> ErrorByAge:
        """The table of one estimator's JSON entry."""
        return cls(
            age_lo=torch.tensor(entry["age_lo"], dtype=torch.int64),
            age_hi=torch.tensor(entry["age_hi"], dtype=torch.int64),
            rmse=torch.tensor(entry["rmse"], dtype=torch.float64),
            count=torch.tensor(entry["count"], dtype=torch.int64),
            components=tuple(str(c) for c in components),
        )


def bin_edges(max_age: int, *, dense_until: int = 8, growth: float = 1.25) -> list[int]:
    """Bin edges in slots covering ``0 .. max_age``: one bin per age up to
    ``dense_until``, then bins growing geometrically (by ``growth``); the last edge is
    ``max_age + 1``."""
    edges = list(range(min(dense_until, max_age + 1) + 1))
    while edges[-1] <= max_age:
        edges.append(max(edges[-1] + 1, math.ceil(edges[-1] * growth)))
    edges[-1] = max_age + 1
    return edges


def table_from_samples(
    sq_err: torch.Tensor,
    age_slots: torch.Tensor,
    components: Sequence[str],
    *,
    min_count: int = 1000,
) -> ErrorByAge:
    """The table of squared errors ``sq_err`` [M, D] at state-group ages ``age_slots`` [M]
    (int slots): the bins of :func:`bin_edges`, each with fewer than ``min_count`` samples
    merged into the next (the last into the one before it)."""
    age = age_slots.reshape(-1).to(torch.int64)
    sq_err = sq_err.reshape(age.numel(), -1).double()
    if age.numel() == 0:
        raise ValueError("no samples to measure an error table from")
    edges = torch.tensor(bin_edges(int(age.max())), dtype=torch.int64)
    index = torch.bucketize(age, edges, right=True) - 1
    n_bins = edges.numel() - 1
    count = torch.bincount(index, minlength=n_bins)
    sums = torch.zeros(n_bins, sq_err.shape[1], dtype=torch.float64).index_add_(0, index, sq_err)
    keep = _merged_bins(count.tolist(), min_count)
    lo, hi, c_out, s_out = [], [], [], []
    for first, last in keep:
        lo.append(int(edges[first]))
        hi.append(int(edges[last + 1]))
        c_out.append(int(count[first : last + 1].sum()))
        s_out.append(sums[first : last + 1].sum(0))
    counts = torch.tensor(c_out, dtype=torch.int64)
    rmse = (torch.stack(s_out) / counts.clamp_min(1)[:, None].double()).sqrt()
    return ErrorByAge(
        torch.tensor(lo), torch.tensor(hi), rmse, counts, tuple(str(c) for c in components)
    )


def _merged_bins(counts: list[int], min_count: int) -> list[tuple[int, int]]:
    """Runs ``(first, last)`` of consecutive bins, each run holding ``>= min_count``
    samples (the last run may be merged into the one before it)."""
    runs, first, total = [], 0, 0
    for i, c in enumerate(counts):
        total += c
        if total >= min_count:
            runs.append((first, i))
            first, total = i + 1, 0
    if first < len(counts):  # a tail with too few samples joins the last run
        runs[-1:] = [(runs[-1][0] if runs else first, len(counts) - 1)]
    return runs


def write_error_file(path: str | Path, header: Mapping, tables: Mapping[str, ErrorByAge]) -> Path:
    """Write ``tables`` (``{estimator name: table}``) with ``header`` as strict JSON."""
    path = Path(path)
    body = {"format": FORMAT_VERSION, **dict(header)}
    body["estimators"] = {name: table.as_dict() for name, table in tables.items()}
    text = json.dumps(body, indent=1, allow_nan=False)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text + "\n")
    tmp.replace(path)
    return path


def read_error_file(path: str | Path) -> dict:
    """The parsed file, with ``"tables"``: ``{estimator name: ErrorByAge}``."""
    path = Path(path)
    body = json.loads(path.read_text())
    if body.get("format") != FORMAT_VERSION or "estimators" not in body:
        raise ValueError(f"{path} is not an error_by_age file of format {FORMAT_VERSION}")
    components = body["components"]
    body["tables"] = {
        name: ErrorByAge.from_dict(entry, components) for name, entry in body["estimators"].items()
    }
    return body
