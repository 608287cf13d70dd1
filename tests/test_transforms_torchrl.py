"""The transforms as a TorchRL user meets them: foreign envs, batched envs, clones, state
dicts, odd payloads, wrong stacks, seeding through collectors."""

from __future__ import annotations

import contextlib
import doctest
import io
import multiprocessing
from collections.abc import Iterator

import pytest
import torch
from _counter_env import AutoResetCounter
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.envs import (
    Compose,
    GymEnv,
    ParallelEnv,
    SerialEnv,
    TransformedEnv,
    UnsqueezeTransform,
)
from torchrl.envs.custom import PendulumEnv
from torchrl.envs.utils import RandomPolicy, check_env_specs, step_mdp
from torchrl.testing.mocking_classes import NestedCountingEnv

import laa_rl.envs
import laa_rl.network.queue
import laa_rl.systems.cartpole
import laa_rl.systems.linear_vehicle
import laa_rl.transforms.age
import laa_rl.transforms.network
from laa_rl.envs import NetworkedEnv
from laa_rl.systems import LinearVehicleEnv
from laa_rl.transforms import AgeTransform, NetworkTransform
from laa_rl.transforms._common import MissingKeyError


def pair(
    key="observation", p=0.3, q=0.5, seed: int | None = 0, mode: str = "fixed", **age
) -> Compose:
    """NetworkTransform + AgeTransform on ``key`` (seeds ``seed``, ``seed + 1``)."""
    return Compose(
        NetworkTransform(p, q, in_keys=[key], seed=seed, mode=mode),
        AgeTransform(in_keys=[key], seed=None if seed is None else seed + 1, **age),
    )


def unsqueezed_pendulum(mode: str = "fixed") -> TransformedEnv:
    """TorchRL's PendulumEnv with ``th`` as a ``[*B, 1]`` vector behind the pair."""
    unsqueeze = UnsqueezeTransform(-1, in_keys=["th"], out_keys=["th_vec"])
    transforms = pair("th_vec", p=0.3, q=0.4, mode=mode)
    return TransformedEnv(PendulumEnv(), Compose(unsqueeze, *transforms))


def check_received_is_generated_at_stamp(rollout: TensorDictBase, key: str) -> None:
    """y~ after step t equals the system's own measurement ``age`` slots earlier, read off
    the recorded trajectory (the independent truth for any env): ``next[key]`` of step t for
    age 0, else ``root[key]`` of step ``t + 1 - age`` (auto-resets included: an age never
    reaches back past its episode's reset). The time dim is the last batch dim."""
    time_dim, steps = rollout.batch_dims - 1, rollout.batch_size[-1]
    nxt = rollout["next"]
    age = nxt["age"][..., 0].long()
    index = (torch.arange(steps) + 1 - age).clamp_max(steps - 1)
    root = rollout[key]
    index = index.reshape(*index.shape, *[1] * (root.ndim - index.ndim))
    earlier = root.gather(time_dim, index.expand(*age.shape, *root.shape[age.ndim :]))
    fresh = (age == 0).reshape(index.shape)
    assert torch.equal(nxt["received_measurement"], torch.where(fresh, nxt[key], earlier))
    stamp = nxt["received_stamp"][..., 0]
    assert torch.equal(nxt["age"][..., 0], (nxt["slot"][..., 0] - stamp).to(nxt["age"].dtype))


# ---------------------------------------------------------- outside a batched env
def test_pair_outside_a_serial_env_of_gym_cartpole():
    env = TransformedEnv(SerialEnv(2, lambda: GymEnv("CartPole-v1")), pair())
    assert env.observation_spec["age"].shape == (2, 2)  # the spec of a batched env resolves
    check_env_specs(env)
    rollout = env.rollout(40, break_when_any_done=False)
    assert rollout["next", "received_measurement"].shape == (2, 40, 4)
    # no target_dim behind a batched env: the whole observation is the state group
    assert torch.equal(rollout["next", "age"][..., 0], rollout["next", "age"][..., 1])
    env.close()


