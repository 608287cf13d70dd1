"""The LAA's input scaling phi and output map psi against hand-computed numbers, and the
forward pass against an independent reference built from torch's own LSTMCell / Linear.

The hand cases pin every entry of phi(I(t)) for the default ``relative`` form (increment of
the previous estimate, wrapped and scaled measurement with the invariant components zeroed,
scaled / log1p / raw age) and for the paper's ``raw`` form, so an input that is dropped or
zeroed (the age above all) fails here whatever the rest of the suite does.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from laa_rl import keys
from laa_rl.estimators.laa import LAA

# A linear-vehicle slot, numbers chosen so every entry of phi is exact in float32.
PREV = [12.0, -21.0, 1.0, -1.5]  # y^(t-1): p_x, p_y, v_x, v_y
Y_TILDE = [10.0, -20.0, 1.5, -2.0, 3.0, -1.5]  # y~(t): state, then control u(t-1)
AGE = [20.0, 50.0]  # Delta(t): state group, control group (slots)
DELTA_SCALE = [2.0, 2.0, 0.5, 0.5]
FEATURE_SCALE = [100.0, 100.0, 5.0, 5.0, 3.0, 3.0]
# (prev - y~[:4]) / delta_scale = [2/2, -1/2, -0.5/0.5, 0.5/0.5]
REL_PREV = [1.0, -0.5, -1.0, 1.0]
# y~ / feature_scale, positions (invariant) zeroed: [0, 0, 1.5/5, -2/5, 3/3, -1.5/3]
ABSOLUTE = [0.0, 0.0, 0.3, -0.4, 1.0, -0.5]


def vehicle_laa(**kwargs) -> LAA:
    args = {
        "feature_scale": FEATURE_SCALE,
        "delta_scale": DELTA_SCALE,
        "invariant_components": [0, 1],
        **kwargs,
    }
    return LAA(6, 4, **args)


def features(laa: LAA, prev, y_tilde, age) -> torch.Tensor:
    age = None if age is None else torch.tensor([age])
    return laa.features(torch.tensor([prev]), torch.tensor([y_tilde]), age)[0]


@pytest.mark.parametrize(
    ("age_transform", "age_part"),
    [
        ("scale", [20.0 / 100.0, 50.0 / 100.0]),  # Delta / age_scale (100 slots)
        ("log1p", [math.log(21.0), math.log(51.0)]),  # sign(Delta) log(1 + |Delta|)
        ("none", [20.0, 50.0]),  # the age as it is
    ],
)
def test_relative_features_by_hand(age_transform, age_part):
    laa = vehicle_laa(age_transform=age_transform)
    expected = torch.tensor(REL_PREV + ABSOLUTE + age_part)
    torch.testing.assert_close(features(laa, PREV, Y_TILDE, AGE), expected)


def test_relative_features_without_invariant_components_keep_the_positions():
    laa = vehicle_laa(invariant_components=[])
    expected = torch.tensor(REL_PREV + [0.1, -0.2] + ABSOLUTE[2:] + [0.2, 0.5])
    torch.testing.assert_close(features(laa, PREV, Y_TILDE, AGE), expected)


def test_log1p_age_keeps_the_sign_of_a_negative_noisy_age():
    laa = vehicle_laa(age_transform="log1p")
    phi = features(laa, PREV, Y_TILDE, [-0.5, 3.0])
    torch.testing.assert_close(phi[-2:], torch.tensor([-math.log(1.5), math.log(4.0)]))


def test_no_age_ablation_drops_the_age_entries():
    laa = vehicle_laa(use_age=False)
    torch.testing.assert_close(
        features(laa, PREV, Y_TILDE, None), torch.tensor(REL_PREV + ABSOLUTE)
    )


def test_raw_features_are_the_paper_input_as_it_is():
    laa = vehicle_laa(parameterisation="raw")  # scales and invariants unused by raw
    expected = torch.tensor(PREV + Y_TILDE + AGE)
    torch.testing.assert_close(features(laa, PREV, Y_TILDE, AGE), expected)


def test_cartpole_features_wrap_the_angle_of_y_tilde_but_not_the_increment():
    # theta = 3 pi + 0.5 wraps to -pi + 0.5; the increment prev - y~ uses the unwrapped values
    laa = LAA(
        4,
        3,
        angle_components=[0],
        feature_scale=[2.0, 4.0, 8.0, 10.0],
        delta_scale=[0.25, 0.5, 1.0],
    )
    theta = 3 * math.pi + 0.5
    y_tilde = [theta, 1.0, -2.0, 5.0]
    prev = [theta + 0.125, 1.25, -1.0]
    expected = [0.125 / 0.25, 0.25 / 0.5, 1.0 / 1.0]
    expected += [(-math.pi + 0.5) / 2.0, 1.0 / 4.0, -2.0 / 8.0, 5.0 / 10.0]
    expected += [7.0 / 100.0, 0.0]
    phi = features(laa, prev, y_tilde, [7.0, 0.0])
    torch.testing.assert_close(phi, torch.tensor(expected), atol=2e-6, rtol=0)


def test_relative_decode_is_an_increment_in_units_of_delta_scale():
    laa = vehicle_laa()
    out = torch.tensor([[1.0, -2.0, 0.5, 4.0]])
    # y~[:4] + delta_scale * out = [10 + 2, -20 - 4, 1.5 + 0.25, -2 + 2]
    expected = torch.tensor([[12.0, -24.0, 1.75, 0.0]])
    torch.testing.assert_close(laa.decode(out, torch.tensor([Y_TILDE])), expected)
    raw = vehicle_laa(parameterisation="raw")
    torch.testing.assert_close(raw.decode(out, torch.tensor([Y_TILDE])), out)


# --------------------------------------------------------------------------- forward
def _randomise(laa: LAA, seed: int) -> LAA:
    """Weights of order one, so that every input moves the output visibly."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for param in laa.parameters():
            param.copy_(torch.randn(param.shape, generator=gen) * 0.5)
    return laa


