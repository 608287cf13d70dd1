"""The online estimator: replaying a simulated rollout's packets gives the simulator's
estimates slot by slot (LAA and every filter, both systems), the packet policy (stale,
duplicate, clock skew, bad packets), the time mapping, batches of streams and saved state.
"""

from __future__ import annotations

import io
import math
import tracemalloc
import warnings

import pytest
import torch
from _online_replay import replay, rollout

from laa_rl.baselines import make_baseline
from laa_rl.estimators import LAA, HoldEstimator, KalmanFilterEstimator
from laa_rl.online import ClockSkewWarning, OnlineEstimator
from laa_rl.online.cores import CellCore
from laa_rl.online.fused import TORCH_FROM, FusedLAACell

LV = "fig4_age_vs_noage/linear_vehicle_pq-q03_p01_estimator.use_age-True"
CP = "fig4_age_vs_noage/cartpole_pq-q03_p01_estimator.use_age-True"
LV_KNOWN = "fig3_known_control/linear_vehicle_network.p-0.1"
CP_KNOWN = "fig3_known_control/cartpole_network.p-0.1"
LV_NOAGE = "fig4_age_vs_noage/linear_vehicle_pq-q03_p01_estimator.use_age-False"

# (model name, estimator, system, known control)
CASES = [
    (LV, "laa", "linear_vehicle", False),
    (LV_NOAGE, "laa", "linear_vehicle", False),
    (LV, "hold", "linear_vehicle", False),
    (LV, "kalman_noise", "linear_vehicle", False),
    (LV, "kalman_held", "linear_vehicle", False),
    (LV_KNOWN, "laa", "linear_vehicle", True),
    (LV_KNOWN, "kalman_known", "linear_vehicle", True),
    (CP, "laa", "cartpole", False),
    (CP, "hold", "cartpole", False),
    (CP, "ukf_held", "cartpole", False),
    (CP_KNOWN, "laa", "cartpole", True),
    (CP_KNOWN, "ukf_known", "cartpole", True),
]


@pytest.mark.parametrize(("name", "estimator", "system", "known"), CASES)
def test_replayed_packets_give_the_simulators_estimates(name, estimator, system, known):
    slots = 160 if system == "linear_vehicle" else 400
    td = rollout(system, 0.2, 0.3, known_control=known, envs=3, slots=slots, seed=5)
    online = OnlineEstimator.from_name(name, estimator=estimator, num_streams=3)
    assert online.known_control == known
    with torch.no_grad():
        expected = online.estimator.filter_sequence(td.clone())[online.estimator.out_key]
    got = replay(online, td, known_control=known)
    assert bool(td["received"].sum() > 20)  # packets arrived (and aged ones: q < 1)
    scale = expected.abs().amax((0, 1)).double().clamp_min(1.0)
    # the LAA (float32) runs as the fused cell, a reassociation of the eager float32 sums:
    # each is ~1e-6 of the range from the exact (float64) result, which the fused cell
    # gives to 1e-12 (test_fused_cell_is_the_laas_step_in_float64); the filters are float64
    atol = 4e-6 if estimator == "laa" else 1e-9
    torch.testing.assert_close(got / scale, expected.double() / scale, rtol=0, atol=atol)
    counts = online.counts.sum(0)
    assert int(counts[0]) == int(td["received"].sum()) + 3  # + each stream's first packet
    assert int(counts[1:].sum()) == 0


# per-packet random delays (conf/network/model/random_delay.yaml): packets overtake each
# other, so older packets are delivered after fresher ones
REORDERING = {"_target_": "laa_rl.network.RandomDelay", "distribution": "geometric"}
REORDER_CASES = [
    (LV, "laa", "linear_vehicle", False),
    (LV, "kalman_noise", "linear_vehicle", False),
    (LV, "kalman_held", "linear_vehicle", False),
    (LV_KNOWN, "kalman_known", "linear_vehicle", True),
    (CP, "laa", "cartpole", False),
    (CP, "ukf_held", "cartpole", False),
    (CP_KNOWN, "ukf_known", "cartpole", True),
]


