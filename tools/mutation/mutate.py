"""Mutation testing of laa-rl's core: plant one small bug at a time, run the tests that
should catch it, count what survives.

    python tools/mutation/mutate.py --list                       # the targets of targets.toml
    nice -n 10 python tools/mutation/mutate.py network.queue network.theory
    python tools/mutation/mutate.py train.loss --max-mutants 5   # a smoke run
    nice -n 15 python tools/mutation/mutate.py estimators.filters --sample 60   # an estimate
    python tools/mutation/mutate.py network.queue --rerun outputs/mutation/results.jsonl
    python tools/mutation/mutate.py network.queue --summarise first.jsonl rerun.jsonl

(a rerun's own summary counts only the survivors it reran: ``--summarise`` merges it with
the first run, the rerun's verdicts replacing the first ones)

What it does, per target of ``tools/mutation/targets.toml`` (a file, the functions to mutate
in it, and the test stages that should catch a bug there):

1. **Snapshot**: the committed tree (``git archive HEAD``, or ``--rev REV``: runs split
   over several calls then mutate the same commit; ``--worktree`` copies the working tree
   instead) is unpacked into a scratch directory; ``--take REV:PATH`` puts a file of another
   commit over it (a rerun of the survivors with tests written after the run's commit).
   The repository itself is never touched, so others can keep working and testing in it.
2. **Mutants**: the AST of each named function is walked and every site of these operators
   gives one mutant each (strings, f-strings, ``raise`` statements, docstrings and type
   annotations are left alone):

   - arithmetic ``+ -``, ``* /``, ``// -> /``, ``** -> *``, ``% -> //``, ``& |``, ``<< >>``,
     augmented assignments the same way;
   - comparisons ``< -> <=, >=``, ``<= -> <, >``, ``== !=``, ``is / is not``, ``in / not in``;
   - ``and or``; unary minus / ``not`` / ``~`` dropped;
   - numbers ``n -> n + 1`` (ints), ``x -> 2 x`` (floats, ``0.0 -> 1.0``); ``True False``;
   - calls: ``min max``, ``minimum maximum``, ``amin amax``, ``sum mean``, ``floor ceil``,
     ``any all``, ``argmin argmax``, ``clamp_min clamp_max``, ``logical_and logical_or``,
     and ``where(c, a, b) -> where(c, b, a)``;
   - an expression statement (a call for its side effect: ``x.index_copy_(...)``,
     ``torch.minimum(..., out=...)``) replaced by ``pass``.

   The mutated text replaces the node's source span only (the rest of the file is kept
   byte for byte) and must compile.
3. **Runs**: a clean run of the target's tests first (it must pass; its time sets the
   timeout, ``timeout_factor`` x clean + 10 s). Then each mutant is written into the
   snapshot and the stages run in a forked child of a parent that has already imported
   torch, torchrl, tensordict, hydra, numpy and pytest, so a mutant costs its tests, not
   the imports. ``laa_rl`` itself is imported fresh in every child (and no bytecode is
   cached), so the child sees the mutant. A stage that fails kills the mutant (later
   stages are skipped); a child past the timeout is killed and counts as killed too.
   With ``--sample N`` (``--sample-seed``, default 0) only a seeded random sample of ``N``
   mutants per target runs (see :func:`sample_mutants`: every mutant has the same chance
   ``N / total``, and each function gets its share of the sample, +-1), so the kill rate
   estimates the whole target's; ``--max-mutants N`` takes the first ``N`` instead (a smoke
   run, biased to the first functions).
4. **Report**: ``<out>/results.jsonl`` (one line per mutant: id, status, seconds, the
   mutated line) and ``<out>/summary.md``: per target the mutants, killed, survived, the
   ones listed as equivalent in ``tools/mutation/equivalent.toml`` (with the reason), and
   the kill rate of the non-equivalent ones, with every survivor shown. A target run in
   part (a sample) says so (``40 of 192``), with a 95% Wilson interval for its kill rate.

Mutant ids are ``<file>::<function>::<operator>::<original> -> <mutated>#<k>`` (k counts
equal ids within the function), so they survive edits elsewhere in the file.
"""