def test_pair_outside_a_started_serial_env_of_the_projects_system():
    """The project's env behind SerialEnv: target_dim is never asked of the workers (it was
    a TypeError); passed explicitly, it splits the measurement as the system does."""
    env = TransformedEnv(
        SerialEnv(2, lambda: LinearVehicleEnv(batch_size=(3,))),
        Compose(
            NetworkTransform(0.3, 0.5, seed=0),
            AgeTransform(target_dim=4, known_control=True, seed=1),
        ),
    )
    env.reset()  # started
    check_env_specs(env)
    nxt = env.rollout(30)["next"]
    assert nxt["age"].shape == (2, 3, 30, 2) and (nxt["age"][..., 1] == 0).all()
    assert torch.equal(nxt["received_measurement"][..., 4:], nxt["measurement"][..., 4:])
    env.close()
    default = TransformedEnv(
        SerialEnv(2, lambda: LinearVehicleEnv(batch_size=(3,))),
        Compose(NetworkTransform(0.3, 0.5, seed=0), AgeTransform(seed=1)),
    )
    default.reset()  # started: the default target_dim does not reach into the workers
    nxt = default.rollout(10)["next"]
    assert torch.equal(nxt["age"][..., 0], nxt["age"][..., 1])  # one (whole) state group
    default.close()


def test_target_dim_of_the_base_env_without_a_batched_env():
    env = TransformedEnv(LinearVehicleEnv(batch_size=(2,)), pair("measurement", known_control=True))
    nxt = env.rollout(20)["next"]  # target_dim 4 from the class: controls fresh, age 0
    assert torch.equal(nxt["received_measurement"][..., 4:], nxt["measurement"][..., 4:])
    assert (nxt["age"][..., 1] == 0).all() and (nxt["age"][..., 0] > 0).any()


def test_pair_outside_a_parallel_env():
    env = TransformedEnv(
        ParallelEnv(2, lambda: GymEnv("Pendulum-v1"), mp_start_method="fork"), pair()
    )
    try:
        assert env.observation_spec["received_measurement"].shape == (2, 3)  # not started
        rollout = env.rollout(25)
    finally:
        env.close()
    check_received_is_generated_at_stamp(rollout, "observation")
    assert rollout["next", "delivered"].any()


# ------------------------------------------------------------- clone, to, state_dict
def test_clone_gives_an_independent_queue_and_generator():
    env = TransformedEnv(GymEnv("CartPole-v1"), pair())
    td = env.rollout(5, break_when_any_done=False)
    network, age = env.transform[0], env.transform[1]
    slot_before = network.queue.slot.clone()
    other = TransformedEnv(GymEnv("CartPole-v1"), Compose(network.clone(), age.clone()))
    assert torch.equal(other.transform[0].queue.slot, slot_before)  # the state was copied
    other.reset()
    other.rollout(7)
    assert torch.equal(network.queue.slot, slot_before)  # the original did not move
    assert other.transform[0].queue is not network.queue
    assert other.transform[1].generator is not age.generator
    assert td["next", "slot"][-1].item() == 5


@pytest.mark.parametrize("mode", ["fixed", "varying"])
def test_state_dict_restores_the_queue_and_the_noise_exactly(mode):
    """Save the env's state dict mid-episode with torch.save, load it with a plain
    torch.load (weights_only=True, its default: only tensors, builtins and torch's own
    types load) into a fresh env: the next slots deliver the same packets with the same
    noisy ages as the original's."""
    env = unsqueezed_pendulum(mode)
    td = env.reset(PendulumEnv.gen_params(batch_size=[16]))
    td = step_mdp(env.rollout(20, tensordict=td, auto_reset=False)[..., -1])
    buffer = io.BytesIO()
    torch.save(env.state_dict(), buffer)
    buffer.seek(0)
    restored = unsqueezed_pendulum(mode)
    restored.load_state_dict(torch.load(buffer))
    action = torch.zeros(16, 1)
    a = env.rollout(
        15, lambda td: td.set("action", action), tensordict=td.clone(), auto_reset=False
    )
    b = restored.rollout(
        15, lambda td: td.set("action", action), tensordict=td.clone(), auto_reset=False
    )
    for key in ("slot", "delivered", "delivered_stamp", "noisy_age", "received_measurement"):
        assert torch.equal(a["next", key], b["next", key]), key