@pytest.mark.parametrize(("name", "estimator", "system", "known"), REORDER_CASES)
def test_replay_over_a_reordering_network_gives_the_simulators_estimates(
    name, estimator, system, known
):
    slots = 120 if system == "linear_vehicle" else 100
    td = rollout(
        system, 0.4, 0.3, known_control=known, envs=2, slots=slots, seed=11, model=REORDERING
    )
    online = OnlineEstimator.from_name(name, estimator=estimator, num_streams=2)
    with torch.no_grad():
        expected = online.estimator.filter_sequence(td.clone())[online.estimator.out_key]
    got = replay(online, td, known_control=known)
    overtaken = td["delivered"] & ~td["received"]  # delivered after a fresher packet
    assert int(overtaken.sum()) >= 5
    scale = expected.abs().amax((0, 1)).double().clamp_min(1.0)
    atol = 4e-6 if estimator == "laa" else 1e-9  # as in the FCFS test above
    torch.testing.assert_close(got / scale, expected.double() / scale, rtol=0, atol=atol)
    counts = online.counts.sum(0)  # the overtaken packets are the online estimator's stale
    assert int(counts[0]) == int(td["received"].sum()) + 2
    assert int(counts[1]) == int(overtaken.sum()) and int(counts[2:].sum()) == 0


def test_from_checkpoint_takes_the_models_config():
    cart = OnlineEstimator.from_name(CP_KNOWN)
    assert cart.dt == pytest.approx(0.01)  # conf/system/cartpole.yaml
    assert cart.known_control and cart.measurement_dim == 4 and cart.target_dim == 3
    vehicle = OnlineEstimator.from_name(LV)
    assert vehicle.dt == pytest.approx(0.1) and not vehicle.known_control
    with pytest.raises(ValueError, match="no model named 'nope'"):
        OnlineEstimator.from_name("nope")
    with pytest.raises(ValueError, match="measurement_dim=6"):
        vehicle.receive(torch.zeros(4), 0.0)  # a cartpole packet to the vehicle's model
    with pytest.raises(ValueError, match=r"has shape \[4\]"):
        vehicle.receive(torch.zeros(4), 0.0)


def _hold(**kwargs) -> OnlineEstimator:
    return OnlineEstimator(HoldEstimator(2, 3), dt=0.1, **kwargs)


def test_seconds_map_to_the_nearest_slot_of_dt():
    online = _hold()
    online.receive([1.0, 2.0, 0.0], sent_at=1.02)  # slot 0 of this stream
    out = online.estimate(1.34)  # (1.34 - 1.02) / 0.1 = 3.2 -> slot 3
    assert int(out.slot) == 3 and int(out.age_slots) == 3
    assert float(out.age_s) == pytest.approx(0.3)
    assert out.estimate.tolist() == [1.0, 2.0]
    online.receive([5.0, 6.0, 0.0], sent_at=1.26)  # 2.4 -> stamp 2
    out = online.estimate(1.55)  # 5.3 -> slot 5: age 3
    assert (int(out.slot), int(out.age_slots)) == (5, 3)
    assert out.estimate.tolist() == [5.0, 6.0]
    assert math.isnan(float(out.error[0]))  # no error table given
    grid = _hold(origin=0.0)  # one grid for every stream: slot 0 at t = 0
    grid.receive([1.0, 2.0, 0.0], sent_at=1.02)  # slot 10
    assert int(grid.estimate(1.34).age_slots) == 3  # slot 13


def test_stale_and_duplicate_packets_update_nothing_and_are_counted():
    online = _hold()
    online.receive([1.0, 1.0, 0.0], sent_at=0.0)
    online.receive([2.0, 2.0, 0.0], sent_at=0.5)
    online.receive([3.0, 3.0, 0.0], sent_at=0.3)  # older than the freshest: stale
    online.receive([2.0, 2.0, 0.0], sent_at=0.5)  # the freshest again: a duplicate
    online.receive([9.0, 9.0, 0.0], sent_at=0.5)  # same time, other payload: not fresher
    out = online.estimate(0.8)
    assert out.estimate.tolist() == [2.0, 2.0] and int(out.age_slots) == 3
    assert online.stats() == {"accepted": 2, "stale": 2, "duplicate": 1, "future": 0}


