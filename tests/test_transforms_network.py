"""NetworkTransform, the channel that delivers the measurements: TorchRL's transform
contract, reset and step, partial resets and steps, the rates, bad inputs (a class each).
Its outputs, specs and seeds alone are also in ``test_network_transform.py``.

The map of all the transform tests: ``_transform_contract.py``.
"""

from __future__ import annotations

import pytest
import torch
from _counter_env import AutoResetCounter
from _transform_contract import ContractBase, network
from _transform_envs import clock_stack, pair, policy
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import step_mdp

from laa_rl.envs import make_env
from laa_rl.network import FCFSQueue, average_age
from laa_rl.systems import LinearVehicleEnv
from laa_rl.transforms import AgeTransform, NetworkTransform


class TestNetworkTransformContract(ContractBase):
    """TorchRL's transform contract on NetworkTransform alone."""

    make = staticmethod(network)


class TestNetworkResetAndStep:
    """The received measurement is the one generated at its stamp."""

    def test_received_measurement_is_the_one_generated_at_its_stamp(self):
        env = clock_stack(n=16, p=0.3, q=0.5)
        td0 = env.reset()
        assert (td0["age"] == 0).all() and (td0["received_stamp"] == 0).all()
        assert torch.equal(td0["received_measurement"], td0["measurement"])
        assert not td0["received"].any() and (td0["slot"] == 0).all()
        rollout = env.rollout(300, policy, tensordict=td0, auto_reset=False)
        nxt = rollout["next"]
        y_tilde, stamp, slot = nxt["received_measurement"], nxt["received_stamp"], nxt["slot"]
        assert torch.equal(y_tilde[..., 0], stamp[..., 0].float())  # y~ = y(U): its own stamp
        assert torch.equal(y_tilde[..., 1], -stamp[..., 0].float())
        assert torch.equal(nxt["age"], (slot - stamp).float())
        received = nxt["received"][..., 0]
        assert torch.equal(received, nxt["delivered"][..., 0])  # FCFS: every delivery is fresher
        age = nxt["age"][..., 0]
        previous = torch.cat([torch.zeros(16, 1), age[:, :-1]], 1)
        assert torch.equal(age[~received], previous[~received] + 1)  # held: age grows by one
        delivered_age = (slot[..., 0] - nxt["delivered_stamp"][..., 0]).float()
        assert torch.equal(age[received], delivered_age[received])
        assert received.any() and (nxt["queue_length"] > 0).any()
        # the control part travels in the same packet: u(U - 1)
        assert torch.equal(stamp[..., 1], stamp[..., 0])

    def test_p_one_q_one_gives_fresh_measurements(self):
        env = clock_stack(n=3, p=1.0, q=1.0, network={"allow_unstable": True})
        rollout = env.rollout(10, policy)
        assert (rollout["next", "age"] == 0).all()
        assert torch.equal(rollout["next", "received_measurement"], rollout["next", "measurement"])


class TestNetworkPartialResetAndStep:
    """Partial resets (asked, by done, native auto-resets) and partial steps touch
    only the envs they name."""

    def test_partial_reset_touches_only_reset_envs(self):
        env = clock_stack(n=6, p=0.4, q=0.45)
        td = env.rollout(40, policy, return_contiguous=True)[..., -1]
        td = step_mdp(td)
        before = td.clone()
        mask = torch.tensor([True, False, False, True, False, False])
        td.set("_reset", mask.unsqueeze(-1))
        td = env.reset(td)
        keep = ~mask
        for key in before.keys(True, True):
            assert torch.equal(td[key][keep], before[key][keep]), key
        assert (td["slot"][mask] == 0).all() and (td["age"][mask] == 0).all()
        assert (td["queue_length"][mask] == 0).all() and td["is_init"][mask].all()
        assert torch.equal(td["received_measurement"][mask], td["measurement"][mask])
        td = env.step(policy(td))["next"]
        assert torch.equal(td["slot"][keep], before["slot"][keep] + 1)
        assert (td["slot"][mask] == 1).all()

    def test_done_triggers_partial_reset_through_step_and_maybe_reset(self):
        horizon = torch.tensor([3, 5, 7, 1000])
        env = clock_stack(n=4, p=0.5, q=0.6, horizon=horizon)
        rollout = env.rollout(20, policy, break_when_any_done=False)
        slot = rollout["next", "slot"][..., 0]
        for i, h in enumerate(horizon.tolist()):
            expected = torch.arange(20) % h + 1
            assert torch.equal(slot[i], expected), i
        stamp = rollout["next", "received_stamp"][..., 0].float()
        assert torch.equal(rollout["next", "received_measurement"][..., 0], stamp)
        assert (rollout["next", "received_stamp"][..., 0] <= slot).all()

    def test_native_auto_reset_restarts_the_queue_and_the_age_of_the_reset_envs(self):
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

    def test_partial_step_advances_only_named_envs(self):
        env = clock_stack(n=3, p=1.0, q=1.0, network={"allow_unstable": True})
        td = env.reset()
        td = policy(td)
        td.set("_step", torch.tensor([True, False, True]))
        nxt = env.step(td)["next"]
        assert nxt["slot"][:, 0].tolist() == [1, 0, 1]
        assert nxt["delivered"][:, 0].tolist() == [True, False, True]
        assert nxt["age"][1].tolist() == [0.0, 0.0]