def test_a_collectors_state_dict_loads_with_a_plain_torch_load():
    """TorchRL's Collector.state_dict() holds the env's (with both transforms): saved with
    torch.save, it loads with torch.load's default weights_only=True into a new env."""
    env = TransformedEnv(GymEnv("Pendulum-v1"), pair())
    collector = Collector(env, RandomPolicy(env.action_spec), frames_per_batch=20, total_frames=20)
    next(iter(collector))
    buffer = io.BytesIO()
    torch.save(collector.state_dict(), buffer)
    collector.shutdown()
    buffer.seek(0)
    restored = TransformedEnv(GymEnv("Pendulum-v1"), pair())
    restored.load_state_dict(torch.load(buffer)["env_state_dict"])
    queue, restored_queue = env.transform[0].queue, restored.transform[0].queue
    assert int(restored_queue.slot[0]) == int(queue.slot[0]) == 20
    assert torch.equal(restored_queue.generator.get_state(), queue.generator.get_state())
    assert torch.equal(
        restored.transform[1].generator.get_state(), env.transform[1].generator.get_state()
    )


def test_to_keeps_the_queue():
    env = TransformedEnv(GymEnv("CartPole-v1"), pair())
    env.rollout(5, break_when_any_done=False)
    queue = env.transform[0].queue
    env.transform.to("cpu")
    assert env.transform[0].queue is queue and int(queue.slot[0]) == 5


# ------------------------------------------------------------ multi-dim payloads
def test_multi_dimensional_payload_keeps_its_shape_in_a_batched_env():
    env = TransformedEnv(
        SerialEnv(2, lambda: GymEnv("CartPole-v1")),
        Compose(UnsqueezeTransform(-2, in_keys=["observation"]), *pair()),
    )
    td = env.reset()
    assert td["received_measurement"].shape == (2, 1, 4)
    rollout = env.rollout(30, break_when_any_done=False)
    assert rollout["next", "received_measurement"].shape == (2, 30, 1, 4)  # was (2, 2, 4)
    assert rollout["next", "delivered_measurement"].shape == (2, 30, 1, 4)
    check_received_is_generated_at_stamp(rollout, "observation")
    env.close()


# --------------------------------------------------------- integer observations
def test_integer_observations_keep_their_dtype_and_get_a_float_age():
    env = TransformedEnv(GymEnv("FrozenLake-v1"), pair(p=0.5, q=0.6))
    check_env_specs(env)
    rollout = env.rollout(30, break_when_any_done=False)
    nxt = rollout["next"]
    assert nxt["received_measurement"].dtype == torch.int64
    assert nxt["age"].dtype == torch.float32 and nxt["noisy_age"].dtype == torch.float32
    assert nxt["delivered"].any()
    check_received_is_generated_at_stamp(rollout.unsqueeze(0), "observation")


# ------------------------------------------------------- scalar observation keys
def test_scalar_observation_key_of_torchrl_pendulum():
    env = TransformedEnv(PendulumEnv(), pair("th"))
    td = env.reset(PendulumEnv.gen_params(batch_size=[4]))
    assert td["received_measurement"].shape == (4,) and td["age"].shape == (4, 2)
    rollout = env.rollout(40, tensordict=td, auto_reset=False)
    assert rollout["next", "received_measurement"].shape == (4, 40)
    check_received_is_generated_at_stamp(rollout, "th")


def test_scalar_key_in_known_control_mode_has_an_empty_control_part():
    env = TransformedEnv(PendulumEnv(), pair("th", known_control=True))
    td = env.reset(PendulumEnv.gen_params(batch_size=[3]))
    nxt = env.rollout(20, tensordict=td, auto_reset=False)["next"]
    assert (nxt["age"][..., 1] == 0).all() and nxt["received_measurement"].shape == (3, 20)