from __future__ import annotations

import argparse
import ast
import copy
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]

BINOP_SWAPS = {
    ast.Add: [ast.Sub],
    ast.Sub: [ast.Add],
    ast.Mult: [ast.Div],
    ast.Div: [ast.Mult],
    ast.FloorDiv: [ast.Div],
    ast.Pow: [ast.Mult],
    ast.Mod: [ast.FloorDiv],
    ast.BitAnd: [ast.BitOr],
    ast.BitOr: [ast.BitAnd],
    ast.LShift: [ast.RShift],
    ast.RShift: [ast.LShift],
}
COMPARE_SWAPS = {
    ast.Lt: [ast.LtE, ast.GtE],
    ast.LtE: [ast.Lt, ast.Gt],
    ast.Gt: [ast.GtE, ast.LtE],
    ast.GtE: [ast.Gt, ast.Lt],
    ast.Eq: [ast.NotEq],
    ast.NotEq: [ast.Eq],
    ast.Is: [ast.IsNot],
    ast.IsNot: [ast.Is],
    ast.In: [ast.NotIn],
    ast.NotIn: [ast.In],
}
CALL_SWAPS = {
    "min": "max",
    "max": "min",
    "minimum": "maximum",
    "maximum": "minimum",
    "amin": "amax",
    "amax": "amin",
    "sum": "mean",
    "mean": "sum",
    "floor": "ceil",
    "ceil": "floor",
    "any": "all",
    "all": "any",
    "argmin": "argmax",
    "argmax": "argmin",
    "clamp_min": "clamp_max",
    "clamp_max": "clamp_min",
    "logical_and": "logical_or",
    "logical_or": "logical_and",
}
#: third-party modules the fork server imports once (never laa_rl)
PRELOAD = ("numpy", "torch", "tensordict", "torchrl", "omegaconf", "hydra", "pytest", "tqdm")


# --------------------------------------------------------------------------- mutants
@dataclass
class Mutant:
    """One planted bug: a source span of one function replaced by a mutated text."""

    id: str
    file: str
    function: str
    operator: str
    line: int
    start: int  # character offsets into the file's source
    end: int
    replacement: str
    before: str  # the mutated line, before and after (for the report)
    after: str


def _functions(tree: ast.Module, names: list[str]) -> Iterator[tuple[str, ast.AST]]:
    """``(qualified name, node)`` of the functions named ``f`` or ``Class.f`` (``*``: all)."""
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            if "*" in names or node.name in names:
                yield node.name, node
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                qual = f"{node.name}.{item.name}" if hasattr(item, "name") else ""
                is_def = isinstance(item, ast.FunctionDef | ast.AsyncFunctionDef)
                if is_def and ("*" in names or qual in names or f"{node.name}.*" in names):
                    yield qual, item


def _skipped_nodes(func: ast.AST) -> set[int]:
    """ids of nodes not to mutate: annotations, docstrings, f-strings, raise statements."""
    skip: set[int] = set()

    def mark(node: ast.AST | None) -> None:
        if node is not None:
            skip.update(id(n) for n in ast.walk(node))

    for node in ast.walk(func):
        if isinstance(node, ast.arguments):
            for arg in [*node.posonlyargs, *node.args, *node.kwonlyargs]:
                mark(arg.annotation)
            for arg in (node.vararg, node.kwarg):
                if arg is not None:
                    mark(arg.annotation)
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            mark(node.returns)
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                mark(body[0])  # docstring
        elif isinstance(node, ast.AnnAssign):
            mark(node.annotation)
        elif isinstance(node, ast.JoinedStr | ast.Raise):
            mark(node)
    return skip


