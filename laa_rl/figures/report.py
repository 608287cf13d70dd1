"""Collect run directories into the paper's figures (Figs. 3-7) and a markdown table.

A run directory is what ``scripts/run.py`` writes: ``metrics.json`` (the RMSE of every
estimator per tested network setting and age key, and the noisy-age model of each noisy-age
setting, plus ``run``: what its LAA is); the figures read nothing else. Every
(run, setting, estimator) becomes one :class:`Record`; a :class:`FigureSpec` selects records
and names their series; :func:`figure_groups` arranges them as ``{p: {series: record}}``
per figure, for :func:`laa_rl.figures.plots.plot_rmse_bars` and :func:`markdown_table`.

The figures (``<name>_<system>_q<q>``), each with the hold floor and, for the linear
vehicle, the noise-control KF, next to the estimators of the paper's figure:

* ``fig3_known_control``: LAA trained with known control vs TVKF / UKF knowing every
  control (runs with ``age.known_control=true``, tested on their training network).
* ``fig4_age_vs_noage``: LAA, LAA without age, TVKF / UKF holding the last control
  (controls over the network; fixed-network runs on their training network).
* ``fig5_noisy_age``: the with-age runs of Fig. 4, every estimator with the true and the
  noisy age (drawn where a run was tested with ``noisy_age``), one series per noisy-age
  model (``per packet``, ``per slot``: ``eval.noisy_age_model``) found among the runs.
* ``fig6_varying_vs_fixed`` (q = 0.3, 0.5) and ``fig7_varying_vs_fixed`` (q = 0.007): the
  LAA trained on the time-varying network vs the LAAs trained on each fixed setting (drawn
  where a time-varying run exists).

Seeds are an axis: the records of one (figure, p, series) from runs with different
``seed`` s are aggregated (:func:`aggregate_seeds`) into their mean with a 95% interval
over seeds (Student's t on the per-seed RMSEs, ``n - 1`` degrees of freedom, floored at 0)
beside the interval over episodes (the mean of the seeds' own intervals). The baselines
are aggregated alike: each seed's runs score them on that seed's held-out episodes. Runs of
one series and p with the same seed (or none recorded), e.g. the baselines that the
with-age and the no-age run score on the same episodes, give one value: the first run
(sorted by path) is used and the number of runs is reported; differing values are listed
in :attr:`Report.conflicts`.
"""

from __future__ import annotations

import csv
import glob
import json
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from laa_rl.storage.rundir import PREVIOUS_DIR

FIG7_Q = 0.007  # the slow network of Fig. 7

#: display names of the estimators (``laa_rl.baselines.BASELINES`` plus ``laa``)
DISPLAY = {
    "hold": "hold",
    "kalman_noise": "KF (noise control)",
    "kalman_held": "TVKF (held control)",
    "kalman_known": "TVKF (known control)",
    "ukf_held": "UKF (held control)",
    "ukf_known": "UKF (known control)",
}


@dataclass(frozen=True)
class Record:
    """One estimator's score on one tested network setting and age key, in one run."""

    run: str
    system: str
    estimator: str
    age_key: str
    test_p: float
    test_q: float
    train_mode: str  # fixed | varying
    train_p: float | None
    train_q: float | None
    use_age: bool
    known_control: bool
    rmse: float
    ci_low: float
    ci_high: float
    components: Mapping[str, float] = field(default_factory=dict)
    num_episodes: int = 0
    num_slots: int = 0
    noisy_age_model: str | None = None  # per_packet | per_slot where age_key is noisy_age
    seed: int | None = None  # the run's seed (None: not recorded)
    num_seeds: int = 1  # > 1: a mean over seeds (aggregate_seeds)
    seed_ci_low: float = math.nan  # 95% interval over seeds (NaN for one seed)
    seed_ci_high: float = math.nan

    @property
    def interval(self) -> tuple[float, float]:
        """The interval a figure draws: over seeds when there are several, else episodes."""
        if self.num_seeds > 1:
            return self.seed_ci_low, self.seed_ci_high
        return self.ci_low, self.ci_high

    @property
    def on_training_network(self) -> bool:
        """Tested on the fixed network it was trained on."""
        return (
            self.train_mode == "fixed"
            and _same(self.train_p, self.test_p)
            and _same(self.train_q, self.test_q)
        )

    @property
    def label(self) -> str:
        """Series name: the estimator, for LAA with how it was trained."""
        if self.estimator != "laa":
            return DISPLAY.get(self.estimator, self.estimator)
        if self.known_control:
            return "LAA (known control)"
        if self.train_mode != "fixed":
            return "LAA (time-varying)"
        return "LAA" if self.use_age else "LAA (no age)"