class TestNetworkRates:
    """The rates: the long-run mean age of fixed ones, varying ones per episode."""

    def test_long_run_mean_age_through_the_torchrl_stack(self):
        settings = [(0.3, 0.5), (0.1, 0.3)]
        n_per = 256
        p = torch.tensor([s[0] for s in settings]).repeat_interleave(n_per)
        q = torch.tensor([s[1] for s in settings]).repeat_interleave(n_per)
        env = clock_stack(
            n=len(p), p=p, q=q, seed=11, network={"check_finite": False}, age={"noisy_age": False}
        )
        td = env.reset()
        td.set("action", torch.zeros(len(p), 1))
        total, warmup, slots = torch.zeros(len(p), dtype=torch.float64), 300, 3000
        for t in range(warmup + slots):
            td = step_mdp(env.step(td), keep_other=True, exclude_action=False)
            if t >= warmup:
                total += td["age"][:, 0]
        for k, (pk, qk) in enumerate(settings):
            mean = float(total[k * n_per : (k + 1) * n_per].mean()) / slots
            assert mean == pytest.approx(average_age(pk, qk), rel=0.02), (pk, qk)

    def test_varying_network_is_constant_per_episode_and_redrawn_at_reset(self):
        horizon = torch.full((256,), 10)
        env = clock_stack(n=256, network={"mode": "varying"}, horizon=horizon)
        rollout = env.rollout(25, policy, break_when_any_done=False)
        p, q = rollout["next", "network_p"][..., 0], rollout["next", "network_q"][..., 0]
        assert (q >= 1e-2).all() and (q < 1).all() and (p >= 1e-3).all() and (p < q).all()
        for episode in (slice(0, 9), slice(10, 19)):
            assert (p[:, episode] == p[:, episode.start : episode.start + 1]).all()
        assert (q[:, 0] != q[:, 10]).all() and (p[:, 10] != p[:, 20]).all()


class TestNetworkBadInputs:
    """Bad arguments and bad measurements are refused, naming the value."""

    def test_bad_arguments_raise(self):
        with pytest.raises(ValueError, match="in_keys takes exactly one key"):
            NetworkTransform(0.1, 0.3, in_keys=["a", "b"])
        with pytest.raises(ValueError, match=r"p must lie in \(0, 1\]"):
            NetworkTransform(1.5, 0.3)
        with pytest.raises(ValueError, match="unstable"):
            NetworkTransform(0.3, 0.3)
        with pytest.raises(ValueError, match=r"mode=.other. is not one of"):
            NetworkTransform(0.1, 0.3, mode="other")
        with pytest.raises(ValueError, match="same number of entries"):
            NetworkTransform(torch.full((3,), 0.1), torch.full((2,), 0.3))
        with pytest.raises(ValueError, match="target_dim must be"):
            AgeTransform(target_dim=-1)

    @pytest.mark.parametrize("where", ["p", "q"])
    def test_a_bool_probability_is_refused(self, where):
        kwargs = {"p": 0.1, "q": 0.3, where: True}
        with pytest.raises(ValueError, match="must be a number in .*got the bool True"):
            NetworkTransform(**kwargs)
        with pytest.raises(ValueError, match="got the bool True"):
            FCFSQueue(2, (1,), **kwargs)
        with pytest.raises(ValueError, match="got the bool"):
            NetworkTransform(torch.tensor([True, True]), 0.3)
        network = {"mode": "fixed", "p": 0.1, "q": 0.3, where: True}
        with pytest.raises(ValueError, match="got the bool True"):
            make_env({"name": "linear_vehicle"}, network)

    def test_per_env_p_must_match_the_batch(self):
        env = clock_stack(n=4, p=torch.full((3,), 0.1), q=0.3)
        with pytest.raises(ValueError, match="per-env p/q have 3 entries but the env batch"):
            env.reset()

    def test_nan_measurement_reaching_the_network_raises(self):
        env = clock_stack(n=2)
        td = env.reset()
        env.base_env.poison = True
        with pytest.raises(ValueError, match="non-finite"):
            env.rand_step(td)
        fast = clock_stack(n=2, network={"check_finite": False})
        td = fast.reset()
        fast.base_env.poison = True
        fast.rand_step(td)  # switched off: no check

    def test_nan_in_the_reset_measurement_is_refused(self):
        class NaNAtReset(LinearVehicleEnv):
            def _reset(self, tensordict=None, **kwargs):
                out = super()._reset(tensordict, **kwargs)
                out["measurement"][0, 1] = float("nan")
                return out

        env = TransformedEnv(
            NaNAtReset(batch_size=(2,)), Compose(NetworkTransform(), AgeTransform())
        )
        with pytest.raises(ValueError, match=r"non-finite \(NaN/inf\) measurement y\(0\)"):
            env.reset()

    def test_forward_is_not_supported(self):
        with pytest.raises(NotImplementedError, match="stateful"):
            NetworkTransform()(TensorDict({}, []))
