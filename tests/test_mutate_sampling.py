"""tools/mutation/mutate.py's --sample: a seeded, stratified sample and its interval."""

import importlib.util
import math
import sys
from collections import Counter
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load_mutate():
    spec = importlib.util.spec_from_file_location("mutate", ROOT / "tools/mutation/mutate.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["mutate"] = module  # dataclasses look the module up by name
    spec.loader.exec_module(module)
    return module


mutate = _load_mutate()

# three functions with 40, 9 and 2 constants: 51 number mutants (one per constant)
SOURCE = "\n".join(
    [
        "def big(x):",
        "    return x + " + " + ".join(str(k) for k in range(40)),
        "def mid(x):",
        "    return x * " + " * ".join(str(k) for k in range(40, 49)),
        "def small(x):",
        "    return x - 49 - 50",
        "",
    ]
)


@pytest.fixture(scope="module")
def numbers():
    mutants = mutate.make_mutants("f.py", SOURCE, ["*"])
    return [m for m in mutants if m.operator == "number"]


def test_sample_is_deterministic_sized_and_distinct(numbers):
    assert len(numbers) == 51
    first = mutate.sample_mutants(numbers, 10, seed=0, name="t")
    again = mutate.sample_mutants(numbers, 10, seed=0, name="t")
    assert [m.id for m in first] == [m.id for m in again]
    assert len({m.id for m in first}) == 10  # no mutant twice
    other = mutate.sample_mutants(numbers, 10, seed=1, name="t")
    assert [m.id for m in other] != [m.id for m in first]
    # kept in the file's order
    order = [numbers.index(m) for m in first]
    assert order == sorted(order)


def test_sample_is_stratified_over_functions(numbers):
    # each function gets n x its share, rounded up or down: 40/51, 9/51, 2/51 of 17
    shares = {"big": 17 * 40 / 51, "mid": 17 * 9 / 51, "small": 17 * 2 / 51}
    for seed in range(20):
        counts = Counter(m.function for m in mutate.sample_mutants(numbers, 17, seed, "t"))
        for function, share in shares.items():
            assert math.floor(share) <= counts[function] <= math.ceil(share), (seed, counts)


def test_sample_gives_every_mutant_the_same_chance(numbers):
    # inclusion frequency over 600 seeds: n / total = 10 / 51 each, binomial SD ~0.016
    taken = Counter(
        m.id for seed in range(600) for m in mutate.sample_mutants(numbers, 10, seed, "t")
    )
    for mutant in numbers:
        assert abs(taken[mutant.id] / 600 - 10 / 51) < 5 * math.sqrt(10 / 51 * 41 / 51 / 600)


def test_sample_larger_than_the_target_takes_all(numbers):
    assert mutate.sample_mutants(numbers, 51, 0, "t") == numbers
    assert mutate.sample_mutants(numbers, 80, 0, "t") == numbers
    with pytest.raises(ValueError, match="sample size must be >= 1, got 0"):
        mutate.sample_mutants(numbers, 0, 0, "t")


def test_wilson_interval_hand_values():
    # 9 of 10: the textbook Wilson 95% interval [0.5958, 0.9821]
    lo, hi = mutate.wilson_interval(9, 10)
    assert lo == pytest.approx(0.5958, abs=1e-4) and hi == pytest.approx(0.9821, abs=1e-4)
    # all killed: the upper end is 1, the lower one n / (n + z^2)
    lo, hi = mutate.wilson_interval(40, 40)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(40 / (40 + 1.96**2))
    assert mutate.wilson_interval(0, 0) == (0.0, 1.0)


def test_summary_of_a_sample_names_it_and_its_interval():
    rows = [
        {"id": f"m{k}", "target": "t", "status": "killed", "population": 100, "line": 1}
        for k in range(9)
    ]
    rows.append({"id": "m9", "target": "t", "status": "survived", "population": 100, "line": 1})
    rows[-1]["after"] = "x"
    text = mutate.summarise(rows, {}, ["t"])
    assert "| t | 10 | 100 | 9 | 1 | 0 | 90.0% | [59.6%, 98.2%] |" in text
    assert "estimate is **90.0%**" in text