def _same(a: float | None, b: float | None) -> bool:
    return a is not None and b is not None and math.isclose(a, b, rel_tol=1e-9)


# --------------------------------------------------------------------------- loading
def _run_info(run_dir: Path, metrics: Mapping) -> dict:
    """``metrics["run"]``: the facts of the model that the evaluation scored."""
    if "run" not in metrics:
        raise ValueError(
            f"{run_dir}: metrics.json has no 'run' entry (written by laa_rl.evaluate); "
            "evaluate the run again to rewrite it"
        )
    return dict(metrics["run"])


def _noisy_age_model(run_dir: Path, setting: Mapping) -> str | None:
    """How a setting's ``noisy_age`` was drawn: its ``noisy_age_model`` entry (``None``
    for the true age)."""
    if setting.get("age_key", "age") != "noisy_age":
        return None
    if not setting.get("noisy_age_model"):
        raise ValueError(
            f"{run_dir}: metrics.json setting {setting.get('label', setting['network'])!r} "
            "tests the noisy age but names no noisy_age_model; evaluate the run again"
        )
    return str(setting["noisy_age_model"])


def load_run(run_dir: str | Path) -> list[Record]:
    """The records of one run directory (``ValueError`` if it has no ``metrics.json``)."""
    run_dir = Path(run_dir)
    path = run_dir / "metrics.json"
    if not path.is_file():
        raise ValueError(f"{run_dir} is not a run directory: no metrics.json")
    metrics = json.loads(path.read_text())
    info = _run_info(run_dir, metrics)
    train_net = info["train_network"]
    fixed = train_net.get("mode", "fixed") == "fixed"
    records = []
    for setting in metrics["settings"]:
        net = setting["network"]
        if net.get("mode", "fixed") != "fixed":
            continue  # a varying test network has no single p to plot against
        noisy_age_model = _noisy_age_model(run_dir, setting)
        for name, s in setting["estimators"].items():
            lo, hi = s["rmse_total_ci95"]
            records.append(
                Record(
                    run=str(run_dir),
                    system=str(info["system"]),
                    estimator=name,
                    age_key=setting.get("age_key", "age"),
                    test_p=float(net["p"]),
                    test_q=float(net["q"]),
                    train_mode="fixed" if fixed else str(train_net.get("mode")),
                    train_p=float(train_net["p"]) if fixed else None,
                    train_q=float(train_net["q"]) if fixed else None,
                    use_age=bool(info["use_age"]),
                    known_control=bool(info["known_control"]),
                    rmse=float(s["rmse_total"]),
                    ci_low=math.nan if lo is None else float(lo),  # null: one episode
                    ci_high=math.nan if hi is None else float(hi),
                    components=dict(s.get("rmse_components", {})),
                    num_episodes=int(s.get("num_episodes", 0)),
                    num_slots=int(s.get("num_slots", 0)),
                    noisy_age_model=noisy_age_model,
                    seed=None if info.get("seed") is None else int(info["seed"]),
                )
            )
    return records


def find_runs(patterns: Iterable[str | Path]) -> list[Path]:
    """Run directories (holding ``metrics.json``) at or below the paths / globs given; an
    earlier run that a fresh start moved into a run's ``previous/<time>/`` is left out
    below a folder (named by itself, it is found)."""
    runs: set[Path] = set()
    for pattern in patterns:
        matches = glob.glob(str(pattern), recursive=True) or []
        for match in map(Path, matches):
            if (match / "metrics.json").is_file():
                runs.add(match)
            elif match.is_dir():
                found = (p.parent for p in match.rglob("metrics.json"))
                runs.update(run for run in found if not _set_aside(run.relative_to(match)))
            elif match.name == "metrics.json":
                runs.add(match.parent)
    return sorted(runs)


def _set_aside(relative: Path) -> bool:
    """Whether a run directory (relative to the folder searched) lies in a run's
    ``previous/`` (:func:`laa_rl.storage.rundir.set_aside_previous_run`)."""
    return PREVIOUS_DIR in relative.parts[:-1]


def collect(patterns: Iterable[str | Path]) -> list[Record]:
    """Every record of every run found by :func:`find_runs`."""
    return [r for run in find_runs(patterns) for r in load_run(run)]


# --------------------------------------------------------------------------- figures
@dataclass(frozen=True)
class FigureSpec:
    """A figure: which records it shows and under which series name (None: not shown)."""

    name: str
    title: str
    series: Callable[[Record], str | None]
    needs: Callable[[list[Record]], bool] = lambda records: True


