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

from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from laa_rl.factories import make_replay_buffer

#: the key TorchRL's ``TensorDictReplayBuffer`` adds to what it stores (the write index)
INDEX_KEY = "index"


class StackedReplay:
    """K replay buffers of ``capacity`` experiences each, written and sampled together."""

    def __init__(self, num_models: int, capacity: int, device: torch.device | str = "cpu"):
        if capacity < 1:
            raise ValueError(f"train.buffer_size={capacity} must be >= 1")
        self.num_models = int(num_models)
        self.capacity = int(capacity)
        self.device = torch.device(device)
        self.data: TensorDictBase | None = None
        self.cursor = 0  # next cell written
        self.write_count = 0  # experiences written per model, ever
        self.length = 0  # experiences held per model

    def __len__(self) -> int:
        return self.length

    def _allocate(self, like: TensorDictBase) -> None:
        row = like[:, 0]
        self.data = TensorDict(
            {
                k: torch.zeros(
                    self.num_models, self.capacity, *v.shape[1:], dtype=v.dtype, device=self.device
                )
                for k, v in row.items(include_nested=True, leaves_only=True)
            },
            batch_size=[self.num_models, self.capacity],
        )

    def extend(self, data: TensorDictBase) -> None:
        """Append ``data`` ``[K, M]`` (model k's M new experiences in row k)."""
        if data.batch_size[0] != self.num_models:
            raise ValueError(
                f"expected {self.num_models} rows (one per model), got {data.batch_size}"
            )
        if self.data is None:
            self._allocate(data)
        m = data.batch_size[1]
        cells = (self.cursor + torch.arange(m, device=self.device)) % self.capacity
        self.data[:, cells] = data.to(self.device)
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
        """The experiences at ``cells`` ``[K, B]``, model k's from row k: ``[K, B]``."""
        rows = torch.arange(self.num_models, device=self.device).unsqueeze(-1)
        return self.data[rows, cells]

    # --- a lone run's buffer ---------------------------------------------------------------
    def member_state_dict(self, k: int, tcfg: Mapping) -> dict:
        """Model ``k``'s buffer as the ``state_dict`` of a lone run's replay buffer."""
        buffer = make_replay_buffer(tcfg)
        if self.length:
            buffer.extend(self.data[k, : self.length].to("cpu").clone())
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
        if self.data is None:
            self._allocate(stored.unsqueeze(0).expand(self.num_models, length))
        self.data[k, :length] = stored.to(self.device)
        self.length, self.cursor, self.write_count = length, cursor, write_count


class StateDictOf:
    """An object whose ``state_dict()`` is a given dict (what ``make_payload`` reads)."""

    def __init__(self, state: dict) -> None:
        self.state = state

    def state_dict(self) -> dict:
        return self.state
