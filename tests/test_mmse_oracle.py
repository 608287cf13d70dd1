"""scripts/mmse_oracle.py: the Monte Carlo conditional mean against the closed form of a
linear system (the Kalman prediction from an exact packet), and its packet runs."""

import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import mmse_oracle as oracle  # noqa: E402

DT = 0.1
F = torch.tensor([[1.0, DT], [-0.3, 0.9]], dtype=torch.float64)
B = torch.tensor([[0.0], [DT]], dtype=torch.float64)
LOW, HIGH = -1.0, 3.0  # a box off zero: the control's mean enters the prediction


def linear(x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    assert dt == DT
    return x @ F.T + u @ B.T


def prediction(x0: torch.Tensor, age: int) -> tuple[torch.Tensor, torch.Tensor]:
    """E and Cov of x(s + age) given x(s) = x0 under i.i.d. U[LOW, HIGH] controls."""
    mean_u, var_u = (LOW + HIGH) / 2, (HIGH - LOW) ** 2 / 12
    mean, cov = x0.clone(), torch.zeros(2, 2, dtype=torch.float64)
    for _ in range(age):
        mean = F @ mean + B[:, 0] * mean_u
        cov = F @ cov @ F.T + var_u * B @ B.T
    return mean, cov


def sequence() -> tuple[TensorDict, list[list[int]]]:
    """Two episodes of 9 slots; per slot the packet's stamp (the age is t - stamp).
    Episode 0 gets a fresh packet at t = 3 (stamped 2) and a stale one kept out (t = 7
    holds stamp 5, delivered late); episode 1 holds its reset packet throughout."""
    stamps = [[0, 0, 0, 2, 2, 2, 2, 5, 5], [0] * 9]
    states = torch.randn(2, 9, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    measurement = torch.zeros(2, 9, 3, dtype=torch.float64)
    for n, row in enumerate(stamps):
        for t, s in enumerate(row):
            measurement[n, t, :2] = states[n, s]  # y~(t) = y(s) = [x(s), u(s - 1)]
    age = torch.tensor([[[t - s, t - s] for t, s in enumerate(row)] for row in stamps])
    is_init = torch.zeros(2, 9, 1, dtype=torch.bool)
    is_init[:, 0] = True
    td = TensorDict(
        {"received_measurement": measurement, "age": age.double(), "is_init": is_init}, [2, 9]
    )
    return td, stamps


def test_packet_segments_are_the_runs_of_one_stamp():
    td, _ = sequence()
    age = td["age"][..., 0].long()
    first, ages, lengths = oracle.packet_segments(age, td["is_init"][..., 0])
    assert first.tolist() == [0, 3, 7, 9]
    assert ages.tolist() == [0, 1, 2, 0]
    assert lengths.tolist() == [3, 4, 2, 9]


def test_the_oracle_is_the_closed_form_prediction_within_its_standard_error():
    samples = 4000
    est = oracle.MMSEOracle(
        linear, DT, LOW, HIGH, target_dim=2, measurement_dim=3, num_samples=samples, seed=3
    )
    td, stamps = sequence()
    out = est.filter_sequence(td.clone())["estimate"]
    var_sums = torch.zeros(2, 2, dtype=torch.float64)
    for n, row in enumerate(stamps):
        for t, s in enumerate(row):
            mean, cov = prediction(td["received_measurement"][n, t, :2], t - s)
            var_sums[n] += cov.diagonal() / samples
            se = (cov.diagonal() / samples).sqrt()
            assert torch.all((out[n, t] - mean).abs() <= 4.5 * se + 1e-12), (n, t)
    # the Monte Carlo variance it reports: Var / M per slot, summed (a sample variance of
    # M = 4000 draws is within 10% of the truth)
    assert torch.allclose(est.mc_variance_sums, var_sums, rtol=0.1)
    assert est.mc_variance_sums[1, 0] > 0 and torch.equal(
        out[:, 0], td["received_measurement"][:, 0, :2]
    )


def test_the_oracle_refuses_a_bad_box_and_a_single_sample():
    with pytest.raises(ValueError, match="num_samples=1 must be >= 2"):
        oracle.MMSEOracle(linear, DT, LOW, HIGH, target_dim=2, num_samples=1)
    with pytest.raises(ValueError, match=r"control box \[1.0, 0.0\] is not a box"):
        oracle.MMSEOracle(linear, DT, 1.0, 0.0, target_dim=2)