def _baseline_or_laa(keep_laa: Callable[[Record], bool]) -> Callable[[Record], str | None]:
    def series(r: Record) -> str | None:
        if r.estimator == "laa":
            return r.label if keep_laa(r) else None
        return r.label

    return series


def _fig3(r: Record) -> str | None:
    if not (r.known_control and r.age_key == "age" and r.on_training_network):
        return None
    return r.label


def _fig4(r: Record) -> str | None:
    if r.known_control or r.age_key != "age" or not r.on_training_network:
        return None
    return None if math.isclose(r.test_q, FIG7_Q) else r.label  # Fig. 7's slow network


def _fig5(r: Record) -> str | None:
    if r.known_control or not r.on_training_network or not r.use_age:
        return None
    if math.isclose(r.test_q, FIG7_Q):
        return None
    if r.estimator == "hold":  # reads no age: one bar
        return r.label if r.age_key == "age" else None
    if r.age_key != "noisy_age":
        return f"{r.label}, true age"
    return f"{r.label}, noisy age ({str(r.noisy_age_model).replace('_', ' ')})"


def _fig67(r: Record) -> str | None:
    if r.known_control or r.age_key != "age" or not r.use_age:
        return None
    if r.estimator == "laa":
        if r.train_mode != "fixed":
            return r.label
        return "LAA (fixed network)" if r.on_training_network else None
    return r.label


def _has_noisy(records: list[Record]) -> bool:
    return any(r.age_key == "noisy_age" for r in records)


def _has_varying(records: list[Record]) -> bool:
    return any(r.estimator == "laa" and r.train_mode != "fixed" for r in records)


FIGURES = (
    FigureSpec("fig3_known_control", "known control: LAA vs model-based filters", _fig3),
    FigureSpec("fig4_age_vs_noage", "controls over the network: with and without age", _fig4),
    FigureSpec("fig5_noisy_age", "true vs noisy age at test time", _fig5, _has_noisy),
    FigureSpec(
        "fig6_varying_vs_fixed",
        "trained on a time-varying vs the fixed network",
        _fig67,
        _has_varying,
    ),
)


@dataclass
class Figure:
    """The numbers of one figure panel: ``groups[p][series] = record``."""

    name: str
    title: str
    system: str
    q: float
    groups: dict[float, dict[str, Record]]
    counts: dict[tuple[float, str], int]

    @property
    def series(self) -> list[str]:
        """Series names in order of first appearance (LAA first), the variants of one
        estimator (``"<estimator>, <age>"``) side by side."""
        names: list[str] = []
        for group in self.groups.values():
            names += [s for s in group if s not in names]
        bases = [s.split(", ")[0] for s in names]
        return sorted(
            names,
            key=lambda s: (not s.startswith("LAA"), bases.index(s.split(", ")[0]), names.index(s)),
        )


@dataclass
class Report:
    """All figures found in a set of records, and the values that disagreed across runs."""

    figures: list[Figure]
    conflicts: list[str]


def _figure_name(spec: FigureSpec, q: float) -> str:
    if spec.name == "fig6_varying_vs_fixed" and math.isclose(q, FIG7_Q):
        return "fig7_varying_vs_fixed"
    return spec.name


def figure_groups(records: Iterable[Record], specs: Iterable[FigureSpec] = FIGURES) -> Report:
    """Arrange ``records`` into the figures of ``specs``, one per (figure, system, q)."""
    records = sorted(records, key=lambda r: (r.run, r.test_p))
    figures, conflicts = [], []
    for spec in specs:
        panels: dict[tuple[str, float], list[tuple[str, Record]]] = {}
        for r in records:
            name = spec.series(r)
            if name is not None:
                panels.setdefault((r.system, r.test_q), []).append((name, r))
        for (system, q), items in sorted(panels.items()):
            if not spec.needs([r for _, r in items]) or not any(
                r.estimator == "laa" for _, r in items
            ):
                continue
            by_seed: dict[tuple[float, str], dict[int | None, Record]] = {}
            counts: dict[tuple[float, str], int] = {}
            for name, r in items:
                counts[(r.test_p, name)] = counts.get((r.test_p, name), 0) + 1
                seeds = by_seed.setdefault((r.test_p, name), {})
                first = seeds.setdefault(r.seed, r)
                if first is not r and not math.isclose(first.rmse, r.rmse, rel_tol=1e-9):
                    conflicts.append(
                        f"{spec.name} {system} q={q:g} p={r.test_p:g} {name}: "
                        f"{first.rmse:.6g} ({first.run}) vs {r.rmse:.6g} ({r.run})"
                    )
            groups: dict[float, dict[str, Record]] = {}
            for (p, name), seeds in by_seed.items():
                groups.setdefault(p, {})[name] = aggregate_seeds(list(seeds.values()))
            fig_name = _figure_name(spec, q)
            groups = dict(sorted(groups.items()))
            figures.append(Figure(fig_name, spec.title, system, q, groups, counts))
    return Report(figures, conflicts)


