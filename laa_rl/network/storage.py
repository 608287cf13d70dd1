"""The FCFS queue's packet storage: per-env rings of payloads and stamps (pure torch).

Cell-major: cell ``c`` of env ``i`` is flat row ``c * N + i``, and packet number ``k`` of
env ``i`` (its per-episode arrival count, which doubles as the ring pointer) lives in cell
``k mod capacity``. After the ``capacity * N`` ring rows come the "nothing delivered"
packet (zero payload, stamp ``-1``: a slot without delivery reads that row, so masking
happens on the ``[N]`` row indices instead of on the payloads) and, for the stamps only, a
scratch row (written by the planned slots without arrival).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from laa_rl.ring_buffer import grow_ring


def allocate_rings(
    num_envs: int,
    payload_shape: Sequence[int],
    capacity: int,
    dtype: torch.dtype,
    device: torch.device,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Empty rings ``(payloads [C * N + 1, *payload_shape], stamps int64 [C * N + 2])``."""
    rows = capacity * num_envs
    payloads = torch.zeros(rows + 1, *payload_shape, dtype=dtype, device=device)
    stamps = torch.zeros(rows + 2, dtype=torch.int64, device=device)
    stamps[rows] = -1
    return payloads, stamps


def grow_rings(
    payloads: torch.Tensor, stamps: torch.Tensor, capacity: int, oldest: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The rings re-allocated with ``capacity`` cells per env (at least the current ones).

    ``oldest`` (int64 ``[N]``) is each env's oldest packet number (its deliveries so far);
    every queued packet keeps its number, so order and content are unchanged
    (:func:`laa_rl.ring_buffer.grow_ring`).
    """
    num_envs, payload_shape = len(oldest), payloads.shape[1:]
    old_capacity = (len(payloads) - 1) // num_envs
    ring_shape = (old_capacity, num_envs)
    old_payloads = payloads[:-1].view(*ring_shape, *payload_shape)
    old_stamps = stamps[:-2].view(ring_shape)
    new_payloads, new_stamps = allocate_rings(
        num_envs, payload_shape, capacity, payloads.dtype, payloads.device
    )
    new_payloads[:-1] = grow_ring(old_payloads, capacity, oldest).flatten(0, 1)
    new_stamps[:-2] = grow_ring(old_stamps, capacity, oldest).flatten()
    return new_payloads, new_stamps


def queued_rows(env: int, first: int, last: int, capacity: int, num_envs: int) -> torch.Tensor:
    """Storage rows of env ``env``'s packets number ``first .. last - 1``."""
    return env + (torch.arange(first, last) & (capacity - 1)) * num_envs
