"""The whole-sequence path of the filters: the events it derives, equality with the
slot-by-slot modules on the real stack's inputs (noisy ages, stale packets, restarts
mid-sequence), and the deferred evaluation that uses it. Both paths are also checked
against filterpy, stale policies included, in ``test_kalman.py`` and ``test_ukf.py``."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _driver import drive, drive_sequence, simulate_network
from tensordict import TensorDict

from laa_rl.baselines import make_baseline
from laa_rl.envs import make_env
from laa_rl.estimators import KalmanFilterEstimator, UKFEstimator
from laa_rl.estimators.packet_events import packet_events
from laa_rl.scoring import evaluate


def test_events_of_a_hand_written_case():
    # env 0, slot:  0  1  2  3  4  5  6  7  8
    received = [[0, 1, 1, 1, 0, 1, 1, 1, 1], [0, 0, 0, 0, 1, 0, 0, 0, 0]]
    age = [[0, 1, 1, 3, 9, 1, 0, 2, 0.4], [0, 1, 2, 3, 2, 3, 4, 5, 6]]
    is_init = [[1, 0, 0, 0, 0, 0, 1, 0, 0], [1, 0, 0, 0, 0, 0, 0, 0, 0]]
    # env 0: slot 1 (stamp 0) and 3 (stamp 0) are not newer than the anchor: ignored; slot 6
    # restarts (its packet is ignored); slot 7 (stamp 5 < 6) is stale; slot 8 (age 0.4
    # rounds to 0) is used. env 1: the packet of slot 4 (stamp 2).
    ev = packet_events(
        torch.tensor(received, dtype=torch.bool),
        torch.tensor(is_init, dtype=torch.bool),
        torch.tensor(age, dtype=torch.float64),
    )
    assert ev.env.tolist() == [0, 0, 0, 0, 0, 1, 1]
    assert ev.slot.tolist() == [0, 2, 5, 6, 8, 0, 4]
    assert ev.stamp.tolist() == [0, 1, 4, 6, 8, 0, 2]
    assert ev.is_init.tolist() == [True, False, False, True, False, True, False]
    assert ev.next_slot.tolist() == [2, 5, 6, 8, 9, 4, 9]
    assert ev.rank.tolist() == [0, 1, 2, 3, 4, 0, 1]
    assert ev.latest.tolist() == [[0, 0, 1, 1, 1, 2, 3, 3, 4], [5, 5, 5, 5, 6, 6, 6, 6, 6]]
    assert [ids.tolist() for ids in ev.by_rank()] == [[0, 5], [1, 6], [2], [3], [4]]


def _inputs(system: str, known_control: bool, n_env=6, n_slots=400, p=0.25, q=0.3):
    """Estimator inputs [T, N, ...] from the real stack, with a restart mid-sequence in half
    the envs (the filters see only their inputs, so an is_init anywhere is a restart)."""
    env = make_env(
        {"name": system},
        {"mode": "fixed", "p": p, "q": q},
        {"known_control": known_control},
        num_envs=n_env,
        seed=5,
        dtype=torch.float64,
    )
    torch.manual_seed(5)
    roll = env.rollout(n_slots)
    is_init = roll["is_init"][..., 0].T.numpy().copy()
    is_init[n_slots // 2, ::2] = True
    return {
        "meas": roll["received_measurement"].transpose(0, 1).numpy(),
        "age": roll["age"].transpose(0, 1).numpy(),
        "noisy_age": roll["noisy_age"].transpose(0, 1).numpy(),
        "received": roll["received"][..., 0].T.numpy(),
        "is_init": is_init,
    }


CASES = [
    (KalmanFilterEstimator, "linear_vehicle", "known"),
    (KalmanFilterEstimator, "linear_vehicle", "held"),
    (KalmanFilterEstimator, "linear_vehicle", "noise"),
    (UKFEstimator, "cartpole", "known"),
    (UKFEstimator, "cartpole", "held"),
]


@pytest.mark.parametrize("age_key", ["age", "noisy_age"])
@pytest.mark.parametrize(("cls", "system", "model"), CASES)
def test_sequence_equals_slot_by_slot(cls, system, model, age_key):
    data = _inputs(system, known_control=model == "known")
    args = (data["meas"], data[age_key], data["received"], data["is_init"])
    stepped = drive(cls(model), *args)
    whole = drive_sequence(cls(model), *args)
    scale = max(1.0, float(stepped.abs().max()))
    assert float((whole - stepped).abs().max()) < 1e-9 * scale


def test_sequence_needs_a_restart_at_slot_zero():
    rng = np.random.default_rng(0)
    received, stamp = simulate_network(rng, 2, 20, 0.3, 0.5)
    meas = rng.normal(size=(21, 2, 4))
    age = np.stack([np.arange(21)[:, None] - stamp] * 2, -1).astype(float)
    is_init = np.zeros_like(received)
    with pytest.raises(ValueError, match="is_init at slot 0"):
        drive_sequence(UKFEstimator("held"), meas, age, received, is_init)


@pytest.mark.parametrize(
    ("system", "known", "names"),
    [
        ("linear_vehicle", False, ["hold", "kalman_noise", "kalman_held"]),
        ("linear_vehicle", True, ["kalman_known"]),
        ("cartpole", False, ["ukf_held"]),
        ("cartpole", True, ["ukf_known"]),
    ],
)
def test_deferred_evaluation_scores_as_stepping(system, known, names):
    dims = (6, 4) if system == "linear_vehicle" else (4, 3)
    components = [f"c{i}" for i in range(dims[1])]
    scores = {}
    for defer in (True, False):
        env = make_env(
            {"name": system},
            {"mode": "fixed", "p": 0.2, "q": 0.3},
            {"known_control": known},
            num_envs=8,
            seed=3,
            dtype=torch.float64,
        )
        ests = {
            f"{n}@{a}": make_baseline(n, {"name": system}, dims, a, f"estimate_{n}_{a}")
            for n in names
            for a in ("age", "noisy_age")
        }
        if not known:  # the LAA too (untrained: the feedback of its estimate is what counts)
            from laa_rl.estimators import LAA

            torch.manual_seed(1)
            ests["laa"] = LAA(*dims, out_key="estimate_laa", feature_scale=[3.0] * dims[0])
        torch.manual_seed(0)
        scores[defer] = evaluate(env, ests, num_slots=300, components=components, defer=defer)
    for name, stepped in scores[False].items():
        deferred = scores[True][name]
        rel = 1e-5 if name == "laa" else 1e-9  # the LAA is float32
        assert deferred.rmse_total == pytest.approx(stepped.rmse_total, rel=rel, abs=1e-12)
        for c in components:
            got, want = deferred.rmse_components[c], stepped.rmse_components[c]
            assert got == pytest.approx(want, rel=rel, abs=1e-12)


@pytest.mark.parametrize(
    "kwargs", [{}, {"carry_lstm_state": False}, {"use_age": False}, {"parameterisation": "raw"}]
)
def test_laa_sequence_equals_slot_by_slot(kwargs):
    from laa_rl.estimators import LAA

    torch.manual_seed(0)
    laa = LAA(6, 4, feature_scale=[5.0, 5.0, 2.0, 2.0, 3.0, 3.0], **kwargs)
    with torch.no_grad():  # a net far from the hold estimator, so the feedback matters
        for param in laa.parameters():
            param.normal_(0.0, 0.3)
    data = _inputs("linear_vehicle", known_control=False, n_slots=120)
    meas, age = torch.as_tensor(data["meas"]).float(), torch.as_tensor(data["age"]).float()
    is_init = torch.as_tensor(data["is_init"])
    stepped, state = [], None
    with torch.no_grad():
        for t in range(meas.shape[0]):
            td = TensorDict(
                {"received_measurement": meas[t], "age": age[t], "is_init": is_init[t, :, None]},
                [meas.shape[1]],
            )
            if state is not None:
                td.update(state)
            td = laa(td)
            state = td["next"]
            stepped.append(td[laa.out_key])
        seq = TensorDict(
            {
                "received_measurement": meas.transpose(0, 1),
                "age": age.transpose(0, 1),
                "is_init": is_init.T[..., None],
            },
            [meas.shape[1], meas.shape[0]],
        )
        whole = laa.filter_sequence(seq)[laa.out_key].transpose(0, 1)
    torch.testing.assert_close(whole, torch.stack(stepped), rtol=1e-5, atol=1e-5)
    assert float((whole[1:] - whole[:-1]).abs().max()) > 0.1  # it moves: a real comparison


def test_simple_estimators_sequence_equals_slot_by_slot():
    from laa_rl.estimators import DeadReckoningEstimator, HoldEstimator

    data = _inputs("linear_vehicle", known_control=False, n_slots=80)
    args = (data["meas"], data["noisy_age"], data["received"], data["is_init"])
    for est in (HoldEstimator(4, 6), DeadReckoningEstimator()):
        stepped = []
        for t in range(len(data["received"])):  # stateless: one module call per slot
            td = TensorDict(
                {
                    "received_measurement": torch.as_tensor(args[0][t]),
                    "age": torch.as_tensor(args[1][t]),
                    "received": torch.as_tensor(args[2][t])[:, None],
                    "is_init": torch.as_tensor(args[3][t])[:, None],
                },
                [args[0].shape[1]],
            )
            stepped.append(est(td)[est.out_key])
        torch.testing.assert_close(drive_sequence(est, *args), torch.stack(stepped))


def test_known_control_filter_in_a_network_control_run_gets_the_applied_controls():
    """``kalman_known`` deferred in a network-control run scores as in the known-control run
    of the same seed (same trajectories, packets and ages; only y~'s control part differs)."""
    net = {"mode": "fixed", "p": 0.2, "q": 0.3}
    scores = {}
    for known in (True, False):
        env = make_env(
            {"name": "linear_vehicle"}, net, {"known_control": known}, num_envs=6, seed=4
        )
        est = make_baseline("kalman_known", {"name": "linear_vehicle"}, (6, 4), "age")
        torch.manual_seed(0)
        scores[known] = evaluate(env, {"kf": est}, num_slots=300, components=list("abcd"))["kf"]
    assert scores[False].rmse_total == pytest.approx(scores[True].rmse_total, rel=1e-12)
    env = make_env({"name": "linear_vehicle"}, net, {"known_control": False}, num_envs=2, seed=4)
    est = make_baseline("kalman_known", {"name": "linear_vehicle"}, (6, 4), "age")
    with pytest.raises(ValueError, match="control age 0"):  # stepped, it cannot be given them
        evaluate(env, {"kf": est}, num_slots=20, components=list("abcd"), defer=False)
