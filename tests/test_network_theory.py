"""The mean age of every discipline: closed forms against the exact Markov chain (their
limits at q = 1 and p = 1 by hand) and against the simulation, within K = 4.5 standard
errors of the simulated mean."""

from __future__ import annotations

import pytest
import torch

from laa_rl.network import (
    FCFS,
    Blocking,
    LCFSPreemptive,
    Replace,
    average_age,
    chain_average_age,
)
from tests._aoi_chain import exact_mean_age

K_SIGMA = 4.5
LOADS = [(0.1, 0.3), (0.3, 0.5), (0.45, 0.5), (0.9, 0.2), (1.0, 0.35)]
CHAINS = {
    "lcfs_preemptive": {"buffer": 1, "drop": "oldest"},
    "blocking": {"buffer": 1, "drop": "arrival"},
    "replace": {"buffer": 2, "drop": "newest"},
}


@pytest.mark.parametrize("discipline", sorted(CHAINS))
@pytest.mark.parametrize(("p", "q"), LOADS)
def test_closed_forms_equal_the_chain(discipline, p, q):
    chain = chain_average_age(p, q, **CHAINS[discipline])
    assert average_age(p, q, discipline) == pytest.approx(chain, rel=1e-9)


def test_the_chain_of_a_long_fcfs_buffer_is_the_fcfs_closed_form():
    for p, q in [(0.1, 0.3), (0.3, 0.5)]:
        chain = chain_average_age(p, q, buffer=80)
        assert chain == pytest.approx(average_age(p, q), rel=1e-9)
        assert chain == pytest.approx(exact_mean_age(p, q), rel=1e-9)


@pytest.mark.parametrize(
    ("discipline", "q_is_one", "p_is_one"),
    [
        ("lcfs_preemptive", lambda p: 1 / p - 1, lambda q: (1 - q) / q),
        ("blocking", lambda p: 1 / p - 1, lambda q: 2 * (1 - q) / q),
        ("replace", lambda p: 1 / p - 1, lambda q: 2 / q - 1),
    ],
)
def test_limits(discipline, q_is_one, p_is_one):
    for x in (0.05, 0.3, 0.8):
        assert average_age(x, 1.0, discipline) == pytest.approx(q_is_one(x), rel=1e-12)
        assert average_age(1.0, x, discipline) == pytest.approx(p_is_one(x), rel=1e-12)


def _simulated_age(model, p, q, num_envs=384, slots=2000, burn_in=200):
    """Per-env time-average ages ``[num_envs]`` (independent samples of the long-run mean)."""
    network = model.build(num_envs, (), rates={"p": p, "q": q}, seed=7)
    held = torch.zeros(num_envs, dtype=torch.int64)
    total = torch.zeros(num_envs, dtype=torch.float64)
    for slot in range(1, slots + 1):
        delivery = network.step(torch.zeros(num_envs))
        held = torch.where(delivery.delivered & (delivery.stamp > held), delivery.stamp, held)
        if slot > burn_in:
            total += slot - held
    return total / (slots - burn_in)


@pytest.mark.parametrize(
    ("model", "discipline"),
    [(LCFSPreemptive(), "lcfs_preemptive"), (Blocking(), "blocking"), (Replace(), "replace")],
)
@pytest.mark.parametrize(("p", "q"), [(0.1, 0.3), (0.3, 0.5), (0.9, 0.2)])
def test_simulation_agrees_with_the_closed_form(model, discipline, p, q):
    ages = _simulated_age(model, p, q)
    error = K_SIGMA * float(ages.std()) / len(ages) ** 0.5
    assert float(ages.mean()) == pytest.approx(average_age(p, q, discipline), abs=error)


@pytest.mark.parametrize(
    ("model", "chain"),
    [
        (FCFS(buffer=3, loss=0.2), {"buffer": 3, "loss": 0.2}),
        (FCFS(buffer=2, drop="oldest"), {"buffer": 2, "drop": "oldest"}),
        (
            Blocking(
                gilbert_elliott={
                    "good_to_bad": 0.1,
                    "bad_to_good": 0.3,
                    "loss_good": 0.05,
                    "loss_bad": 0.7,
                }
            ),
            {
                "buffer": 1,
                "gilbert_elliott": {
                    "good_to_bad": 0.1,
                    "bad_to_good": 0.3,
                    "loss_good": 0.05,
                    "loss_bad": 0.7,
                },
            },
        ),
    ],
)
def test_simulation_agrees_with_the_chain(model, chain):
    ages = _simulated_age(model, 0.3, 0.5)
    error = K_SIGMA * float(ages.std()) / len(ages) ** 0.5
    assert float(ages.mean()) == pytest.approx(chain_average_age(0.3, 0.5, **chain), abs=error)


def test_bad_discipline_and_rates_are_refused():
    with pytest.raises(ValueError, match="discipline='lifo'"):
        average_age(0.1, 0.3, "lifo")
    with pytest.raises(ValueError, match="p must"):
        average_age(True, 0.3, "blocking")
    with pytest.raises(ValueError, match="unstable"):
        average_age(0.5, 0.3)
    with pytest.raises(ValueError, match="loss"):
        chain_average_age(0.1, 0.3, buffer=1, loss=1.5)
