"""Test helpers of the online estimator: a simulated rollout and its delivered packets
replayed through :class:`laa_rl.online.OnlineEstimator`, slot by slot."""

from __future__ import annotations

import torch
from torchrl.envs.utils import RandomPolicy

from laa_rl.envs import make_env


def rollout(
    system: str,
    p: float,
    q: float,
    *,
    known_control: bool,
    envs: int,
    slots: int,
    seed: int,
    model: dict | None = None,
):
    """A ``[envs, slots]`` rollout of the full stack (true age), controls seeded;
    ``model``: the network model's config (``conf/network/model``; default the FCFS
    queue)."""
    network = {"mode": "fixed", "p": p, "q": q}
    if model is not None:
        network["model"] = model
    env = make_env(
        {"name": system},
        network,
        {"known_control": known_control},
        num_envs=envs,
        seed=seed,
    )
    torch.manual_seed(seed)
    return env.rollout(slots, RandomPolicy(env.action_spec), break_when_any_done=False)


def replay(online, td, *, known_control: bool = False) -> torch.Tensor:
    """The online estimates ``[N, T, target_dim]`` of replaying ``td``'s packets: slot 0's
    ``y~(0)`` as a packet sent and received at 0, then every delivered packet (payload,
    stamp) received in its delivery slot; an estimate at every slot (with the applied
    control ``u(t-1)``, the control part of ``y(t)``, for a known-control model)."""
    n, t_len = td.batch_size
    dt, d = online.dt, online.target_dim
    streams = torch.arange(n)
    out = torch.empty(n, t_len, d, dtype=torch.float64)
    first = td["received_measurement"][:, 0]
    online.receive(first, torch.zeros(n), streams, received_at=0.0)
    for t in range(t_len):
        delivered = td["delivered"][:, t, 0] if t > 0 else torch.zeros(n, dtype=torch.bool)
        if bool(delivered.any()):
            ids = delivered.nonzero()[:, 0]
            stamp_s = td["delivered_stamp"][ids, t, 0].double() * dt
            online.receive(td["delivered_measurement"][ids, t], stamp_s, ids, received_at=t * dt)
        control = td["measurement"][:, t, d:] if known_control else None
        out[:, t] = online.estimate(t * dt, streams, control=control).estimate
    return out