def test_a_packet_from_the_future_is_clamped_with_a_warning():
    online = _hold()
    online.receive([1.0, 1.0, 0.0], sent_at=0.0)
    online.estimate(1.0)
    online.receive([2.0, 2.0, 0.0], sent_at=1.5, received_at=1.1)  # 4 slots ahead
    with pytest.warns(ClockSkewWarning, match="future"):
        out = online.estimate(1.1)
    assert out.estimate.tolist() == [2.0, 2.0] and int(out.age_slots) == 0
    assert int(online.estimate(1.3).age_slots) == 2  # its stamp is the clamped slot
    assert online.stats()["future"] == 1
    first = _hold()  # a stream's first packet: its grid is shifted to start now
    first.receive([1.0, 1.0, 0.0], sent_at=5.0)
    with pytest.warns(ClockSkewWarning):
        assert int(first.estimate(4.0).age_slots) == 0
    assert int(first.estimate(4.2).age_slots) == 2


def test_time_going_backwards_is_refused():
    online = _hold()
    online.receive([1.0, 1.0, 0.0], sent_at=0.0)
    online.estimate(1.0)
    before = online.state_dict()
    with pytest.raises(ValueError, match="cannot go backwards"):
        online.estimate(0.9)
    with pytest.raises(ValueError, match="cannot go backwards"):
        online.receive([2.0, 2.0, 0.0], sent_at=0.5, received_at=0.95)
    _assert_same_state(online.state_dict(), before)


Y = [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]
BAD_PACKETS = [
    ({"measurement": [1.0, math.nan, *Y[2:]], "sent_at": 0.5}, "NaN or inf"),
    ({"measurement": [1.0, math.inf, *Y[2:]], "sent_at": 0.5}, "NaN or inf"),
    ({"measurement": Y[:4], "sent_at": 0.5}, r"shape \[4\].*measurement_dim=6"),
    ({"measurement": [Y], "sent_at": 0.5}, r"shape \[1, 6\]"),
    ({"measurement": [1, 1, 0, 0, 0, 0], "sent_at": 0.5}, "dtype int64"),
    ({"measurement": [True] * 6, "sent_at": 0.5}, "dtype bool"),
    ({"measurement": Y, "sent_at": math.nan}, "sent_at.*finite"),
    ({"measurement": Y, "sent_at": "0.5"}, "not a time in seconds"),
    ({"measurement": "1 1 0", "sent_at": 0.5}, "not a payload"),
    ({"measurement": Y}, r"missing \['sent_at'\]"),
    ({"sent_at": 0.5}, r"missing \['measurement'\]"),
    ({"measurement": Y, "sent_at": 0.5, "sent": 1}, r"unknown \['sent'\]"),
    ({"measurement": Y, "sent_at": 0.5, "stream": 3}, "out of range"),
    ({"measurement": Y, "sent_at": 0.5, "received_at": 0.1}, "cannot go backwards"),
]


@pytest.mark.parametrize(("packet", "message"), BAD_PACKETS)
def test_a_bad_packet_is_refused_and_changes_nothing(packet, message):
    def fed(bad: bool) -> OnlineEstimator:
        online = OnlineEstimator.from_name(LV, estimator="laa")
        online.receive_packet({"measurement": [1.0, 2.0, 0.5, 0.0, 0.1, 0.0], "sent_at": 0.0})
        online.estimate(0.3)
        if bad:
            before = online.state_dict()
            with pytest.raises(ValueError, match=message):
                online.receive_packet(packet)
            _assert_same_state(online.state_dict(), before)
        online.receive([3.0, 2.0, 0.5, 0.0, 0.1, 0.0], sent_at=0.4, received_at=0.5)
        return online

    clean, after_bad = fed(False), fed(True)
    for now in (0.5, 0.9):
        torch.testing.assert_close(after_bad.estimate(now).estimate, clean.estimate(now).estimate)


