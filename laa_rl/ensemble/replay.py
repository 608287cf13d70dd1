"""One replay memory for K models: model k's experiences in row k, sampled per model.

:class:`StackedReplay` keeps a ``[K, capacity]`` tensordict written round-robin, as
TorchRL's ``LazyTensorStorage`` with its ``RoundRobinWriter`` writes one model's buffer
(every model stores the same number of experiences per chunk, so one cursor serves all).
A mini-batch is drawn for each model from that model's own ``torch.Generator`` with
``torch.randint(0, len, (batch_size,))``, the call TorchRL's ``RandomSampler`` makes on
torch's global stream, so model k draws the indices a lone run of it draws.

:meth:`StackedReplay.member_state_dict` gives model k's buffer as the ``state_dict`` of the
``TensorDictReplayBuffer`` a lone run keeps (:func:`laa_rl.factories.make_replay_buffer`),
and :meth:`StackedReplay.load_member` reads one back: checkpoints are interchangeable.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from laa_rl.factories import make_replay_buffer

#: the key TorchRL's ``TensorDictReplayBuffer`` adds to what it stores (the write index)
INDEX_KEY = "index"


class StackedReplay:
    """K replay buffers of ``capacity`` experiences each, written and sampled together.

    The floating-point fields (what the loss reads) are packed side by side in one
    ``[K, capacity, F]`` tensor, so a sample is one gather of whole rows (one cache line
    each, not one per field); the others (``is_init``, ``traj``) are kept apart and only
    read back for a lone run's buffer.
    """

    def __init__(self, num_models: int, capacity: int, device: torch.device | str = "cpu"):
        if capacity < 1:
            raise ValueError(f"train.buffer_size={capacity} must be >= 1")
        self.num_models = int(num_models)
        self.capacity = int(capacity)
        self.device = torch.device(device)
        self.packed: torch.Tensor | None = None  # [K, capacity, F] float fields
        self.fields: list[tuple[str, tuple[int, ...]]] = []  # (name, shape) in packing order
        self.other: TensorDictBase | None = None  # [K, capacity] non-float fields
        self.cursor = 0  # next cell written
        self.write_count = 0  # experiences written per model, ever
        self.length = 0  # experiences held per model

    def __len__(self) -> int:
        return self.length

    def _allocate(self, like: TensorDictBase) -> None:
        k, c = self.num_models, self.capacity
        floats = {n: v for n, v in like.items() if v.is_floating_point()}
        self.fields = [(n, tuple(v.shape[2:])) for n, v in sorted(floats.items())]
        width = sum(math.prod(shape) for _, shape in self.fields)
        dtype = next(iter(floats.values())).dtype
        self.packed = torch.zeros(k, c, width, dtype=dtype, device=self.device)
        self.other = TensorDict(
            {n: torch.zeros(k, c, *v.shape[2:], dtype=v.dtype, device=self.device)
             for n, v in like.items() if not v.is_floating_point()},
            batch_size=[k, c],
        )  # fmt: skip

    def _pack(self, data: TensorDictBase) -> torch.Tensor:
        lead = data.batch_size
        parts = [data.get(n).reshape(*lead, -1) for n, _ in self.fields]
        return torch.cat(parts, dim=-1).to(self.device)

    def _unpack(self, packed: torch.Tensor) -> TensorDict:
        lead, out, start = packed.shape[:-1], {}, 0
        for name, shape in self.fields:
            width = math.prod(shape)
            out[name] = packed[..., start : start + width].reshape(*lead, *shape)
            start += width
        return TensorDict(out, batch_size=lead)

    def extend(self, data: TensorDictBase) -> None:
        """Append ``data`` ``[K, M]`` (model k's M new experiences in row k)."""
        if data.batch_size[0] != self.num_models:
            raise ValueError(
                f"expected {self.num_models} rows (one a model), got {data.batch_size}"
            )
        if self.packed is None:
            self._allocate(data)
        m = data.batch_size[1]
        cells = (self.cursor + torch.arange(m, device=self.device)) % self.capacity
        self.packed[:, cells] = self._pack(data)
        self.other[:, cells] = data.select(*self.other.keys()).to(self.device)
        self.cursor = (self.cursor + m) % self.capacity
        self.write_count += m
        self.length = min(self.length + m, self.capacity)

    def sample_indices(
        self, generators: Sequence[torch.Generator], batch_size: int
    ) -> torch.Tensor:
        """``[K, batch_size]`` cells, row k drawn from ``generators[k]``."""
        rows = [torch.randint(0, self.length, (batch_size,), generator=g) for g in generators]
        return torch.stack(rows).to(self.device)

    def gather(self, cells: torch.Tensor) -> TensorDictBase:
        """The floating-point fields at ``cells`` ``[K, B]``, model k's from row k."""
        flat = self.packed.reshape(-1, self.packed.shape[-1])
        rows = torch.arange(self.num_models, device=self.device).unsqueeze(-1) * self.capacity
        picked = flat.index_select(0, (rows + cells).reshape(-1))  # a third of flat[...]'s time
        return self._unpack(picked.reshape(*cells.shape, -1))

    def member_data(self, k: int) -> TensorDict:
        """Model ``k``'s stored experiences (every field), oldest cell first."""
        data = self._unpack(self.packed[k, : self.length])
        data.update(self.other[k, : self.length])
        return data

    # --- a lone run's buffer ---------------------------------------------------------------
    def member_state_dict(self, k: int, tcfg: Mapping) -> dict:
        """Model ``k``'s buffer as the ``state_dict`` of a lone run's replay buffer."""
        buffer = make_replay_buffer(tcfg)
        if self.length:
            buffer.extend(self.member_data(k).to("cpu").clone())
        state = buffer.state_dict()
        state["_writer"]["_cursor"] = self.cursor
        state["_writer"]["_write_count"] = self.write_count
        return state

    def load_member(self, k: int, state: Mapping, tcfg: Mapping) -> None:
        """Fill row ``k`` from a lone run's buffer ``state_dict`` (all rows must agree on
        the counts: the models of an ensemble store in lockstep)."""
        buffer = make_replay_buffer(tcfg)
        buffer.load_state_dict(state)
        length = len(buffer)
        cursor = int(state["_writer"]["_cursor"])
        write_count = int(state["_writer"]["_write_count"])
        if k and (length, cursor, write_count) != (self.length, self.cursor, self.write_count):
            raise ValueError(
                f"model {k}'s replay buffer holds {length} experiences (cursor {cursor}), "
                f"model 0's {self.length} (cursor {self.cursor}): not written in lockstep"
            )
        if not length:
            return
        stored = buffer.storage[:length].exclude(INDEX_KEY)
        if self.packed is None:
            self._allocate(stored.unsqueeze(0).expand(self.num_models, length))
        self.packed[k, :length] = self._pack(stored)
        self.other[k, :length] = stored.select(*self.other.keys()).to(self.device)
        self.length, self.cursor, self.write_count = length, cursor, write_count


class StateDictOf:
    """An object whose ``state_dict()`` is a given dict (what ``make_payload`` reads)."""

    def __init__(self, state: dict) -> None:
        self.state = state

    def state_dict(self) -> dict:
        return self.state