# ---------------------------------------------------------------- wrong stacks
@pytest.mark.parametrize(
    ("transforms", "missing", "advice"),
    [
        (
            lambda: [AgeTransform(in_keys="observation"), NetworkTransform(in_keys="observation")],
            "'slot'",
            "put NetworkTransform before AgeTransform",
        ),
        (
            lambda: [NetworkTransform(in_keys="observaton"), AgeTransform(in_keys="observation")],
            "'observaton'",
            "pass in_keys=",
        ),
        (lambda: [AgeTransform(in_keys="observation")], "'slot'", "NetworkTransform before"),
        (
            lambda: [NetworkTransform(in_keys="observation"), AgeTransform()],
            "'measurement'",
            "pass in_keys=",
        ),
    ],
    ids=["wrong order", "misspelt key", "no network", "absent key"],
)
def test_wrong_stacks_say_what_is_missing_and_what_to_do(transforms, missing, advice):
    env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(*transforms()))
    with pytest.raises(MissingKeyError) as error:
        env.rollout(3)
    assert missing in str(error.value) and advice in str(error.value)
    with pytest.raises(MissingKeyError) as error:  # the specs say it too
        _ = TransformedEnv(GymEnv("Pendulum-v1"), Compose(*transforms())).observation_spec
    assert missing in str(error.value) and advice in str(error.value)


def test_stepping_a_tensordict_without_the_age_state_says_so():
    env = TransformedEnv(GymEnv("Pendulum-v1"), pair())
    td = env.reset().exclude("received_stamp")
    with pytest.raises(MissingKeyError, match="step the tensordict returned by env.reset"):
        env.rand_step(td)


# ------------------------------------------------------------- nested reset keys
@pytest.mark.parametrize(
    ("has_root_done", "reset_key"), [(False, None), (True, ("data", "_reset"))]
)
def test_a_nested_reset_key_is_refused_before_any_reset(has_root_done, reset_key):
    """TorchRL's multi-agent layout (the reset key ("data", "_reset") only, or passed for
    an env that also has a root done): an auto-reset would keep only what the reset wrote
    under "data", not the transforms' root keys, so the stack is refused, at the specs."""

    def make() -> TransformedEnv:
        key = ("data", "states")
        base = NestedCountingEnv(nest_done=True, has_root_done=has_root_done, batch_size=(2,))
        return TransformedEnv(
            base,
            Compose(
                NetworkTransform(0.5, 1.0, in_keys=[key], reset_key=reset_key),
                AgeTransform(in_keys=[key], reset_key=reset_key),
            ),
        )

    refused = r"NetworkTransform needs a reset key at the root .*got \('data', '_reset'\)"
    with pytest.raises(ValueError, match=refused):
        _ = make().observation_spec
    with pytest.raises(ValueError, match=refused):
        make().reset()


# ------------------------------------------------------------------------- seeding
def _collect(env, frames=60) -> TensorDictBase:
    collector = Collector(
        env, RandomPolicy(env.action_spec), frames_per_batch=frames, total_frames=frames
    )
    collector.set_seed(0)
    data = next(iter(collector))
    collector.shutdown()
    return data


def test_manual_seed_and_collector_set_seed_reproduce_a_used_env():
    env = TransformedEnv(GymEnv("Pendulum-v1"), pair(seed=None))
    runs = []
    for warmup in (3, 11):  # the env was used before, by different amounts
        env.rollout(warmup)
        torch.manual_seed(0)
        runs.append(_collect(env))
    for key in ("delivered", "delivered_stamp", "noisy_age"):
        assert torch.equal(runs[0]["next", key], runs[1]["next", key]), key
    assert runs[0]["next", "delivered"].any()


def _unseeded_pendulum() -> TransformedEnv:
    return TransformedEnv(GymEnv("Pendulum-v1"), pair(seed=None))