def _assert_same_state(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], equal_nan=True, rtol=0, atol=0)


def test_estimate_needs_a_packet_and_a_known_control_model_a_control():
    online = _hold(num_streams=2)
    online.receive([1.0, 1.0, 0.0], 0.0, stream=1)
    with pytest.raises(ValueError, match=r"stream\(s\) \[0\] have received no packet"):
        online.estimate(0.5)
    assert online.estimate(0.5, stream=1).estimate.tolist() == [1.0, 1.0]
    with pytest.raises(ValueError, match="known-control model"):
        online.estimate(0.6, stream=1, control=[0.0])
    known = OnlineEstimator.from_name(LV_KNOWN)
    known.receive(torch.zeros(6), 0.0)
    with pytest.raises(ValueError, match="pass control="):
        known.estimate(0.1)
    with pytest.raises(ValueError, match="2 entries per stream"):
        known.estimate(0.1, control=[0.0, 0.0, 0.0])


def test_a_batch_of_streams_equals_separate_estimators():
    td = rollout("linear_vehicle", 0.2, 0.3, known_control=False, envs=3, slots=60, seed=2)
    batch = OnlineEstimator.from_name(LV, num_streams=3)
    singles = [OnlineEstimator.from_name(LV) for _ in range(3)]
    dt = batch.dt
    rng = torch.Generator().manual_seed(0)
    times = {}  # each stream asks for estimates at its own times
    for n, single in enumerate(singles):
        single.receive(td["received_measurement"][n, 0], 0.0, received_at=0.0)
        asks = torch.rand(60, generator=rng) < 0.4
        times[n] = [t for t in range(60) if asks[t]]
    batch.receive(td["received_measurement"][:, 0], torch.zeros(3), [0, 1, 2], received_at=0.0)
    for t in range(1, 60):
        ids = td["delivered"][:, t, 0].nonzero()[:, 0]
        if ids.numel():
            payload, stamp = td["delivered_measurement"][ids, t], td["delivered_stamp"][ids, t, 0]
            batch.receive(payload, stamp.double() * dt, ids, received_at=t * dt)
            for k, n in enumerate(ids.tolist()):
                singles[n].receive(payload[k], float(stamp[k]) * dt, received_at=t * dt)
        for n in range(3):
            if t in times[n]:
                got = batch.estimate(t * dt, n).estimate
                torch.testing.assert_close(got, singles[n].estimate(t * dt).estimate)


# every core: the fused LAA, hold (tensordict state), the KF and the UKF (module history)
SAVED = [
    (LV, "laa", "linear_vehicle", False),
    (LV, "hold", "linear_vehicle", False),
    (LV, "kalman_noise", "linear_vehicle", False),
    (LV, "kalman_held", "linear_vehicle", False),
    (LV_KNOWN, "kalman_known", "linear_vehicle", True),
    (CP, "ukf_held", "cartpole", False),
    (CP_KNOWN, "ukf_known", "cartpole", True),
]


@pytest.mark.parametrize(("name", "estimator", "system", "known"), SAVED)
def test_a_restored_estimator_continues_bit_identically(name, estimator, system, known):
    slots, half = 90, 60
    td = rollout(system, 0.1, 0.3, known_control=known, envs=2, slots=slots, seed=3)
    whole = replay(
        OnlineEstimator.from_name(name, estimator=estimator, num_streams=2), td, known_control=known
    )
    online = OnlineEstimator.from_name(name, estimator=estimator, num_streams=2)
    replay(online, td[:, :half], known_control=known)
    buffer = io.BytesIO()
    torch.save(online.state_dict(), buffer)
    buffer.seek(0)
    saved = torch.load(buffer, weights_only=True)
    if estimator.startswith(("kalman_known", "ukf")):  # a ring grew past its first capacity
        ring = "mean" if estimator.startswith("ukf") else "response_ring"
        assert max(saved[f"core.history.{i}.{ring}"].shape[0] for i in range(2)) > 16
    restored = OnlineEstimator.from_name(name, estimator=estimator, num_streams=2)
    restored.load_state_dict(saved)
    dt, d = restored.dt, restored.target_dim
    for t in range(half, slots):
        ids = td["delivered"][:, t, 0].nonzero()[:, 0]
        if ids.numel():
            stamp_s = td["delivered_stamp"][ids, t, 0].double() * dt
            restored.receive(td["delivered_measurement"][ids, t], stamp_s, ids, received_at=t * dt)
        control = td["measurement"][:, t, d:] if known else None
        got = restored.estimate(t * dt, control=control).estimate
        torch.testing.assert_close(got, whole[:, t], rtol=0, atol=0)
    with pytest.raises(ValueError, match="missing entries"):
        restored.load_state_dict({})