def _slot(batch: int, seed: int, hidden: int = 64) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    y_tilde = torch.randn(batch, 6, generator=gen) * torch.tensor(FEATURE_SCALE)
    return TensorDict(
        {
            keys.RECEIVED_MEASUREMENT: y_tilde,
            keys.AGE: torch.randint(0, 300, (batch, 2), generator=gen).float(),
            keys.IS_INIT: torch.zeros(batch, 1, dtype=torch.bool),
            "estimate_prev": y_tilde[:, :4] + torch.randn(batch, 4, generator=gen),
            "estimate_h": torch.randn(batch, 1, hidden, generator=gen) * 0.5,
            "estimate_c": torch.randn(batch, 1, hidden, generator=gen) * 0.5,
        },
        [batch],
    )


def _phi_reference(td: TensorDict, parameterisation: str, age_scale: float = 100.0):
    """phi written out from the module doc, on the tensors of a slot."""
    y_tilde, prev, age = td[keys.RECEIVED_MEASUREMENT], td["estimate_prev"], td[keys.AGE]
    if parameterisation == "raw":
        return torch.cat([prev, y_tilde, age], -1)
    rel = (prev - y_tilde[:, :4]) / torch.tensor(DELTA_SCALE)
    absolute = y_tilde / torch.tensor(FEATURE_SCALE) * torch.tensor([0.0, 0, 1, 1, 1, 1])
    return torch.cat([rel, absolute, age / age_scale], -1)


def _reference_forward(laa: LAA, td: TensorDict, phi: torch.Tensor):
    """LSTMCell -> FC1 + ReLU -> FC2 -> psi with torch's own modules (not ``LAA.step``)."""
    cell = torch.nn.LSTMCell(phi.shape[-1], 64)
    cell.load_state_dict(laa.lstm.state_dict())
    h, c = cell(phi, (td["estimate_h"][:, 0], td["estimate_c"][:, 0]))
    out = laa.fc2(torch.relu(laa.fc1(h)))
    if laa.parameterisation == "relative":
        out = td[keys.RECEIVED_MEASUREMENT][:, :4] + torch.tensor(DELTA_SCALE) * out
    return out, h, c


