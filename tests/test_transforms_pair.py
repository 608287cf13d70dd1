"""NetworkTransform + AgeTransform stacked, as a TorchRL user meets them:
``check_env_specs`` in every mode, foreign and batched envs, payloads, clone / state_dict
/ to, seeding through seeds, set_seed and collectors, wrong stacks (a class each).

The map of all the transform tests: ``_transform_contract.py``.
"""

from __future__ import annotations

import contextlib
import io
import multiprocessing
from collections.abc import Iterator

import pytest
import torch
from _transform_envs import ClockEnv, clock_stack, pair, policy, td_equal
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.envs import (
    CatTensors,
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

from laa_rl.envs import NetworkedEnv
from laa_rl.systems import LinearVehicleEnv
from laa_rl.transforms import AgeTransform, NetworkTransform
from laa_rl.transforms._common import MissingKeyError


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


class TestPairSpecs:
    """check_env_specs on the stand-in env, every mode."""

    @pytest.mark.parametrize("mode", ["fixed", "varying"])
    @pytest.mark.parametrize("known_control", [False, True])
    @pytest.mark.parametrize("noisy_age", [False, True])
    def test_check_env_specs_stand_in(self, mode, known_control, noisy_age):
        env = clock_stack(
            network={"mode": mode}, age={"known_control": known_control, "noisy_age": noisy_age}
        )
        check_env_specs(env)
        td = env.rollout(3)
        assert ("noisy_age" in td) == noisy_age
        assert td["next", "age"].shape == (4, 3, 2) and td["next", "received_stamp"].shape == (
            4,
            3,
            2,
        )
        assert (
            td["next", "slot"].dtype == torch.int64 and td["next", "delivered"].dtype == torch.bool
        )


class TestPairForeignAndBatchedEnvs:
    """TorchRL's and gymnasium's envs, batch-unlocked, 2-d batches, behind batched envs."""

    def test_batch_unlocked_torchrl_pendulum(self):
        """PendulumEnv gets its batch at reset; its (theta, theta_dot) is the measurement."""
        env = TransformedEnv(
            PendulumEnv(),
            Compose(
                UnsqueezeTransform(-1, in_keys=["th", "thdot"], out_keys=["th1", "thdot1"]),
                CatTensors(["th1", "thdot1"], "observation"),
                NetworkTransform(0.3, 0.5, in_keys=["observation"], seed=0),
                AgeTransform("observation", seed=1),
            ),
        )
        base = env.base_env
        td = env.reset(base.gen_params(batch_size=[8]))
        assert td["age"].shape == (8, 2) and (td["age"] == 0).all()
        assert torch.equal(td["received_measurement"], td["observation"])
        rollout = env.rollout(30, tensordict=td, auto_reset=False)
        nxt = rollout["next"]
        assert torch.equal(nxt["slot"][:, -1, 0], torch.full((8,), 30))
        assert torch.equal(
            nxt["age"][..., 0], (nxt["slot"] - nxt["received_stamp"])[..., 0].float()
        )

    def test_two_dimensional_batch(self):
        env = TransformedEnv(
            ClockEnv((2, 3)), Compose(NetworkTransform(0.3, 0.5, seed=0), AgeTransform(seed=0))
        )
        check_env_specs(env)
        rollout = env.rollout(20)
        assert rollout["next", "age"].shape == (2, 3, 20, 2)
        stamp = rollout["next", "received_stamp"][..., 0].float()
        assert torch.equal(rollout["next", "received_measurement"][..., 0], stamp)

    def test_pair_outside_a_serial_env_of_gym_cartpole(self):
        env = TransformedEnv(SerialEnv(2, lambda: GymEnv("CartPole-v1")), pair())
        assert env.observation_spec["age"].shape == (2, 2)  # the spec of a batched env resolves
        check_env_specs(env)
        rollout = env.rollout(40, break_when_any_done=False)
        assert rollout["next", "received_measurement"].shape == (2, 40, 4)
        # no target_dim behind a batched env: the whole observation is the state group
        assert torch.equal(rollout["next", "age"][..., 0], rollout["next", "age"][..., 1])
        env.close()

    def test_pair_outside_a_started_serial_env_of_the_projects_system(self):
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

    def test_pair_outside_a_parallel_env(self):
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


class TestPairPayloads:
    """Multi-dimensional, integer and scalar observations."""

    def test_multi_dimensional_payload_keeps_its_shape_in_a_batched_env(self):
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

    def test_integer_observations_keep_their_dtype_and_get_a_float_age(self):
        env = TransformedEnv(GymEnv("FrozenLake-v1"), pair(p=0.5, q=0.6))
        check_env_specs(env)
        rollout = env.rollout(30, break_when_any_done=False)
        nxt = rollout["next"]
        assert nxt["received_measurement"].dtype == torch.int64
        assert nxt["age"].dtype == torch.float32 and nxt["noisy_age"].dtype == torch.float32
        assert nxt["delivered"].any()
        check_received_is_generated_at_stamp(rollout.unsqueeze(0), "observation")

    def test_scalar_observation_key_of_torchrl_pendulum(self):
        env = TransformedEnv(PendulumEnv(), pair("th"))
        td = env.reset(PendulumEnv.gen_params(batch_size=[4]))
        assert td["received_measurement"].shape == (4,) and td["age"].shape == (4, 2)
        rollout = env.rollout(40, tensordict=td, auto_reset=False)
        assert rollout["next", "received_measurement"].shape == (4, 40)
        check_received_is_generated_at_stamp(rollout, "th")


class TestPairCloneStateDictTo:
    """clone, state_dict (a collector's too) and to."""

    def test_clone_gives_an_independent_queue_and_generator(self):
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
    def test_state_dict_restores_the_queue_and_the_noise_exactly(self, mode):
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

    def test_a_collectors_state_dict_loads_with_a_plain_torch_load(self):
        """TorchRL's Collector.state_dict() holds the env's (with both transforms): saved with
        torch.save, it loads with torch.load's default weights_only=True into a new env."""
        env = TransformedEnv(GymEnv("Pendulum-v1"), pair())
        collector = Collector(
            env, RandomPolicy(env.action_spec), frames_per_batch=20, total_frames=20
        )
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

    def test_to_keeps_the_queue(self):
        env = TransformedEnv(GymEnv("CartPole-v1"), pair())
        env.rollout(5, break_when_any_done=False)
        queue = env.transform[0].queue
        env.transform.to("cpu")
        assert env.transform[0].queue is queue and int(queue.slot[0]) == 5


def _collect(env, frames=60) -> TensorDictBase:
    collector = Collector(
        env, RandomPolicy(env.action_spec), frames_per_batch=frames, total_frames=frames
    )
    collector.set_seed(0)
    data = next(iter(collector))
    collector.shutdown()
    return data


def _unseeded_pendulum() -> TransformedEnv:
    return TransformedEnv(GymEnv("Pendulum-v1"), pair(seed=None))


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


def _seeded_networked_pendulum() -> NetworkedEnv:
    return NetworkedEnv(GymEnv("Pendulum-v1"), pair(seed=0))  # the same seeds in each worker


class TestPairSeeding:
    """Seeds, set_seed, torch.manual_seed, batched envs' and collectors' workers."""

    def test_same_seed_same_trajectory_different_seed_differs(self):
        def run(seed):
            return clock_stack(n=8, seed=seed).rollout(50, policy)

        assert td_equal(run(1), run(1))
        different = run(2)
        assert not torch.equal(run(1)["next", "delivered"], different["next", "delivered"])
        assert not torch.equal(run(1)["next", "noisy_age"], different["next", "noisy_age"])

    def test_set_seed_on_transforms_replays(self):
        env = clock_stack(n=8, seed=0)
        first = env.rollout(30, policy)
        for transform in env.transform:
            if hasattr(transform, "set_seed"):
                transform.set_seed(0 if isinstance(transform, NetworkTransform) else 1)
        assert td_equal(env.rollout(30, policy), first)

    def test_manual_seed_and_collector_set_seed_reproduce_a_used_env(self):
        env = TransformedEnv(GymEnv("Pendulum-v1"), pair(seed=None))
        runs = []
        for warmup in (3, 11):  # the env was used before, by different amounts
            env.rollout(warmup)
            torch.manual_seed(0)
            runs.append(_collect(env))
        for key in ("delivered", "delivered_stamp", "noisy_age"):
            assert torch.equal(runs[0]["next", key], runs[1]["next", key]), key
        assert runs[0]["next", "delivered"].any()

    def test_parallel_env_workers_seeded_by_set_seed_draw_their_own_packets(self):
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

    @pytest.mark.parametrize(
        ("collector_name", "method"),
        [
            ("Collector", "fork"),
            ("Collector", "spawn"),
            ("MultiSyncCollector", "fork"),
            ("MultiAsyncCollector", "fork"),
        ],
        ids=[
            "Collector-ParallelEnv-fork",
            "Collector-ParallelEnv-spawn",
            "MultiSync",
            "MultiAsync",
        ],
    )
    def test_collectors_give_each_worker_its_packets_and_the_seed_reproduces(
        self, collector_name, method
    ):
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

    def test_torch_manual_seed_after_the_collector_is_built_reproduces(self):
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

    def test_networked_env_collector_set_seed_alone_reproduces(self):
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

    def test_multi_sync_collector_reseeds_networked_envs_per_worker(self):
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


class TestPairWrongUse:
    """Wrong stacks, nested reset keys and a step before reset are refused."""

    @pytest.mark.parametrize(
        ("transforms", "missing", "advice"),
        [
            (
                lambda: [
                    AgeTransform(in_keys="observation"),
                    NetworkTransform(in_keys="observation"),
                ],
                "'slot'",
                "put NetworkTransform before AgeTransform",
            ),
            (
                lambda: [
                    NetworkTransform(in_keys="observaton"),
                    AgeTransform(in_keys="observation"),
                ],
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
    def test_wrong_stacks_say_what_is_missing_and_what_to_do(self, transforms, missing, advice):
        env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(*transforms()))
        with pytest.raises(MissingKeyError) as error:
            env.rollout(3)
        assert missing in str(error.value) and advice in str(error.value)
        with pytest.raises(MissingKeyError) as error:  # the specs say it too
            _ = TransformedEnv(GymEnv("Pendulum-v1"), Compose(*transforms())).observation_spec
        assert missing in str(error.value) and advice in str(error.value)

    @pytest.mark.parametrize(
        ("has_root_done", "reset_key"), [(False, None), (True, ("data", "_reset"))]
    )
    def test_a_nested_reset_key_is_refused_before_any_reset(self, has_root_done, reset_key):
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

    def test_step_before_reset_raises(self):
        env = clock_stack(n=2)
        td = env.full_action_spec.rand()
        with pytest.raises((RuntimeError, KeyError)):
            env.step(td)