def test_a_restore_is_checked_before_anything_changes():
    online = OnlineEstimator.from_name(CP, estimator="ukf_held")
    online.receive(torch.zeros(4), 0.0)
    online.estimate(0.3)
    state = online.state_dict()
    before = online.state_dict()
    bad = dict(state, **{"core.history.0.cov": torch.zeros(16, 1, 3, 4, dtype=torch.float64)})
    with pytest.raises(ValueError, match=r"core.history.0.cov.*\[16, 1, 3, 4\]"):
        online.load_state_dict(bad)
    bad = dict(state, **{"core.history.0.calls": torch.tensor(3.0)})
    with pytest.raises(ValueError, match="dtype torch.float32; expected torch.int64"):
        online.load_state_dict(bad)
    _assert_same_state(online.state_dict(), before)


def test_any_estimator_module_can_be_wrapped():
    kf = make_baseline("kalman_noise", {"name": "linear_vehicle", "env": {}}, (6, 4), "age")
    assert isinstance(kf, KalmanFilterEstimator)
    online = OnlineEstimator(kf, dt=0.1)
    online.receive([0.0, 0.0, 1.0, -2.0, 0.0, 0.0], 0.0)
    out = online.estimate(0.5)  # the KF predicts 5 slots at constant velocity
    torch.testing.assert_close(out.estimate[:2], torch.tensor([0.5, -1.0], dtype=torch.float64))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        online.estimate(0.6)


def test_memory_per_stream_is_constant_over_a_long_stream():
    online = OnlineEstimator.from_name(LV)
    dt, gen = online.dt, torch.Generator().manual_seed(0)
    payloads = torch.randn(3000, online.measurement_dim, generator=gen).tolist()

    def feed(first: int, last: int) -> None:
        for k in range(first, last):  # a packet a slot, 3 slots old, some out of order
            online.receive(payloads[k], (k - 3 - (k % 7 == 0) * 5) * dt, received_at=k * dt)
            online.estimate(k * dt)

    def state_bytes() -> dict[str, int]:
        return {k: v.numel() * v.element_size() for k, v in online.state_dict().items()}

    feed(0, 500)  # caches (the cell's work arrays) filled
    early = state_bytes()
    tracemalloc.start()
    start = tracemalloc.get_traced_memory()[0]
    feed(500, 3000)
    growth = tracemalloc.get_traced_memory()[0] - start
    tracemalloc.stop()
    assert state_bytes() == early  # the same tensors, the same sizes, 2500 slots later
    # no per-slot history: the smallest Python object kept a slot (an int, 28 B) would add
    # 70 kB; a few kB come and go with the interpreter's and torch's own caches
    assert growth < 10 * 2500
    assert online.stats()["accepted"] > 2400 and online.stats()["stale"] > 300


FUSED_SETTINGS = [
    {"angle_components": [0], "invariant_components": [1]},
    {"invariant_components": [0, 1], "carry_lstm_state": False},
    {"age_transform": "log1p", "increment_scale": "age"},
    {"age_transform": "none", "use_age": False, "angle_components": [2, 3]},
    {"parameterisation": "raw"},
]