def test_parallel_env_workers_seeded_by_set_seed_draw_their_own_packets():
    """seed=None: TorchRL's workers call torch.manual_seed(worker seed) on set_seed, and
    the transforms re-seed from it at the next full reset."""

    def run() -> TensorDictBase:
        env = ParallelEnv(2, _unseeded_pendulum, mp_start_method="fork")
        try:
            env.set_seed(0)
            return env.rollout(60)
        finally:
            env.close()

    first = run()
    delivered = first["next", "delivered"]
    assert not torch.equal(delivered[0], delivered[1])
    assert not torch.equal(first["next", "noisy_age"][0], first["next", "noisy_age"][1])
    assert torch.equal(run()["next", "delivered"], delivered)


@contextlib.contextmanager
def start_method(method: str) -> Iterator[None]:
    """The global multiprocessing start method (how TorchRL's multiprocess collectors pick
    theirs), restored afterwards."""
    before = multiprocessing.get_start_method(allow_none=True)
    multiprocessing.set_start_method(method, force=True)
    try:
        yield
    finally:
        multiprocessing.set_start_method(before, force=True)


def _collect_from_workers(collector_name: str, method: str) -> TensorDictBase:
    """One batch ``[worker, T]`` of a collector over two workers of a plain TransformedEnv
    with ``seed=None`` transforms, after ``collector.set_seed(0)``."""
    if collector_name == "Collector":
        env = ParallelEnv(2, _unseeded_pendulum, mp_start_method=method)
        policy = RandomPolicy(env.action_spec)
        collector = Collector(env, policy, frames_per_batch=80, total_frames=80)
    else:
        policy = RandomPolicy(_unseeded_pendulum().action_spec)
        with start_method(method):
            if collector_name == "MultiSyncCollector":
                collector = MultiSyncCollector(
                    [_unseeded_pendulum] * 2,
                    policy,
                    frames_per_batch=80,
                    total_frames=80,
                    cat_results="stack",
                )
            else:
                collector = MultiAsyncCollector(
                    [_unseeded_pendulum] * 2, policy, frames_per_batch=40, total_frames=400
                )
    try:
        collector.set_seed(0)
        if collector_name != "MultiAsyncCollector":
            return next(iter(collector))
        # each worker's first batch, told apart by its trajectory ids (which worker gets
        # which ids depends on timing: the test compares the pair in either order)
        first_batches = {}
        for batch in collector:
            first_batches.setdefault(int(batch["collector", "traj_ids"][0]), batch)
            if len(first_batches) == 2:
                return torch.stack([first_batches[k] for k in sorted(first_batches)])
        raise AssertionError("a worker delivered no batch")
    finally:
        collector.shutdown()


@pytest.mark.parametrize(
    ("collector_name", "method"),
    [
        ("Collector", "fork"),
        ("Collector", "spawn"),
        ("MultiSyncCollector", "fork"),
        ("MultiAsyncCollector", "fork"),
    ],
    ids=["Collector-ParallelEnv-fork", "Collector-ParallelEnv-spawn", "MultiSync", "MultiAsync"],
)
def test_collectors_give_each_worker_its_packets_and_the_seed_reproduces(collector_name, method):
    """seed=None transforms after collector.set_seed(0), with no reset after it: every
    worker draws its own packets, and the same seed replays them. The parent runs at the
    global seed 0 too (torch.manual_seed(0), then set_seed(0): worker 0's torch seed does
    not change) and draws between the two runs."""
    torch.manual_seed(0)
    first = _collect_from_workers(collector_name, method)
    torch.rand(100)
    second = _collect_from_workers(collector_name, method)
    replays = [second["next"]]
    if collector_name == "MultiAsyncCollector":
        replays.append(second["next"].flip(0))  # the workers in the other order
    for key in ("delivered", "noisy_age"):
        data = first["next", key]
        assert data.shape[0] == 2 and data.shape[1] >= 40 and data.any()
        assert not torch.equal(data[0], data[1]), key
    keys = ("delivered", "noisy_age")
    assert any(all(torch.equal(r[k], first["next", k]) for k in keys) for r in replays)