#: Student's t 0.975 quantiles for 1..30 degrees of freedom
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
         2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
         2.060, 2.056, 2.052, 2.048, 2.045, 2.042)  # fmt: skip


def t_quantile_975(dof: int) -> float:
    """Student's t 0.975 quantile (a table to 30 degrees of freedom, then the Cornish-Fisher
    expansion, within 1e-3)."""
    if dof < 1:
        raise ValueError(f"degrees of freedom must be >= 1, got {dof}")
    if dof <= len(_T975):
        return _T975[dof - 1]
    z = 1.959964
    return z + (z**3 + z) / (4 * dof) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * dof**2)


def aggregate_seeds(records: list[Record]) -> Record:
    """One record for the runs of different seeds in ``records`` (one record a seed): the
    mean RMSE (and components), the 95% interval over seeds ``mean +- t s / sqrt(n)``
    (floored at 0), the mean of the per-seed intervals over episodes. One record: itself."""
    if len(records) == 1:
        return records[0]
    n = len(records)
    values = [r.rmse for r in records]
    mean = sum(values) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    half = t_quantile_975(n - 1) * sd / math.sqrt(n)
    names = [c for c in records[0].components if all(c in r.components for r in records)]
    first = records[0]
    return replace(
        first,
        run=f"{first.run} (+{n - 1} seed{'s' if n > 2 else ''})",
        rmse=mean,
        ci_low=sum(r.ci_low for r in records) / n,
        ci_high=sum(r.ci_high for r in records) / n,
        components={c: sum(r.components[c] for r in records) / n for c in names},
        seed=None,
        num_seeds=n,
        seed_ci_low=max(mean - half, 0.0),
        seed_ci_high=mean + half,
    )


def figure_file_stem(fig: Figure) -> str:
    """``<name>_<system>_q<q>`` (``.`` -> ``p``), e.g. ``fig3_known_control_cartpole_q0p3``."""
    return f"{fig.name}_{fig.system}_q{fig.q:g}".replace(".", "p")


# --------------------------------------------------------------------------- table
def _cell(r: Record | None) -> str:
    if r is None:
        return "-"
    if r.num_seeds > 1:
        return (
            f"{r.rmse:.4g} [{r.seed_ci_low:.3g}, {r.seed_ci_high:.3g}] over {r.num_seeds} "
            f"seeds; episodes [{r.ci_low:.3g}, {r.ci_high:.3g}]"
        )
    return f"{r.rmse:.4g} [{r.ci_low:.3g}, {r.ci_high:.3g}]"


def markdown_table(report: Report) -> str:
    """One markdown table per figure: rows p, columns series, cells RMSE [95% CI]."""
    lines = ["# RMSE behind the figures", ""]
    lines += [
        "RMSE = sqrt(mean over slots and episodes of ||y - y^||^2) over the estimated "
        "components (their units), with a 95% confidence interval over episodes; where runs "
        "of several seeds give a value, their mean, the 95% interval over seeds (Student's "
        "t) and the mean of their intervals over episodes.",
        "",
    ]
    for fig in report.figures:
        series = fig.series
        any_rec = next(iter(next(iter(fig.groups.values())).values()))
        lines += [
            f"## {figure_file_stem(fig)}",
            "",
            f"{fig.title}; system {fig.system}, q = {fig.q:g}; "
            f"{any_rec.num_episodes} episodes x {any_rec.num_slots} slots.",
            "",
            "| p | " + " | ".join(series) + " |",
            "|---|" + "---|" * len(series),
        ]
        for p, group in fig.groups.items():
            lines.append(f"| {p:g} | " + " | ".join(_cell(group.get(s)) for s in series) + " |")
        lines.append("")
    if report.conflicts:
        lines += ["## Values that differed across runs (first run used)", ""]
        lines += [f"- {c}" for c in report.conflicts] + [""]
    return "\n".join(lines)


def write_records_csv(records: Iterable[Record], path: str | Path) -> Path:
    """Every record as one CSV row (components as ``rmse_<name>`` columns)."""
    records = list(records)
    comps = sorted({c for r in records for c in r.components})
    path = Path(path)
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        base = [k for k in asdict(records[0]) if k != "components"] if records else []
        writer.writerow(base + ["label"] + [f"rmse_{c}" for c in comps])
        for r in records:
            row = asdict(r)
            writer.writerow(
                [row[k] for k in base] + [r.label] + [r.components.get(c, "") for c in comps]
            )
    return path