def _variants(node: ast.AST) -> Iterator[tuple[str, ast.AST | str]]:
    """``(operator name, mutated node or replacement text)`` for one AST node."""
    if isinstance(node, ast.BinOp):
        for new in BINOP_SWAPS.get(type(node.op), []):
            yield "binop", ast.BinOp(copy.deepcopy(node.left), new(), copy.deepcopy(node.right))
    elif isinstance(node, ast.AugAssign):
        for new in BINOP_SWAPS.get(type(node.op), []):
            yield "augassign", ast.AugAssign(copy.deepcopy(node.target), new(), node.value)
    elif isinstance(node, ast.Compare):
        for i, op in enumerate(node.ops):
            for new in COMPARE_SWAPS.get(type(op), []):
                mutated = copy.deepcopy(node)
                mutated.ops[i] = new()
                yield "compare", mutated
    elif isinstance(node, ast.BoolOp):
        other = ast.Or() if isinstance(node.op, ast.And) else ast.And()
        yield "boolop", ast.BoolOp(other, copy.deepcopy(node.values))
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub | ast.Not | ast.Invert):
        yield "unary-drop", copy.deepcopy(node.operand)
    elif isinstance(node, ast.Constant):
        value = node.value
        if isinstance(value, bool):
            yield "bool", ast.Constant(not value)
        elif isinstance(value, int):
            yield "number", ast.Constant(value + 1)
        elif isinstance(value, float):
            yield "number", ast.Constant(2 * value if value != 0 else 1.0)
    elif isinstance(node, ast.Call):
        func = node.func
        name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
        if name in CALL_SWAPS:
            mutated = copy.deepcopy(node)
            if isinstance(mutated.func, ast.Attribute):
                mutated.func.attr = CALL_SWAPS[name]
            else:
                mutated.func.id = CALL_SWAPS[name]
            yield "call-swap", mutated
        if name == "where" and len(node.args) == 3:
            mutated = copy.deepcopy(node)
            mutated.args[1], mutated.args[2] = mutated.args[2], mutated.args[1]
            yield "where-swap", mutated
    elif isinstance(node, ast.Expr) and isinstance(node.value, ast.Call):
        yield "statement-drop", "pass"


def _offsets(source: str) -> list[int]:
    """Character offset of the start of every line (1-based lines: index line - 1)."""
    starts, total = [], 0
    for line in source.splitlines(keepends=True):
        starts.append(total)
        total += len(line)
    return starts


def make_mutants(file: str, source: str, functions: list[str]) -> list[Mutant]:
    """Every mutant of the named functions of ``source`` (see the module doc)."""
    tree = ast.parse(source)
    starts = _offsets(source)
    lines = source.splitlines()
    mutants: list[Mutant] = []
    for qual, func in _functions(tree, functions):
        skip = _skipped_nodes(func)
        seen: dict[str, int] = {}
        nodes = [n for stmt in func.body for n in ast.walk(stmt)]
        for node in nodes:
            if id(node) in skip or not hasattr(node, "end_col_offset"):
                continue
            original = ast.get_source_segment(source, node)
            if original is None:
                continue
            for operator, variant in _variants(node):
                if isinstance(variant, str):
                    text = variant
                elif isinstance(node, ast.stmt):
                    text = ast.unparse(variant)
                else:
                    text = f"({ast.unparse(variant)})"
                start = starts[node.lineno - 1] + _col(lines[node.lineno - 1], node.col_offset)
                end_line = lines[node.end_lineno - 1]
                end = starts[node.end_lineno - 1] + _col(end_line, node.end_col_offset)
                mutated_source = source[:start] + text + source[end:]
                try:
                    compile(mutated_source, file, "exec")
                except SyntaxError:
                    continue
                short = " ".join(original.split())
                short = short if len(short) <= 60 else short[:57] + "..."
                key = f"{file}::{qual}::{operator}::{short} -> {' '.join(text.split())[:60]}"
                seen[key] = seen.get(key, -1) + 1
                after_lines = mutated_source.splitlines()
                mutants.append(
                    Mutant(
                        id=f"{key}#{seen[key]}",
                        file=file,
                        function=qual,
                        operator=operator,
                        line=node.lineno,
                        start=start,
                        end=end,
                        replacement=text,
                        before=lines[node.lineno - 1].strip(),
                        after=after_lines[node.lineno - 1].strip(),
                    )
                )
    return mutants


def _col(line: str, byte_col: int) -> int:
    """AST columns count UTF-8 bytes; the text offsets count characters."""
    return len(line.encode()[:byte_col].decode(errors="ignore"))


