"""One chunk and one gradient step of an ensemble (the parts of :class:`laa_rl.ensemble.
trainer._Loop`): the collection on the shared env batch or each model's own stack, the
batched update with each model's divergence checks, the per-chunk log lines.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import step_mdp

from laa_rl.factories import make_policy, scheduled_lr, set_lr
from laa_rl.storage.checkpoint import CHECKPOINT_NAME
from laa_rl.train import DivergedError, NonFiniteLossError, experiences

if TYPE_CHECKING:
    from laa_rl.ensemble.trainer import Member


def collect_shared(online, env, td, steps, policy_stream, stacked, with_state, segments, k, n):
    """One chunk on the shared env batch; experiences ``[K, N * steps]``."""
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.set_rng_state(policy_stream.get_state())
        rollout = env.rollout(
            steps, online, tensordict=td, auto_reset=False, break_when_any_done=False
        )
        policy_stream.set_state(torch.get_rng_state())
    data = experiences(stacked.template, rollout, segments, with_state=with_state)
    data = data.reshape(k, n * steps)
    data["traj"] = (segments + torch.arange(n)).repeat_interleave(steps).expand(k, -1).clone()
    return data, step_mdp(rollout[..., -1])


def collect_separate(members, stacked, tds, steps, with_state, segments):
    """One chunk on each model's own env stack, its controls from its own stream."""
    parts, next_tds = [], []
    for k, (member, td) in enumerate(zip(members, tds, strict=True)):
        laa = stacked.to_laa(k, member.laa)
        policy = TensorDictSequential(laa, make_policy(member.cfg.get("policy"), member.env))
        with torch.no_grad(), torch.random.fork_rng(devices=[]):
            torch.set_rng_state(member.generator.get_state())
            rollout = member.env.rollout(
                steps, policy, tensordict=td, auto_reset=False, break_when_any_done=False
            )
            member.generator.set_state(torch.get_rng_state())
        parts.append(experiences(laa, rollout, segments, with_state=with_state))
        next_tds.append(step_mdp(rollout[..., -1]))
    return torch.stack(parts), next_tds


# --------------------------------------------------------------------------- updates
def _loss_check(member: Member, loss: float, update: int) -> DivergedError | None:
    """The lone run's divergence test (``divergence.loss_factor`` x the model's first
    loss, :func:`laa_rl.train.train`) for one model: its error, or None (the first loss
    is recorded)."""
    counters = member.counters
    if counters.first_loss is None:
        counters.first_loss = loss
        return None
    factor = member.loss_factor
    if factor is None or counters.first_loss <= 0 or loss <= factor * counters.first_loss:
        return None
    return DivergedError(
        f"training diverged: loss {loss:.4g} at update {update} (round {counters.round}) is "
        f"above divergence.loss_factor={factor:g} x the first update's loss "
        f"{counters.first_loss:.4g}; stopped. Last good checkpoint kept: {_last_good(member)}. "
        f"Lower train.lr (now {member.cfg.train.lr}), or clip the gradients "
        "(train.max_grad_norm)"
    )


def update(
    members,
    stacked,
    params,
    optimizer,
    replay,
    stacked_loss,
    batch_size,
    train,
    clock,
    total_updates,
    max_grad_norm,
):
    """One batched gradient step of every alive model (``stacked_loss``: ``[K, B] -> [K]``,
    :func:`laa_rl.ensemble.stacked_loss.make_stacked_loss`); returns the ``[K]`` losses."""
    cells = replay.sample_indices([m.generator for m in members], batch_size)
    losses = stacked_loss(replay.gather(cells))
    finite = torch.isfinite(losses).tolist()
    values = losses.detach().tolist()
    for k, member in enumerate(members):
        if member.alive and not finite[k]:
            member.failure = NonFiniteLossError(
                f"non-finite loss {values[k]} at update {clock.updates + 1} "
                f"(round {member.counters.round}); stopped. Last good checkpoint kept: "
                f"{_last_good(member)}"
            )
        elif member.alive:
            member.failure = _loss_check(member, values[k], clock.updates + 1)
    flags = [m.alive for m in members]
    set_lr(optimizer, scheduled_lr(train, clock.updates, total_updates))
    optimizer.zero_grad(set_to_none=True)
    if all(flags):
        losses.sum().backward()
    else:  # a stopped model's gradient is 0 (masked: a NaN in its graph would leak into it)
        alive = torch.tensor(flags, device=losses.device)
        torch.where(alive, losses, torch.zeros_like(losses)).sum().backward()
        for p in params:
            if p.grad is not None:
                p.grad.masked_fill_(~alive.view(-1, *[1] * (p.dim() - 1)), 0.0)
    for p in params:  # weight_hh is off the graph with zero LSTM state: its gradient is 0
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    if max_grad_norm is not None:
        _clip_per_model(params, float(max_grad_norm))
    optimizer.step()
    clock.updates += 1
    return losses.detach()


def _clip_per_model(params, max_norm: float) -> None:
    """``clip_grad_norm_`` of each model's own gradient (the stacked grads' row k)."""
    norms = torch.stack([p.grad.flatten(1).pow(2).sum(1) for p in params]).sum(0).sqrt()
    scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
    for p in params:
        p.grad.mul_(scale.view(-1, *[1] * (p.dim() - 1)))


def _last_good(member: Member) -> str:
    path = member.run_dir / CHECKPOINT_NAME
    return str(path) if path.is_file() else "none written yet"


def log_chunk(members, clock, chunk_losses, buffer_len) -> None:
    means = torch.stack(chunk_losses).mean(0).tolist() if chunk_losses else None
    for k, member in enumerate(members):
        if not member.alive:
            continue
        clock.to(member.counters)
        if means is None:
            continue
        member.losses.append(float(means[k]))
        if member.logger is not None:
            member.logger.log_metrics(
                {
                    "train/loss": member.losses[-1],
                    "train/updates": clock.updates,
                    "train/buffer": buffer_len,
                },
                step=clock.frames,
            )
