"""The network layer (pure torch): FCFS Geo/Geo/1 queue and its closed-form mean age."""

from __future__ import annotations

import math

import pytest
import torch

from laa_rl.network import FCFSQueue, average_age

PAPER_LIKE = [(0.01, 0.3), (0.1, 0.3), (0.2, 0.3), (0.05, 0.5), (0.3, 0.5), (0.45, 0.5)]


def run_ages(queue: FCFSQueue, slots: int, warmup: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-env time averages over ``slots`` slots after ``warmup`` of the true age and of
    the *queueing gap* ``newest arrival stamp - delivered stamp`` (= true age minus the age
    since the newest arrival), held-stamp bookkeeping done here, independently of the
    transforms; arrivals are read off the queue's arrival counter."""
    n = queue.num_envs
    held = torch.zeros(n, dtype=torch.int64)
    newest = torch.zeros(n, dtype=torch.int64)
    arrivals = queue.arrivals.clone()
    age_sum = torch.zeros(n, dtype=torch.float64)
    gap_sum = torch.zeros(n, dtype=torch.float64)
    payload = torch.zeros(n, 1)
    for t in range(warmup + slots):
        delivery = queue.step(payload)
        held = torch.where(delivery.delivered, delivery.stamp, held)
        newest = torch.where(queue.arrivals != arrivals, queue.slot, newest)
        arrivals = queue.arrivals
        if t >= warmup:
            age_sum += queue.slot - held
            gap_sum += newest - held
    return age_sum / slots, gap_sum / slots


# --------------------------------------------------------------------------- theory
def test_average_age_q_one_is_one_over_p_minus_one():
    for p in (0.01, 0.2, 0.5, 0.99):
        assert average_age(p, 1.0) == pytest.approx(1 / p - 1)


def test_average_age_matches_renewal_sum_by_hand():
    # p=0.5, q=1 by direct series: mean age over geometric cycles = 1/p - 1 = 1
    assert average_age(0.5, 1.0) == pytest.approx(1.0)
    # closed form at one point, computed by hand: 1/0.1 + 1/0.3 - 2 + 0.01*0.7/(0.09*0.2)
    assert average_age(0.1, 0.3) == pytest.approx(10 + 10 / 3 - 2 + 0.007 / 0.018)


def test_average_age_accepts_tensors_and_broadcasts():
    p = torch.tensor([0.1, 0.2, 0.29])
    ages = average_age(p, torch.tensor(0.3))
    assert isinstance(ages, torch.Tensor) and ages.shape == (3,)
    for i in range(3):
        assert float(ages[i]) == pytest.approx(average_age(float(p[i]), 0.3), rel=1e-5)
    # the ends of (0, 1] are allowed in tensors too: q = 1 (and p = 1, unstable on request)
    at_one = average_age(torch.tensor([0.5, 0.25]), torch.tensor([1.0, 1.0]))
    assert at_one.tolist() == pytest.approx([1.0, 3.0])
    FCFSQueue(2, (1,), torch.tensor([1.0, 1.0]), torch.tensor([1.0, 1.0]), allow_unstable=True)


@pytest.mark.parametrize(
    ("p", "q", "match"),
    [
        (0.0, 0.5, "p must lie in"),
        (-0.1, 0.5, "p must lie in"),
        (0.1, 1.5, "q must lie in"),
        (float("nan"), 0.5, "p must lie in"),
        (0.5, 0.5, "unstable"),
        (0.6, 0.5, "unstable"),
        (True, 0.5, "p must be a number in .* got the bool True"),
        (0.1, torch.tensor([True]), "q must be a number in .* got the bool"),
    ],
)
def test_average_age_rejects_bad_input(p, q, match):
    with pytest.raises(ValueError, match=match):
        average_age(p, q)


# --------------------------------------------------------------------------- timing
def test_hand_computed_timing():
    """Forced coins; expected values worked out by hand from the contract in keys.py."""
    queue = FCFSQueue(1, (1,), 0.5, 0.6, capacity=1)
    arrive = [1, 1, 0, 1, 0, 0, 1]
    succeed = [0, 1, 1, 0, 1, 1, 1]
    expected = [  # (delivered, stamp, queue length after the slot, age)
        (False, -1, 1, 1),  # t=1: packet 1 waits
        (True, 1, 1, 1),  # t=2: packet 2 joins, packet 1 leaves: age 2-1
        (True, 2, 0, 1),  # t=3: packet 2 leaves: age 3-2
        (False, -1, 1, 2),  # t=4: packet 4 arrives, fails its first attempt
        (True, 4, 0, 1),  # t=5: packet 4 leaves
        (False, -1, 0, 2),  # t=6: empty queue, nothing to serve
        (True, 7, 0, 0),  # t=7: arrives to an empty queue, served in its own slot: age 0
    ]
    held = 0
    for t, (a, s, (delivered, stamp, length, age)) in enumerate(
        zip(arrive, succeed, expected, strict=True), start=1
    ):
        out = queue.step(
            torch.full((1, 1), float(t)),
            arrive=torch.tensor([bool(a)]),
            succeed=torch.tensor([bool(s)]),
        )
        held = int(out.stamp) if bool(out.delivered) else held
        assert int(queue.slot) == t
        assert (bool(out.delivered), int(out.stamp), int(queue.length)) == (
            delivered,
            stamp,
            length,
        )
        assert t - held == age
        expected_payload = float(stamp) if delivered else 0.0
        assert float(out.payload) == expected_payload  # the payload generated at its stamp


def test_p_one_q_one_delivers_every_slot_with_age_zero():
    queue = FCFSQueue(3, (2,), 1.0, 1.0, allow_unstable=True)
    for t in range(1, 6):
        out = queue.step(torch.full((3, 2), float(t)))
        assert out.delivered.all() and (out.stamp == t).all()
        assert (out.payload == t).all() and (queue.length == 0).all()


# --------------------------------------------------------------------- long-run age
#: standard errors a simulated mean may lie from the truth: a false alarm has probability
#: ~7e-6 per check (normal tail), so a reseed passes, and a real shift larger than the band
#: fails
K_SE = 4.5


def _mean_and_se(per_env: torch.Tensor) -> tuple[float, float]:
    """Mean over independent envs and its standard error (sample std / sqrt(n))."""
    return float(per_env.mean()), float(per_env.std()) / math.sqrt(per_env.numel())


def test_long_run_mean_age_matches_closed_form():
    """All six settings in one batched queue (per-env p, q), against average_age.

    Tolerances come from the sample: each env's time average is one independent draw, so
    the standard error of the mean over envs is std / sqrt(n), and the check is K_SE of them.
    Two estimators: the plain mean age, and a control-variate one, the mean queueing gap
    plus 1/p - 1, the exact mean of the age since the newest arrival (the q = 1 age, 0..Y-1
    over geometric cycles). The gap drops the variance of the long arrival gaps: at p = 0.01
    its standard error is 0.009 slots against 0.31 for the plain mean, so a +1-slot shift
    of the age is caught at every setting (the band is < 0.5 slot), not just at high rates.
    """
    envs_per = {0.01: 1024}  # p=0.01 has ~100-slot cycles: more envs for the plain mean
    p_list, q_list = [], []
    for p, q in PAPER_LIKE:
        n = envs_per.get(p, 256)
        p_list += [p] * n
        q_list += [q] * n
    p_t, q_t = torch.tensor(p_list), torch.tensor(q_list)
    queue = FCFSQueue(len(p_list), (1,), p_t, q_t, check_finite=False, seed=1234)
    ages, gaps = run_ages(queue, slots=20000, warmup=2000)
    start = 0
    for p, q in PAPER_LIKE:
        n = envs_per.get(p, 256)
        rows = slice(start, start + n)
        start += n
        closed = float(average_age(p, q))
        plain, plain_se = _mean_and_se(ages[rows])
        assert abs(plain - closed) < K_SE * plain_se, (p, q, plain, closed, plain_se)
        gap, gap_se = _mean_and_se(gaps[rows])
        controlled = gap + 1 / p - 1
        assert abs(controlled - closed) < K_SE * gap_se, (p, q, controlled, closed, gap_se)
        assert K_SE * gap_se < 0.5  # a +1-slot offset of the age would fail


# ------------------------------------------------------------------ storage, counters
def test_growth_never_drops_and_keeps_fcfs_order():
    """p close to q (and an unstable env): queues outgrow capacity 2 many times over."""
    n, slots = 8, 600
    gen = torch.Generator().manual_seed(7)
    p = torch.tensor([0.49, 0.5, 0.6, 0.9, 0.3, 0.49, 0.45, 0.7])
    queue = FCFSQueue(n, (1,), p, 0.5, allow_unstable=True, capacity=2, seed=3)
    arrivals = [[] for _ in range(n)]
    deliveries = [[] for _ in range(n)]
    for t in range(1, slots + 1):
        arrive = torch.rand(n, generator=gen) < p  # the test draws arrivals: it knows them
        out = queue.step(torch.full((n, 1), float(t)), arrive=arrive)
        for i in range(n):
            if arrive[i]:
                arrivals[i].append(t)
            if out.delivered[i]:
                deliveries[i].append(int(out.stamp[i]))
                assert float(out.payload[i]) == float(out.stamp[i])
    assert queue.capacity >= 64  # grew from 2
    for i in range(n):
        queued = queue.queued_stamps(i).tolist()
        assert deliveries[i] + queued == arrivals[i]  # nothing dropped, FCFS order
        assert int(queue.arrivals[i]) == len(arrivals[i])
        assert int(queue.deliveries[i]) == len(deliveries[i])
        assert int(queue.length[i]) == len(queued)


def test_arrivals_equal_deliveries_plus_queued_random_coins():
    queue = FCFSQueue(64, (3,), 0.28, 0.3, seed=0, capacity=1)
    delivered_count = torch.zeros(64, dtype=torch.int64)
    for _ in range(3000):
        delivered_count += queue.step(torch.randn(64, 3)).delivered
    assert torch.equal(delivered_count, queue.deliveries)
    assert torch.equal(queue.arrivals, queue.deliveries + queue.length)
    # arrivals at rate p: Binomial(3000 x 64, 0.28) total, within K_SE standard deviations
    trials = 3000 * 64
    sd = math.sqrt(trials * 0.28 * 0.72)
    assert abs(int(queue.arrivals.sum()) - trials * 0.28) < K_SE * sd
    queued = sum(len(queue.queued_stamps(i)) for i in range(64))
    assert queued == int(queue.length.sum())


def test_partial_reset_clears_only_masked_envs():
    queue = FCFSQueue(4, (1,), 0.9, 0.95, allow_unstable=False, seed=0)
    for _ in range(50):
        queue.step(torch.ones(4, 1), succeed=torch.zeros(4, dtype=torch.bool))
    before = {name: getattr(queue, name).clone() for name in ("slot", "arrivals", "length")}
    stamps_kept = queue.queued_stamps(1)
    queue.reset(torch.tensor([True, False, True, False]))
    for name, old in before.items():
        new = getattr(queue, name)
        assert (new[[0, 2]] == 0).all(), name
        assert torch.equal(new[[1, 3]], old[[1, 3]]), name
    assert torch.equal(queue.queued_stamps(1), stamps_kept)
    coin = torch.ones(4, dtype=torch.bool)
    out = queue.step(torch.ones(4, 1), arrive=coin, succeed=coin)
    assert torch.equal(out.stamp[[0, 2]], torch.tensor([1, 1]))  # fresh episode, own slot
    assert torch.equal(out.stamp[[1, 3]], torch.tensor([1, 1]))  # old heads, stamp 1


def test_same_seed_same_draws_different_seed_differs():
    def trace(seed):
        queue = FCFSQueue(32, (1,), 0.2, 0.3, seed=seed)
        return torch.stack([queue.step(torch.zeros(32, 1)).stamp for _ in range(200)])

    assert torch.equal(trace(5), trace(5))
    assert not torch.equal(trace(5), trace(6))


# -------------------------------------------------------------------------- varying
def test_varying_mode_draws_in_ranges_and_redraws_per_episode():
    queue = FCFSQueue(20000, (1,), mode="varying", seed=0)
    p, q = queue.p.clone(), queue.q.clone()
    assert (q >= 1e-2).all() and (q < 1).all()
    assert (p >= 1e-3).all() and (p < q).all()
    # log-uniform: log10 q ~ U[-2, 0), log10 p | q ~ U[-3, log10 q); so u = (log10 q + 2) / 2
    # and frac = (log10 p + 3) / (log10 q + 3) are U[0, 1): mean 1/2, sd sqrt(1/12); the
    # sample sd has standard error sqrt((mu4 - sd^4) / (4 sd^2 n)), mu4 = 1/80 for U[0, 1)
    n, sd = 20000, math.sqrt(1 / 12)
    mean_se = sd / math.sqrt(n)
    sd_se = math.sqrt((1 / 80 - sd**4) / (4 * sd**2 * n))
    u = (q.log10() + 2) / 2
    frac = (p.log10() + 3) / (q.log10() + 3)
    for sample in (u, frac):
        assert float(sample.mean()) == pytest.approx(0.5, abs=K_SE * mean_se)
        assert float(sample.std()) == pytest.approx(sd, abs=K_SE * sd_se)
    # and independent: their sample correlation has standard error ~1 / sqrt(n)
    corr = float(torch.corrcoef(torch.stack([u, frac]))[0, 1])
    assert abs(corr) < K_SE / math.sqrt(n)
    mask = torch.zeros(20000, dtype=torch.bool)
    mask[:10] = True
    queue.reset(mask)
    assert (queue.q[:10] != q[:10]).all() and (queue.p[:10] != p[:10]).all()
    assert torch.equal(queue.q[10:], q[10:]) and torch.equal(queue.p[10:], p[10:])
    queue.reset()
    assert (queue.q != q).float().mean() > 0.99


def test_varying_mode_custom_ranges():
    n = 1000
    queue = FCFSQueue(n, (1,), mode="varying", q_range=(0.3, 0.5), p_low=0.01, seed=1)
    assert (queue.q >= 0.3).all() and (queue.q < 0.5).all()
    assert (queue.p >= 0.01).all() and (queue.p < queue.q).all()
    # the whole range is drawn: (log10 q - log10 0.3) / (log10 0.5 - log10 0.3) ~ U[0, 1)
    u = (queue.q.double().log10() - math.log10(0.3)) / (math.log10(0.5) - math.log10(0.3))
    assert float(u.mean()) == pytest.approx(0.5, abs=K_SE * math.sqrt(1 / 12 / n))
    assert float(u.max()) > 1 - 10 / n  # P(max < 1 - 10 / n) = (1 - 10 / n)^n ~ 5e-5


# --------------------------------------------------------------------------- errors
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"p": 0.0, "q": 0.5}, r"p must lie in \(0, 1\], got 0.0"),
        ({"p": 0.1, "q": 1.2}, r"q must lie in \(0, 1\], got 1.2"),
        ({"p": torch.tensor([0.1, -0.2, 0.1]), "q": 0.5}, "p must lie in"),
        ({"p": 0.4, "q": 0.3}, "unstable"),
        ({"p": 0.3, "q": 0.3}, "unstable"),
        ({"p": torch.tensor([0.1, 0.2]), "q": 0.5}, "per-env p has 2 entries but the batch has 3"),
        ({"p": 0.1, "q": torch.rand(4) * 0.5 + 0.5}, "per-env q has 4 entries"),
        ({"mode": "bursty"}, r"mode=.bursty. is not one of \(.fixed., .varying.\)"),
        ({"mode": "varying", "q_range": (0.5, 0.2)}, "low < high"),
        ({"mode": "varying", "p_low": 0.5}, "p_low must be <"),
        ({"capacity": 0}, "capacity must be"),
        ({"p": True, "q": 0.5}, "p must be a number in .* got the bool True"),
        ({"p": torch.tensor([0.1, 0.0, 0.1]), "q": 0.5}, r"p must lie in \(0, 1\], got 0.0"),
        ({"p": 0.1, "q": torch.tensor([0.5, 1.5, 0.5])}, r"q must lie in \(0, 1\], got 1.5"),
        ({"p": torch.tensor([0.1, 0.6, 0.1]), "q": 0.5}, "unstable"),  # one env of three
    ],
)
def test_bad_construction_raises(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FCFSQueue(3, (2,), **kwargs)


def test_unstable_allowed_on_request():
    queue = FCFSQueue(2, (1,), 0.5, 0.3, allow_unstable=True)
    assert torch.allclose(queue.p, torch.tensor(0.5))


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_measurement_is_refused(bad):
    queue = FCFSQueue(2, (2,), 0.2, 0.3)
    payload = torch.zeros(2, 2)
    payload[1, 0] = bad
    with pytest.raises(ValueError, match="non-finite"):
        queue.step(payload)
    FCFSQueue(2, (2,), 0.2, 0.3, check_finite=False).step(payload)  # opt-out works


def test_finite_payload_whose_sum_overflows_is_accepted():
    """The finiteness check sums the payload first; an overflowing sum of finite entries
    (float16 max is 65504) must fall back to the exact check, not raise."""
    queue = FCFSQueue(2, (2,), 1.0, 1.0, allow_unstable=True, dtype=torch.float16)
    payload = torch.full((2, 2), 60000.0, dtype=torch.float16)
    assert torch.isinf(payload.sum())
    out = queue.step(payload)
    assert torch.equal(out.payload, payload)


def test_stale_cells_never_leak_into_an_empty_delivery():
    """Slots without a delivery read zeros and stamp -1, also after the ring has held
    (and grown over) real packets."""
    queue = FCFSQueue(3, (2,), 0.9, 0.95, seed=0, capacity=1)
    never = torch.zeros(3, dtype=torch.bool)
    for t in range(1, 40):
        out = queue.step(torch.full((3, 2), float(t)), succeed=never if t < 20 else None)
        idle = ~out.delivered
        assert (out.payload[idle] == 0).all() and (out.stamp[idle] == -1).all()
        assert torch.equal(out.payload[~idle, 0], out.stamp[~idle].to(torch.float32))
    assert queue.capacity >= 16  # it grew while nothing was served


def test_wrong_payload_shape_is_refused():
    with pytest.raises(ValueError, match="payload must have shape"):
        FCFSQueue(2, (3,), 0.2, 0.3).step(torch.zeros(2, 4))


def test_partial_steps_keep_the_rates_of_the_active_envs():
    """Random partial steps over many blocks of draws: each env advances on its active slots
    only, and arrives and is served at rates p and q there (K_SE binomial sds)."""
    n, slots, p, q = 64, 600, 0.2, 0.6
    gen = torch.Generator().manual_seed(11)
    queue = FCFSQueue(n, (1,), p, q, seed=4)
    active_slots = torch.zeros(n, dtype=torch.int64)
    busy_slots = torch.zeros(n, dtype=torch.int64)  # active slots with a non-empty queue
    served = torch.zeros(n, dtype=torch.int64)
    for _ in range(slots):
        active = torch.rand(n, generator=gen) < 0.5
        before = queue.arrivals.clone()
        waiting = queue.length.clone()
        out = queue.step(torch.zeros(n, 1), active=active)
        assert not bool(out.delivered[~active].any())
        busy = active & ((waiting > 0) | (queue.arrivals > before))
        active_slots += active
        busy_slots += busy
        served += out.delivered
    assert torch.equal(queue.slot, active_slots)
    trials, hits = int(active_slots.sum()), int(queue.arrivals.sum())
    assert abs(hits - trials * p) < K_SE * math.sqrt(trials * p * (1 - p))
    trials, hits = int(busy_slots.sum()), int(served.sum())
    assert abs(hits - trials * q) < K_SE * math.sqrt(trials * q * (1 - q))


def test_inactive_envs_do_not_advance():
    queue = FCFSQueue(2, (1,), 1.0, 1.0, allow_unstable=True)
    out = queue.step(torch.ones(2, 1), active=torch.tensor([True, False]))
    assert queue.slot.tolist() == [1, 0] and out.delivered.tolist() == [True, False]
    assert queue.arrivals.tolist() == [1, 0]