def sample_mutants(mutants: list[Mutant], n: int, seed: int, name: str) -> list[Mutant]:
    """A seeded random sample of ``n`` of ``mutants``, stratified over their functions.

    The mutants are shuffled within each function (``file::function``), the functions are
    laid end to end in their order, and every ``total / n``-th mutant is taken from a random
    start (systematic sampling): each mutant is taken with probability ``n / total``, each
    function gets ``n`` x its share of the mutants, rounded up or down, and no mutant twice.
    The generator is seeded by ``seed`` and the target's ``name``, so a seed gives the same
    sample on every run and machine, and targets get independent samples. The sample keeps
    the mutants' order in the file.
    """
    if n >= len(mutants):
        return list(mutants)
    if n < 1:
        raise ValueError(f"sample size must be >= 1, got {n}")
    rng = random.Random(f"{seed}:{name}")
    strata: dict[tuple[str, str], list[int]] = {}
    for index, mutant in enumerate(mutants):
        strata.setdefault((mutant.file, mutant.function), []).append(index)
    order: list[int] = []
    for indices in strata.values():
        rng.shuffle(indices)
        order += indices
    step = len(mutants) / n
    start = rng.random() * step
    chosen = {order[math.floor(start + k * step)] for k in range(n)}
    return [mutants[i] for i in sorted(chosen)]


def wilson_interval(killed: int, total: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval of a proportion ``killed / total`` (95% for ``z = 1.96``).

    No finite-population correction: for a sample of a target's mutants it is a little
    wider than it need be. ``(0, 1)`` when ``total`` is 0.
    """
    if total == 0:
        return 0.0, 1.0
    p = killed / total
    denominator = 1 + z * z / total
    centre = (p + z * z / (2 * total)) / denominator
    half = z * math.sqrt(p * (1 - p) / total + z * z / (4 * total * total)) / denominator
    return max(centre - half, 0.0), min(centre + half, 1.0)


# --------------------------------------------------------------------------- runner
class ForkRunner:
    """Runs pytest in forked children of a process that imported the heavy modules once."""

    def __init__(self, snapshot: Path, pytest_args: list[str]) -> None:
        self.snapshot = snapshot
        self.pytest_args = pytest_args
        sys.dont_write_bytecode = True  # a mutant must never be served from a stale .pyc
        os.environ["PYTHONDONTWRITEBYTECODE"] = "1"
        os.environ["MPLBACKEND"] = "Agg"
        for name in PRELOAD:
            __import__(name)
        import torch

        torch.set_num_threads(1)

    def run(self, stage: list[str], timeout: float) -> tuple[str, float]:
        """``("pass" | "fail" | "timeout" | "error", seconds)`` of one pytest stage."""
        start = time.perf_counter()
        pid = os.fork()
        if pid == 0:  # child: a fresh laa_rl from the snapshot, then pytest
            os.setpgid(0, 0)
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)
            os.dup2(devnull, 2)
            os.chdir(self.snapshot)
            sys.path.insert(0, str(self.snapshot))
            for name in [m for m in sys.modules if m == "laa_rl" or m.startswith("laa_rl.")]:
                del sys.modules[name]
            import pytest

            try:
                code = int(pytest.main([*self.pytest_args, *stage]))
            except BaseException:  # noqa: BLE001 (anything raised is a dead mutant)
                code = 3
            os._exit(code)
        deadline = start + timeout
        while True:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            if time.perf_counter() > deadline:
                os.killpg(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                return "timeout", time.perf_counter() - start
            time.sleep(0.02)
        seconds = time.perf_counter() - start
        if os.WIFSIGNALED(status):
            return "error", seconds
        code = os.WEXITSTATUS(status)
        if code == 0:
            return "pass", seconds
        if code == 5:
            raise RuntimeError(f"no test collected by stage {stage}: fix targets.toml")
        return ("fail" if code == 1 else "error"), seconds


def snapshot_tree(dest: Path, worktree: bool, rev: str = "HEAD") -> None:
    """The repository's tree at ``rev`` (or its working tree) unpacked into ``dest``."""
    if worktree:
        files = subprocess.run(
            ["git", "ls-files", "-co", "--exclude-standard"],
            cwd=ROOT,
            check=True,
            capture_output=True,
            text=True,
        ).stdout.split()
        for name in files:
            src = ROOT / name
            if src.is_file():
                (dest / name).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, dest / name)
        return
    archive = subprocess.run(["git", "archive", rev], cwd=ROOT, check=True, capture_output=True)
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive.stdout, check=True)


