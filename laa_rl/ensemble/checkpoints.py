"""Each model's checkpoint in an ensemble: its slices of the stacked state (model, Adam
rows, replay row, streams) in the format of its lone run's checkpoint, and back.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from laa_rl.rng import rng_state, set_rng_state
from laa_rl.storage.checkpoint import (
    PREVIOUS_NAME,
    CheckpointError,
    apply_model,
    load_checkpoint,
    resume_checkpoint,
)
from laa_rl.train import Counters

if TYPE_CHECKING:
    from laa_rl.ensemble.trainer import Member


#: the optimizer settings that choose its implementation, not its update
IMPLEMENTATION_FLAGS = ("fused", "foreach")


def lone_optimizer_flags(optimizer: torch.optim.Optimizer) -> list[dict]:
    """Each param group's :data:`IMPLEMENTATION_FLAGS` as built (what a lone run's
    checkpoint records), before the trainer fuses the stacked optimizer."""
    return [{k: g[k] for k in IMPLEMENTATION_FLAGS if k in g} for g in optimizer.param_groups]


def member_optimizer_state(
    optimizer: torch.optim.Optimizer, k: int, lone_flags: list[dict] | None = None
) -> dict:
    """Model ``k``'s rows of the stacked Adam state, as a lone run's Adam ``state_dict``
    (its groups with ``lone_flags``: a lone run resumed from it runs its own kernel)."""
    full = optimizer.state_dict()
    state = {
        i: {name: (v if name == "step" else v[k]).detach().clone().cpu() for name, v in s.items()}
        for i, s in full["state"].items()
    }
    groups = full["param_groups"]
    if lone_flags is not None:
        groups = [{**g, **flags} for g, flags in zip(groups, lone_flags, strict=True)]
    return {"state": state, "param_groups": groups}


def member_rng(member: Member, env, policy_stream) -> dict:
    """The ``rng`` entry of model k's checkpoint: its streams as a lone run's globals."""
    rng = rng_state(member.env if member.env is not None else env)
    rng["python"], rng["numpy"] = member.python_state, member.numpy_state
    rng["torch"] = member.generator.get_state()
    if policy_stream is not None:
        rng["ensemble"] = {"controls": policy_stream.get_state()}
    return rng


def resume_points(members) -> list:
    """Each model's ``(path, checkpoint)`` at one common slot (``None``: none at all)."""
    found = [resume_checkpoint(m.run_dir) for m in members]
    rounds = [f[1]["counters"]["frames"] for f in found if f is not None]
    if not rounds or len(set(rounds)) == 1:
        return found
    target = min(rounds)
    aligned = []
    for member, point in zip(members, found, strict=True):
        if point is not None and point[1]["counters"]["frames"] != target:
            previous = member.run_dir / PREVIOUS_NAME
            ckpt = load_checkpoint(previous) if previous.is_file() else None
            if ckpt is None or ckpt["counters"]["frames"] != target:
                raise CheckpointError(
                    "the runs of this ensemble stopped at different points (frames "
                    f"{sorted(set(rounds))}) and {member.run_dir} keeps no checkpoint at "
                    f"{target} frames: train them alone"
                )
            point = (previous, ckpt)
        aligned.append(point)
    return aligned


def restore(found, members, stacked, optimizer, replay, env, policy_stream, train) -> None:
    """Load every model's checkpoint into its slot (model, Adam rows, buffer row, streams)."""
    opt_state = optimizer.state_dict()
    stacked_state: dict[int, dict[str, list]] = {}
    for k, ((path, ckpt), member) in enumerate(zip(found, members, strict=True)):
        apply_model(ckpt, path, member.cfg, member.laa)
        stacked.load_member(k, member.laa.state_dict())
        for i, s in ckpt["optimizer"]["state"].items():
            for name, v in s.items():
                stacked_state.setdefault(int(i), {}).setdefault(name, []).append(v)
        if ckpt.get("buffer") is not None:
            replay.load_member(k, ckpt["buffer"], train)
        rng = ckpt["rng"]
        member.python_state, member.numpy_state = rng["python"], rng["numpy"]
        member.generator.set_state(rng["torch"])
        member.counters = Counters(**ckpt["counters"])
        member.resumed = True
        if member.env is not None:
            member.env.reset()
            set_rng_state(rng, member.env)
    if env is not None:
        env.reset()  # builds the lazily created generators, then restore them
        set_rng_state(found[0][1]["rng"], env)
        controls = found[0][1]["rng"].get("ensemble", {}).get("controls")
        if controls is not None:
            policy_stream.set_state(controls)
    device = stacked.template.feature_scale.device
    state = {}
    for i, entries in stacked_state.items():
        state[i] = {
            name: (values[0] if name == "step" else torch.stack(values).to(device))
            for name, values in entries.items()
        }
    optimizer.load_state_dict({"state": state, "param_groups": opt_state["param_groups"]})
    for group in optimizer.param_groups:
        group.update(lr=train.lr, weight_decay=train.weight_decay)
