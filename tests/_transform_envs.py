"""The stand-in env and the stacks the transform tests share.

``ClockEnv`` names its own generation slot in its measurement (so a received one can be
checked against its stamp); ``clock_stack`` puts NetworkTransform, AgeTransform and
InitTracker on it; ``pair`` is the two transforms on one key, for any env.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv

from laa_rl.transforms import AgeTransform, NetworkTransform


class ClockEnv(EnvBase):
    """Stand-in system whose measurement names its own generation slot.

    ``y(t) = [t, -t, u(t-1)]`` with ``t`` the slots since the env's reset, so the state part
    (``target_dim = 2``) of any received measurement must equal its stamp. ``horizon``
    (``[*B]`` ints) terminates env ``i`` at ``t = horizon[i]``, for natural partial resets.
    """

    batch_locked = True
    target_dim = 2

    def __init__(self, batch_size=(4,), horizon: torch.Tensor | None = None):
        super().__init__(batch_size=torch.Size(batch_size))
        b = self.batch_size
        self.observation_spec = Composite(measurement=Unbounded((*b, 3)), shape=b)
        self.action_spec = Bounded(-1.0, 1.0, (*b, 1))
        self.reward_spec = Unbounded((*b, 1))
        self.t = torch.zeros((*b, 1))
        self.last_u = torch.zeros((*b, 1))
        self.horizon = None if horizon is None else horizon.reshape(*b, 1).float()
        self.poison = False

    def _out(self, done: torch.Tensor, reward: bool) -> TensorDict:
        measurement = torch.cat([self.t, -self.t, self.last_u], -1)
        if self.poison:
            measurement[..., 0] = float("nan")
        out = {"measurement": measurement, "done": done, "terminated": done.clone()}
        if reward:
            out["reward"] = torch.zeros_like(self.t)
        return TensorDict(out, batch_size=self.batch_size)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDict:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            self.t, self.last_u = torch.zeros_like(self.t), torch.zeros_like(self.last_u)
        else:
            keep = ~reset.reshape(self.t.shape)
            self.t, self.last_u = self.t * keep, self.last_u * keep
        return self._out(torch.zeros(self.t.shape, dtype=torch.bool), reward=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        self.t = self.t + 1
        self.last_u = tensordict.get("action").clone()
        done = torch.zeros(self.t.shape, dtype=torch.bool)
        if self.horizon is not None:
            done = self.t >= self.horizon
        return self._out(done, reward=True)

    def _set_seed(self, seed: int | None) -> None:
        pass


def clock_stack(n=4, p=0.3, q=0.5, *, seed=0, horizon=None, network=None, age=None):
    network = {"seed": seed, "diagnostics": True, **(network or {})}
    age = {"seed": seed + 1, **(age or {})}
    return TransformedEnv(
        ClockEnv((n,), horizon=horizon),
        Compose(NetworkTransform(p, q, **network), AgeTransform(**age), InitTracker()),
    )


def td_equal(a: TensorDictBase, b: TensorDictBase) -> bool:
    """Same keys, and every entry equal."""
    keys_a, keys_b = set(a.keys(True, True)), set(b.keys(True, True))
    return keys_a == keys_b and all(torch.equal(a[k], b[k]) for k in keys_a)


def policy(td: TensorDictBase) -> TensorDictBase:
    """A deterministic control that changes every slot (so u(t-1) is recognisable)."""
    return td.set("action", torch.sin(td.get("measurement")[..., :1] + 0.5))


def pair(
    key="observation", p=0.3, q=0.5, seed: int | None = 0, mode: str = "fixed", **age
) -> Compose:
    """NetworkTransform + AgeTransform on ``key`` (seeds ``seed``, ``seed + 1``)."""
    return Compose(
        NetworkTransform(p, q, in_keys=[key], seed=seed, mode=mode),
        AgeTransform(in_keys=[key], seed=None if seed is None else seed + 1, **age),
    )