def test_torch_manual_seed_after_the_collector_is_built_reproduces():
    """One process (TorchRL's Collector.set_seed seeds the env only): a torch.manual_seed
    with a new global seed after the collector's first reset re-seeds the seed=None
    transforms at the next slot."""
    runs = []
    for program_seed in (3, 11):  # the global RNG when each collector is built
        torch.manual_seed(program_seed)
        env = _unseeded_pendulum()
        collector = Collector(
            env, RandomPolicy(env.action_spec), frames_per_batch=60, total_frames=60
        )
        torch.manual_seed(0)
        collector.set_seed(0)
        runs.append(next(iter(collector)))
        collector.shutdown()
    for key in ("delivered", "delivered_stamp", "noisy_age"):
        assert torch.equal(runs[0]["next", key], runs[1]["next", key]), key
    assert runs[0]["next", "delivered"].any()


def test_networked_env_collector_set_seed_alone_reproduces():
    """NetworkedEnv.set_seed reaches the transforms: collector.set_seed(0) after the
    collector's first reset replays the packets and the noisy ages, whatever the global
    RNG does."""
    runs = []
    for warmup in (3, 11):
        torch.manual_seed(warmup)
        env = NetworkedEnv(GymEnv("Pendulum-v1"), pair(seed=None))
        env.rollout(warmup)
        collector = Collector(
            env, RandomPolicy(env.action_spec), frames_per_batch=60, total_frames=60
        )
        collector.set_seed(0)
        runs.append(next(iter(collector)))
        collector.shutdown()
    for key in ("delivered", "delivered_stamp", "noisy_age"):
        assert torch.equal(runs[0]["next", key], runs[1]["next", key]), key


def _seeded_networked_pendulum() -> NetworkedEnv:
    return NetworkedEnv(GymEnv("Pendulum-v1"), pair(seed=0))  # the same seeds in each worker


def test_multi_sync_collector_reseeds_networked_envs_per_worker():
    """Fixed seeds in the factory: NetworkedEnv.set_seed (what the collector calls in each
    worker, with that worker's seed) reaches the transforms, so the workers differ."""
    env = _seeded_networked_pendulum()
    collector = MultiSyncCollector(
        [_seeded_networked_pendulum, _seeded_networked_pendulum],
        RandomPolicy(env.action_spec),
        frames_per_batch=120,
        total_frames=120,
        cat_results="stack",
    )
    try:
        collector.set_seed(0)
        data = next(iter(collector))
    finally:
        collector.shutdown()
    delivered = data["next", "delivered"]
    assert delivered.shape[0] == 2 and delivered.any()
    assert not torch.equal(delivered[0], delivered[1])


# ---------------------------------------------------------------------- doctests
DOCTESTED = [
    laa_rl.transforms.network,
    laa_rl.transforms.age,
    laa_rl.envs,
    laa_rl.systems.linear_vehicle,
    laa_rl.systems.cartpole,
    laa_rl.network.queue,
]


@pytest.mark.parametrize("module", DOCTESTED, ids=lambda module: module.__name__)
def test_docstring_examples_run(module):
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS, raise_on_error=False)
    assert result.attempted > 0 and result.failed == 0


# ------------------------------------------------------------ native auto-reset
def test_native_auto_reset_restarts_the_queue_and_the_age_of_the_reset_envs():
    env = TransformedEnv(
        AutoResetCounter(torch.tensor([4.0, 7.0, 1000.0]), entries=2), pair("measurement")
    )
    td, roots = env.reset(), []
    for _ in range(30):
        _, td = env.step_and_maybe_reset(td.set("action", torch.zeros(3, 1)))
        roots.append(td.clone())
    roots = torch.stack(roots, -1)
    slot = roots["slot"][..., 0]
    assert torch.equal(slot[0], torch.arange(1, 31) % 4)  # restarts at 0 after each episode
    assert torch.equal(slot[2], torch.arange(1, 31))
    assert (roots["age"][slot == 0] == 0).all()
    # every y~ is the measurement of its own stamp's slot, in its own episode
    stamp = roots["received_stamp"][..., 0].float()
    assert torch.equal(roots["received_measurement"][..., 0], stamp)
    assert (roots["received"] & (roots["slot"] > 0)).any()