@pytest.mark.parametrize("settings", FUSED_SETTINGS)
@pytest.mark.parametrize("streams", [3, TORCH_FROM])  # the numpy and the torch backend
def test_fused_cell_is_the_laas_step_in_float64(settings, streams):
    torch.manual_seed(0)
    laa = LAA(6, 4, feature_scale=[2.0, 3.0, 0.5, 1.5, 1.0, 4.0], delta_scale=[0.3] * 4, **settings)
    with torch.no_grad():
        laa.hold_error.copy_(torch.rand_like(laa.hold_error) + 0.1)
        laa.fc2.weight.mul_(100.0)  # a trained-size output, not the untrained ~hold one
    laa = laa.double()
    cell = FusedLAACell(laa, num_streams=streams)
    gen = torch.Generator().manual_seed(1)
    prev = torch.randn(streams, 4, generator=gen, dtype=torch.float64) * 3
    h = c = torch.zeros(streams, 64, dtype=torch.float64)
    cell.prev[...] = prev.numpy()
    init = torch.zeros(streams, dtype=torch.bool)
    init[0] = True  # one stream restarts: y^(-1) = y~, h = c = 0
    for _ in range(4):  # slots: the state (fed-back estimate, h, c) carried
        y = torch.randn(streams, 6, generator=gen, dtype=torch.float64) * 4
        age = torch.randint(0, 300, (streams, 1), generator=gen).double().expand(streams, 2)
        prev = torch.where(init[:, None], y[:, :4], prev)
        h, c = h.masked_fill(init[:, None], 0.0), c.masked_fill(init[:, None], 0.0)
        if not laa.carry_lstm_state:
            h, c = torch.zeros_like(h), torch.zeros_like(c)
        with torch.no_grad():
            prev, h, c = laa.step(prev, y, age if laa.use_age else None, h, c)
        got = cell.step(None, y.numpy(), age.contiguous().numpy(), init.numpy(), init.numpy())
        torch.testing.assert_close(torch.from_numpy(got), prev, rtol=0, atol=1e-12)
        torch.testing.assert_close(torch.from_numpy(cell.c), c, rtol=0, atol=1e-12)
        init = torch.zeros_like(init)


def test_one_stream_calls_equal_the_batch_path():
    single, batch = _hold(), _hold()  # the int form's scalar path; the list form's arrays
    gen = torch.Generator().manual_seed(4)
    for k in range(200):
        y = torch.randn(3, generator=gen, dtype=torch.float64)
        sent = (k - int(torch.randint(0, 6, (), generator=gen))) * 0.1  # stale, skewed
        sent += 0.25 if k % 17 == 0 else 0.0  # now and then in the future
        repeat = k % 11 == 0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ClockSkewWarning)
            for online, stream in ((single, None), (batch, [0])):
                online.receive(y, sent, stream, received_at=k * 0.1)
                if repeat:  # a duplicate of this packet
                    online.receive(y, sent, stream, received_at=k * 0.1)
                if k % 3 == 0:
                    online.estimate(k * 0.1 + 0.05, stream)
    _assert_same_state(single.state_dict(), batch.state_dict())
    assert single.stats()["duplicate"] > 0 and single.stats()["stale"] > 0
    assert single.stats()["future"] > 0


def test_an_laa_the_fused_cell_does_not_match_runs_its_eager_step(monkeypatch):
    def mismatch(self, atol=1e-4):
        raise ValueError("the fused LAA cell differs from LAA.step by 0.5")

    monkeypatch.setattr(FusedLAACell, "check", mismatch)
    with pytest.warns(UserWarning, match="runs LAA.step"):
        eager = OnlineEstimator.from_name(LV)
    assert isinstance(eager.core, CellCore)
    monkeypatch.undo()
    fused = OnlineEstimator.from_name(LV)
    assert isinstance(fused.core, FusedLAACell)
    for online in (eager, fused):
        online.receive([1.0, 2.0, 0.5, 0.0, 0.1, 0.0], sent_at=0.0)
    got, want = fused.estimate(0.7).estimate, eager.estimate(0.7).estimate
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