def take_file(dest: Path, spec: str) -> None:
    """``REV:PATH`` (git's notation): the file ``PATH`` at commit ``REV`` written into ``dest``."""
    rev, sep, path = spec.partition(":")
    if not sep or not path:
        raise ValueError(f"--take needs REV:PATH, got {spec!r}")
    text = subprocess.run(
        ["git", "show", f"{rev}:{path}"], cwd=ROOT, check=True, capture_output=True
    ).stdout
    (dest / path).parent.mkdir(parents=True, exist_ok=True)
    (dest / path).write_bytes(text)


def _source(file: str, worktree: bool, rev: str = "HEAD") -> str:
    """The text of ``file`` as the run will see it: at ``rev`` or in the working tree."""
    if worktree:
        return (ROOT / file).read_text()
    return subprocess.run(
        ["git", "show", f"{rev}:{file}"], cwd=ROOT, check=True, capture_output=True, text=True
    ).stdout


def _describe(args: argparse.Namespace) -> str:
    """Which tree a run mutated: the working tree or a commit (its short hash)."""
    if args.worktree:
        return "the working tree"
    commit = subprocess.run(
        ["git", "rev-parse", "--short", args.rev], cwd=ROOT, check=True, capture_output=True
    )
    taken = f", with {', '.join(args.take)}" if args.take else ""
    return f"commit {commit.stdout.decode().strip()}{taken}"


def load_equivalent(path: Path) -> dict[str, str]:
    """``{mutant id: reason}`` from equivalent.toml (``[[equivalent]] id = ..., reason = ...``)."""
    if not path.is_file():
        return {}
    return {e["id"]: e["reason"] for e in tomllib.loads(path.read_text()).get("equivalent", [])}


def _files(target: dict) -> list[str]:
    """A target's ``file``: one path or a list of paths."""
    files = target["file"]
    return [files] if isinstance(files, str) else list(files)


def run_target(runner: ForkRunner, snapshot: Path, target: dict, args, log, emit) -> None:
    """Clean run, then every mutant of one target; ``emit(result)`` after each mutant."""
    originals = {name: (snapshot / name).read_text() for name in _files(target)}
    mutants = [
        m
        for name, text in originals.items()
        for m in make_mutants(name, text, list(target["functions"]))
    ]
    population = len(mutants)
    if args.sample:
        mutants = sample_mutants(mutants, args.sample, args.sample_seed, target["name"])
    if args.rerun_ids is not None:  # only the survivors of an earlier run
        mutants = [m for m in mutants if m.id in args.rerun_ids]
    if args.max_mutants:
        mutants = mutants[: args.max_mutants]
    if not mutants:
        return
    stages = [stage.split() if isinstance(stage, str) else stage for stage in target["tests"]]
    clean = 0.0
    for stage in stages:
        outcome, seconds = runner.run(stage, timeout=1800)
        if outcome != "pass":
            raise RuntimeError(f"{target['name']}: the clean tests do not pass ({stage})")
        clean += seconds
    timeout = args.timeout_factor * clean + 10.0
    log(f"{target['name']}: {len(mutants)} of {population} mutants, clean run {clean:.1f} s")
    for i, mutant in enumerate(mutants, 1):
        path, original = snapshot / mutant.file, originals[mutant.file]
        path.write_text(original[: mutant.start] + mutant.replacement + original[mutant.end :])
        status, total = "survived", 0.0
        try:
            for stage in stages:
                outcome, seconds = runner.run(stage, timeout=timeout)
                total += seconds
                if outcome != "pass":
                    status = {"fail": "killed", "timeout": "timeout", "error": "killed"}[outcome]
                    break
        finally:
            path.write_text(original)
        row = {**asdict(mutant), "target": target["name"], "status": status}
        row["population"] = population  # the target's mutant count (a sample runs fewer)
        emit({**row, "seconds": round(total, 2)})
        mark = "." if status != "survived" else "S"
        log(f"  [{i}/{len(mutants)}] {mark} {total:5.1f}s {mutant.function}: {mutant.after}")