@pytest.mark.parametrize("parameterisation", ["relative", "raw"])
def test_forward_equals_the_reference_and_reads_the_age(parameterisation):
    laa = _randomise(vehicle_laa(parameterisation=parameterisation), seed=1)
    td = _slot(16, seed=2)
    with torch.no_grad():
        out = laa(td.clone())
        phi = _phi_reference(td, parameterisation)
        expected, h, c = _reference_forward(laa, td, phi)
        no_age = phi.clone()
        no_age[:, -2:] = 0.0
        blind, _, _ = _reference_forward(laa, td, no_age)
    tol = {"rtol": 1e-5, "atol": 1e-4}
    torch.testing.assert_close(out["estimate"], expected, **tol)
    torch.testing.assert_close(out["next", "estimate_prev"], expected, **tol)
    torch.testing.assert_close(out["next", "estimate_h"][:, 0], h, **tol)
    torch.testing.assert_close(out["next", "estimate_c"][:, 0], c, **tol)
    # the reference is sensitive to the age: an LAA blind to it would fail the check above
    assert float((blind - expected).abs().max()) > 1e3 * tol["atol"]


def test_invariant_components_make_the_estimate_translation_equivariant():
    """Shifting the positions of y~ and y^(t-1) by s shifts y^ by s exactly; velocities stay."""
    laa = _randomise(vehicle_laa(), seed=3)
    td = _slot(8, seed=4)
    shift = torch.tensor([[250.0, -125.0]])
    moved = td.clone()
    moved[keys.RECEIVED_MEASUREMENT][:, :2] += shift
    moved["estimate_prev"][:, :2] += shift
    with torch.no_grad():
        a, b = laa(td.clone())["estimate"], laa(moved)["estimate"]
        torch.testing.assert_close(b[:, :2] - a[:, :2], shift.expand(8, 2), atol=1e-3, rtol=0)
        torch.testing.assert_close(b[:, 2:], a[:, 2:], atol=1e-4, rtol=0)
        # without invariant components the absolute position reaches the net
        free = _randomise(vehicle_laa(invariant_components=[]), seed=3)
        a, b = free(td.clone())["estimate"], free(moved)["estimate"]
    assert float((b[:, 2:] - a[:, 2:]).abs().max()) > 1e-2


def test_fit_scaling_wraps_angles_before_the_rms():
    """Cartpole-like data: feature_scale is the RMS of the wrapped y~ (theta in [-pi, pi)),
    delta_scale the sample std (n - 1) of y - y~ over the target components."""
    laa = LAA(4, 3, angle_components=[0])
    y_tilde = torch.tensor(
        [[3 * math.pi + 0.5, 1.0, 3.0, 2.0], [-0.5 - 2 * math.pi, -1.0, 1.0, 0.0]]
    )
    truth = y_tilde + torch.tensor([[0.5, 1.0, -1.0, 0.0], [-0.5, 3.0, 1.0, 0.0]])
    data = TensorDict({keys.RECEIVED_MEASUREMENT: y_tilde, keys.MEASUREMENT: truth}, [2])
    laa.fit_scaling(data)
    # wrapped theta: -pi + 0.5 and -0.5
    theta_rms = math.sqrt(((math.pi - 0.5) ** 2 + 0.25) / 2)
    expected_feature = torch.tensor([theta_rms, 1.0, math.sqrt(5.0), math.sqrt(2.0)])
    torch.testing.assert_close(laa.feature_scale, expected_feature, atol=1e-5, rtol=0)
    # std with n - 1 of [0.5, -0.5], [1, 3], [-1, 1]: |a - b| / sqrt(2)
    expected_delta = torch.tensor([1.0, 2.0, 2.0]) / math.sqrt(2.0)
    torch.testing.assert_close(laa.delta_scale, expected_delta)
