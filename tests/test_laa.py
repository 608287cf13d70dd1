"""LAA: sizes, parameter counts, recurrence, resets, scaling (independent references)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from laa_rl import keys
from laa_rl.estimators.laa import (
    AGE_GRID_SIZE,
    AGE_GRID_STEP,
    LAA,
    fit_hold_error,
    laa_parameter_count,
    wrap_angle,
)
from laa_rl.online.models import estimator_from_checkpoint

ROOT = Path(__file__).resolve().parents[1]
VARYING_VEHICLE = (
    ROOT / "outputs" / "reference" / "runs" / "fig67_varying" / "linear_vehicle_default"
) / "checkpoint.pt"

# (measurement_dim, target_dim, use_age) -> hand-computed parameter count:
# LSTM 4 (n_in 64 + 64 64 + 2 64), FC1 64 64 + 64, FC2 64 n_out + n_out
PINNED = {
    (6, 4, True): 4 * (12 * 64 + 64 * 64 + 2 * 64) + (64 * 64 + 64) + (64 * 4 + 4),  # 24388
    (6, 4, False): 4 * (10 * 64 + 64 * 64 + 2 * 64) + (64 * 64 + 64) + (64 * 4 + 4),  # 23876
    (4, 3, True): 4 * (9 * 64 + 64 * 64 + 2 * 64) + (64 * 64 + 64) + (64 * 3 + 3),  # 23555
    (4, 3, False): 4 * (7 * 64 + 64 * 64 + 2 * 64) + (64 * 64 + 64) + (64 * 3 + 3),  # 23043
}


def _td(batch, m=6, d=4, is_init=False, seed=0, hidden=64, state=True):
    g = torch.Generator().manual_seed(seed)
    data = {
        keys.RECEIVED_MEASUREMENT: torch.randn(*batch, m, generator=g) * 10,
        keys.AGE: torch.randint(0, 50, (*batch, 2), generator=g).float(),
        keys.NOISY_AGE: torch.rand(*batch, 2, generator=g) * 50,
        keys.IS_INIT: torch.full((*batch, 1), is_init),
    }
    if state:
        data["estimate_prev"] = torch.randn(*batch, d, generator=g)
        data["estimate_h"] = torch.randn(*batch, 1, hidden, generator=g) * 0.5
        data["estimate_c"] = torch.randn(*batch, 1, hidden, generator=g) * 0.5
    return TensorDict(data, batch_size=batch)


@pytest.mark.parametrize(("m", "d", "use_age"), list(PINNED))
def test_input_size_and_parameter_count_pinned(m, d, use_age):
    laa = LAA(m, d, use_age=use_age)
    assert (
        laa.input_size == {(6, True): 12, (6, False): 10, (4, True): 9, (4, False): 7}[(m, use_age)]
    )
    n_params = sum(p.numel() for p in laa.parameters())
    assert n_params == PINNED[(m, d, use_age)]
    assert laa_parameter_count(laa.input_size, d) == PINNED[(m, d, use_age)]


@pytest.mark.parametrize("batch", [(5,), (2, 3)])
def test_forward_is_per_env_and_writes_the_state_it_computed(batch):
    """Every batch entry is computed on its own (one env at a time gives the same numbers),
    the estimate is fed back as ``("next", prev)`` and the next ``(h, c)`` is the state that
    the following slot starts from (same numbers as :meth:`LAA.step` from that state)."""
    laa = LAA(6, 4)
    with torch.no_grad():
        laa.fc2.weight.normal_(0.0, 1.0)  # make the output depend visibly on the state
        out = laa(_td(batch))
        flat = _td(batch).reshape(-1)
        for i in range(flat.batch_size[0]):
            one = laa(flat[i : i + 1].clone())
            torch.testing.assert_close(one["estimate"][0], out["estimate"].reshape(-1, 4)[i])
            h_one = one["next", "estimate_h"][0]
            torch.testing.assert_close(h_one, out["next", "estimate_h"].reshape(-1, 1, 64)[i])
        assert out["next", "estimate_h"].shape == out["next", "estimate_c"].shape == (*batch, 1, 64)
        assert torch.equal(out["next", "estimate_prev"], out["estimate"])
        # the next slot, stepped from the written state, continues the recurrence
        nxt = _td(batch, seed=1)
        for k in laa.state_keys:
            nxt[k] = out["next", k]
        expected, _, _ = laa.step(
            out["estimate"],
            nxt[keys.RECEIVED_MEASUREMENT],
            nxt[keys.AGE],
            out["next", "estimate_h"][..., 0, :],
            out["next", "estimate_c"][..., 0, :],
        )
        torch.testing.assert_close(laa(nxt)["estimate"], expected)
        stale = laa.step(
            out["estimate"],
            nxt[keys.RECEIVED_MEASUREMENT],
            nxt[keys.AGE],
            torch.zeros(*batch, 64),
            torch.zeros(*batch, 64),
        )[0]
        assert float((stale - expected).abs().max()) > 1e-3  # the state really matters
    primer = laa.make_tensordict_primer()
    assert set(primer.primers.keys()) == {"estimate_prev", "estimate_h", "estimate_c"}
    assert primer.primers["estimate_h"].shape[-2:] == (1, 64)


def test_raw_form_matches_reference_lstm_with_feedback():
    """Raw LAA over 6 slots == torch.nn.LSTM + FC1/ReLU/FC2 fed its own previous output."""
    torch.manual_seed(0)
    laa = LAA(6, 4, parameterisation="raw")
    ref = torch.nn.LSTM(12, 64, batch_first=True)
    ref.weight_ih_l0.data.copy_(laa.lstm.weight_ih)
    ref.weight_hh_l0.data.copy_(laa.lstm.weight_hh)
    ref.bias_ih_l0.data.copy_(laa.lstm.bias_ih)
    ref.bias_hh_l0.data.copy_(laa.lstm.bias_hh)
    n, steps = 3, 6
    y_tilde = torch.randn(steps, n, 6)
    age = torch.rand(steps, n, 2) * 5
    td = TensorDict(batch_size=[n])
    prev_ref, hc = y_tilde[0, :, :4], None
    for t in range(steps):
        td = TensorDict(
            {
                keys.RECEIVED_MEASUREMENT: y_tilde[t],
                keys.AGE: age[t],
                keys.IS_INIT: torch.full((n, 1), t == 0),
                **({k: td["next", k] for k in laa.state_keys} if t else {}),
            },
            batch_size=[n],
        )
        with torch.no_grad():
            laa(td)
            x = torch.cat([prev_ref, y_tilde[t], age[t]], -1)[:, None]
            h_seq, hc = ref(x, hc)
            expected = laa.fc2(torch.relu(laa.fc1(h_seq[:, 0])))
        torch.testing.assert_close(td["estimate"], expected)
        prev_ref = expected


def test_is_init_restarts_from_initial_measurement():
    laa = LAA(6, 4)
    fresh = _td((4,), is_init=True, state=False)  # no state keys at all: allowed at is_init
    garbage = _td((4,), is_init=True, seed=1)
    garbage[keys.RECEIVED_MEASUREMENT] = fresh[keys.RECEIVED_MEASUREMENT]
    garbage[keys.AGE] = fresh[keys.AGE]
    prev, h, c = laa.effective_state(garbage)
    torch.testing.assert_close(prev, fresh[keys.RECEIVED_MEASUREMENT][:, :4])
    assert not h.any() and not c.any()
    torch.testing.assert_close(laa(fresh)["estimate"], laa(garbage)["estimate"])
    with pytest.raises(ValueError, match="missing outside is_init"):
        laa(_td((4,), is_init=False, state=False))


def test_carry_lstm_state_false_ignores_hidden_state():
    laa = LAA(6, 4, carry_lstm_state=False)
    a, b = _td((4,), seed=2), _td((4,), seed=2)
    b["estimate_h"] = torch.randn_like(b["estimate_h"]) * 3
    torch.testing.assert_close(laa(a)["estimate"], laa(b)["estimate"])
    carry = LAA(6, 4)
    carry.load_state_dict(laa.state_dict())
    assert not torch.allclose(carry(_td((4,), seed=2))["estimate"], carry(b)["estimate"])


def test_relative_form_untrained_is_close_to_hold_and_decodes_increments():
    laa = LAA(6, 4)
    td = laa(_td((64,)))
    hold = td[keys.RECEIVED_MEASUREMENT][:, :4]
    assert (td["estimate"] - hold).abs().max() < 0.5  # FC2 starts at 1e-2 of its init
    y_tilde = torch.randn(3, 6)
    torch.testing.assert_close(laa.decode(torch.zeros(3, 4), y_tilde), y_tilde[:, :4])


def test_angle_wrapping_makes_estimate_equivariant_to_full_turns():
    """Cartpole: adding 2 pi k to theta in y~ and y^(t-1) shifts y^ by exactly 2 pi k."""
    laa = LAA(
        4,
        3,
        angle_components=[0],
        feature_scale=[math.pi, 5.0, 10.0, 10.0],
        delta_scale=[0.1, 1.0, 1.0],
    )
    td = _td((8,), m=4, d=3, seed=3)
    shifted = td.clone()
    turns = torch.randint(-500, 500, (8, 1)).float() * 2 * math.pi
    shifted[keys.RECEIVED_MEASUREMENT][:, :1] += turns
    shifted["estimate_prev"][:, :1] += turns
    with torch.no_grad():
        a, b = laa(td)["estimate"], laa(shifted)["estimate"]
    torch.testing.assert_close(b[:, :1] - a[:, :1], turns, atol=2e-3, rtol=0)
    torch.testing.assert_close(b[:, 1:], a[:, 1:], atol=1e-4, rtol=0)
    x = torch.tensor([3 * math.pi + 0.5, -0.25])
    torch.testing.assert_close(wrap_angle(x), torch.tensor([-math.pi + 0.5, -0.25]))


def test_fit_scaling_matches_hand_computed_statistics():
    laa = LAA(6, 4, feature_scale=[1.0] * 6)  # feature scale given: left alone
    y_tilde = torch.tensor([[0.0, 0, 0, 0, 0, 0], [2, 4, 6, 8, 1, 1]])
    truth = y_tilde.clone()
    truth[:, :4] += torch.tensor([[1.0, 2, 3, 4], [3, 2, 1, 0]])
    data = TensorDict({keys.RECEIVED_MEASUREMENT: y_tilde, keys.MEASUREMENT: truth}, [2])
    laa.fit_scaling(data)
    expected = torch.tensor([1.0, 2, 3, 4]).sub(torch.tensor([3.0, 2, 1, 0])).abs() / math.sqrt(2)
    torch.testing.assert_close(laa.delta_scale, expected.clamp_min(1e-3))
    torch.testing.assert_close(laa.feature_scale, torch.ones(6))
    assert laa.scaling_fitted
    auto = LAA(6, 4)
    auto.fit_scaling(data)
    torch.testing.assert_close(auto.feature_scale, y_tilde.pow(2).mean(0).sqrt().clamp_min(1e-3))


def test_clone_keeps_weights_and_renames_keys():
    laa = LAA(6, 4, delta_scale=[2.0, 2.0, 0.5, 0.5])
    other = laa.clone(out_key="estimate_laa", age_key=keys.NOISY_AGE)
    assert other.state_keys == ["estimate_laa_prev", "estimate_laa_h", "estimate_laa_c"]
    assert keys.NOISY_AGE in other.in_keys
    td = _td((5,))
    for k in laa.state_keys:
        td[k.replace("estimate", "estimate_laa")] = td[k]
    td[keys.AGE] = td[keys.NOISY_AGE]
    torch.testing.assert_close(laa(td)["estimate"], other(td)["estimate_laa"])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"target_dim": 7}, "target_dim=7"),
        ({"parameterisation": "log"}, "parameterisation='log'"),
        ({"age_transform": "sqrt"}, "age_transform='sqrt'"),
        ({"delta_scale": [1.0, 2.0]}, "delta_scale must have 4"),
        ({"feature_scale": [1.0, 0, 1, 1, 1, 1]}, "must be > 0"),
        ({"angle_components": [9]}, "angle_components"),
    ],
)
def test_bad_arguments_raise_value_error(kwargs, match):
    args = {"measurement_dim": 6, "target_dim": 4, **kwargs}
    with pytest.raises(ValueError, match=match):
        LAA(**args)


def test_fit_hold_error_puts_ages_past_the_grid_on_its_last_point():
    # |delta| = 1 at grid point 2, e^3 at 1e8 slots (past the last point, 31 at ~5.4e6):
    # point 31 gets e^3, and the points between are log-linear: exp(3 (k - 2) / 29)
    n = 400
    ages = torch.tensor([math.expm1(2 * AGE_GRID_STEP)] * n + [1e8] * n)
    sign = torch.tensor([1.0, -1.0]).repeat(n)  # |delta| constant: the RMS is exact
    delta = (torch.cat([torch.ones(n), torch.full((n,), math.exp(3.0))]) * sign).unsqueeze(-1)
    fitted = fit_hold_error(delta, ages)[:, 0]
    last = AGE_GRID_SIZE - 1
    torch.testing.assert_close(fitted[last], torch.tensor(math.exp(3.0)))
    for k in (10, 20, last - 1):
        torch.testing.assert_close(fitted[k], torch.tensor(math.exp(3.0 * (k - 2) / (last - 2))))


def test_a_shipped_checkpoint_loads_its_unprefixed_weights_under_net():
    """The reference checkpoints name the weights as the LAA did before its network was a
    module of its own (``lstm.weight_ih``, ``hold_error``, ...): each lands, unchanged, at
    ``net.<name>``, also when the LAA is itself a submodule (a prefixed state dict)."""
    ckpt = torch.load(VARYING_VEHICLE, map_location="cpu", weights_only=False)
    old = ckpt["model"]
    assert "lstm.weight_ih" in old and "hold_error" in old  # the names before the split
    laa, _ = estimator_from_checkpoint(VARYING_VEHICLE)
    loaded = laa.state_dict()
    assert sorted(loaded) == sorted(f"net.{name}" for name in old)
    for name, value in old.items():
        assert torch.equal(loaded[f"net.{name}"], value), name
    assert laa.scaling_fitted and not torch.equal(laa.hold_error, torch.ones_like(laa.hold_error))
    fresh = LAA(**laa.init_kwargs)
    holder = torch.nn.ModuleDict({"laa": fresh})
    holder.load_state_dict({f"laa.{name}": value for name, value in old.items()})
    assert torch.equal(fresh.fc2.weight, old["fc2.weight"])


def test_a_state_dict_without_the_hold_error_curve_is_refused():
    """A state dict without the hold-error curve (no shipped checkpoint lacks it) is an
    error naming the entry, not a silently flat curve."""
    state = {k: v for k, v in LAA(6, 4).state_dict().items() if k != "net.hold_error"}
    with pytest.raises(RuntimeError, match="net.hold_error"):
        LAA(6, 4).load_state_dict(state)