def _rate(killed: int, survived: int) -> str:
    """``killed / (killed + survived)`` as a percentage (``-`` when there are none)."""
    total = killed + survived
    return f"{killed / total:.1%}" if total else "-"


def _interval(killed: int, survived: int) -> str:
    """The 95% Wilson interval of the kill rate, ``[lo, hi]`` in percent."""
    lo, hi = wilson_interval(killed, killed + survived)
    return f"[{lo:.1%}, {hi:.1%}]"


def summarise(results: list[dict], equivalent: dict[str, str], targets: list[str]) -> str:
    """The markdown summary: counts and kill rate per target, and every survivor.

    A target whose rows are fewer than its mutants (``population``: a ``--sample`` or
    ``--max-mutants`` run) shows ``run of total`` and the 95% Wilson interval of its kill
    rate; the **all** row then also gives the estimate over all the targets' mutants (each
    target's counts scaled by total / run).
    """
    lines = [
        "# Mutation run",
        "",
        "| target | mutants run | of | killed | survived | equivalent | kill rate | 95% interval |",
        "|---|---|---|---|---|---|---|---|",
    ]
    survivors = []
    grand = [0, 0, 0, 0]
    scaled = [0.0, 0.0]  # killed and survived, each target's scaled to all its mutants
    partial = False
    for name in targets:
        rows = [r for r in results if r["target"] == name]
        equiv = [r for r in rows if r["status"] == "survived" and r["id"] in equivalent]
        survived = [r for r in rows if r["status"] == "survived" and r["id"] not in equivalent]
        killed = [r for r in rows if r["status"] in ("killed", "timeout")]
        counts = (len(rows), len(killed), len(survived), len(equiv))
        grand = [a + b for a, b in zip(grand, counts, strict=True)]
        population = max((r.get("population", 0) for r in rows), default=0) or len(rows)
        complete = population <= len(rows)
        partial |= not complete
        scale = population / max(len(rows), 1)
        scaled = [scaled[0] + scale * len(killed), scaled[1] + scale * len(survived)]
        interval = "complete" if complete else _interval(len(killed), len(survived))
        lines.append(
            f"| {name} | {counts[0]} | {population} | {counts[1]} | {counts[2]} | {counts[3]} "
            f"| {_rate(len(killed), len(survived))} | {interval} |"
        )
        survivors += survived
    interval = _interval(grand[1], grand[2]) if partial else "complete"
    lines.append(
        f"| **all** | {grand[0]} | | {grand[1]} | {grand[2]} | {grand[3]} "
        f"| **{_rate(grand[1], grand[2])}** | {interval} |"
    )
    lines += ["", "Kill rate = killed / (killed + survived), equivalent mutants left out."]
    if partial:
        estimate = scaled[0] / max(scaled[0] + scaled[1], 1e-12)
        lines += [
            "Targets with fewer mutants run than they have were sampled: their kill rate",
            "estimates the target's, with its 95% Wilson interval. Over all the mutants of",
            f"these targets (each target's counts scaled by total / run) the estimate is "
            f"**{estimate:.1%}**.",
        ]
    lines.append("")
    if survivors:
        lines += ["## Survivors", ""]
        lines += [f"- `{r['id']}` (line {r['line']}): `{r['after']}`" for r in survivors]
    equiv_rows = [r for r in results if r["status"] == "survived" and r["id"] in equivalent]
    if equiv_rows:
        lines += ["", "## Equivalent (not counted)", ""]
        lines += [f"- `{r['id']}`: {equivalent[r['id']]}" for r in equiv_rows]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("targets", nargs="*", help="target names of the config (default: all)")
    parser.add_argument("--config", type=Path, default=HERE / "targets.toml")
    parser.add_argument("--equivalent", type=Path, default=HERE / "equivalent.toml")
    parser.add_argument("--out", type=Path, default=ROOT / "outputs" / "mutation")
    parser.add_argument("--worktree", action="store_true", help="mutate the working tree copy")
    parser.add_argument("--rev", default="HEAD", help="the commit to mutate (default HEAD)")
    parser.add_argument(
        "--take",
        action="append",
        default=[],
        metavar="REV:PATH",
        help="a file of another commit put over the snapshot (e.g. HEAD:tests/test_x.py)",
    )
    parser.add_argument(
        "--max-mutants", type=int, default=0, help="the first N per target (0: all; a smoke run)"
    )
    parser.add_argument(
        "--sample", type=int, default=0, help="a seeded random sample of N per target (0: all)"
    )
    parser.add_argument("--sample-seed", type=int, default=0, help="the seed of --sample")
    parser.add_argument("--timeout-factor", type=float, default=3.0)
    parser.add_argument("--list", action="store_true", help="list targets and mutant counts")
    parser.add_argument(
        "--rerun", type=Path, default=None, help="a results.jsonl: rerun only its survivors"
    )
    parser.add_argument(
        "--summarise",
        type=Path,
        nargs="+",
        default=None,
        help="only write summary.md from these results.jsonl (later files override earlier)",
    )
    args = parser.parse_args(argv)
    if args.sample < 0:
        parser.error(f"--sample must be >= 0 (0: all mutants), got {args.sample}")

    config = tomllib.loads(args.config.read_text())
    targets = {t["name"]: t for t in config["target"]}
    chosen = args.targets or list(targets)
    unknown = [t for t in chosen if t not in targets]
    if unknown:
        parser.error(f"unknown target(s) {unknown}; known: {sorted(targets)}")
    if args.list:
        for name in chosen:
            target = targets[name]
            count = 0
            for file in _files(target):
                source = _source(file, args.worktree, args.rev)
                count += len(make_mutants(file, source, list(target["functions"])))
            print(f"{name:22} {count:4d} mutants  {', '.join(_files(target))}")
        return 0
    pytest_args = list(config.get("pytest_args", ["-x", "-q", "-p", "no:cacheprovider"]))
    equivalent = load_equivalent(args.equivalent)
    if args.summarise:  # merge runs: a rerun's verdict replaces the first one
        merged: dict[str, dict] = {}
        for path in args.summarise:
            for line in path.read_text().splitlines():
                row = json.loads(line)
                merged[row["id"]] = row
        rows = list(merged.values())
        names = [n for n in chosen if any(r["target"] == n for r in rows)]
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "summary.md").write_text(summarise(rows, equivalent, names))
        print((args.out / "summary.md").read_text())
        return 0
    args.rerun_ids = None
    if args.rerun is not None:  # read before the output (maybe the same file) is rewritten
        previous = [json.loads(line) for line in args.rerun.read_text().splitlines()]
        survived = {r["id"] for r in previous if r["status"] == "survived"}
        args.rerun_ids = survived - set(equivalent)  # known equivalents stay survivors
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="laa_mutation_") as tmp:
        snapshot = Path(tmp)
        snapshot_tree(snapshot, args.worktree, args.rev)
        for spec in args.take:
            take_file(snapshot, spec)
        runner = ForkRunner(snapshot, pytest_args)
        results: list[dict] = []
        start = time.perf_counter()
        with (args.out / "results.jsonl").open("w") as out:

            def emit(row: dict) -> None:
                out.write(json.dumps(row) + "\n")
                out.flush()
                results.append(row)

            for name in chosen:
                run_target(runner, snapshot, targets[name], args, print, emit)
        summary = summarise(results, equivalent, chosen)
        summary += f"\nMutated: {_describe(args)}.\n"
        if args.sample:
            summary += (
                f"\nSampled: {args.sample} mutants per target, --sample-seed {args.sample_seed}.\n"
            )
        summary += f"\nWall time {time.perf_counter() - start:.0f} s.\n"
        (args.out / "summary.md").write_text(summary)
        print(summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
