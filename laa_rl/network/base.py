"""What every batched network simulator shares: its envs, payloads, rates and generator.

:class:`BatchedNetwork` is the base of :class:`~laa_rl.network.FCFSQueue` and of the
slot-by-slot simulators (:class:`~laa_rl.network.simulator.SlotNetwork`): ``N`` envs with a
payload shape and dtype on one device, the arrival and service probabilities ``[p; q]`` per
env (fixed, or drawn per episode: :mod:`laa_rl.network.rates`), the network's own
``torch.Generator`` (:mod:`laa_rl.network.seeding`), the check of each slot's payload, and
the state's copy, save and move. Pure torch.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import torch

from laa_rl.checks import all_finite, check_choice, check_int
from laa_rl.network.rates import check_varying_ranges, draw_varying_rates, per_env_rate
from laa_rl.network.seeding import seed_from_global_rng
from laa_rl.network.theory import check_stable

__all__ = ["MODES", "BatchedNetwork", "Delivery"]

MODES = ("fixed", "varying")


class Delivery(NamedTuple):
    """What one slot delivers, per env.

    Attributes:
        delivered: bool ``[N]``, a packet completed service in this slot.
        payload: ``[N, *payload_shape]``, its payload (zeros where nothing was delivered).
        stamp: int64 ``[N]``, its generation slot (``-1`` where nothing was delivered).
    """

    delivered: torch.Tensor
    payload: torch.Tensor
    stamp: torch.Tensor


class BatchedNetwork:
    """``N`` networks' shared settings (the module docstring).

    Args:
        num_envs: ``N``.
        payload_shape: shape of one packet's payload.
        p, q: arrival and service probabilities per slot in ``(0, 1]``, float or ``N``
            entries (fixed mode).
        mode: ``"fixed"`` or ``"varying"`` (``p``, ``q`` drawn per env at every reset).
        q_range, p_low: the varying-mode ranges (:mod:`laa_rl.network.rates`).
        stable_check: refuse ``p >= q`` (fixed mode; a buffer that can grow without bound).
        check_finite: refuse a payload holding NaN/inf (one host sync per step).
        dtype: dtype of the payload storage (``p`` and ``q`` are float32).
        device: device of every tensor and of the generator.
        seed: seed of the generator (``None``: drawn from torch's global RNG, so
            ``torch.manual_seed`` still makes runs reproducible).
    """

    def __init__(
        self,
        num_envs: int,
        payload_shape: Sequence[int],
        p: float | torch.Tensor,
        q: float | torch.Tensor,
        *,
        mode: str,
        q_range: tuple[float, float],
        p_low: float,
        stable_check: bool,
        check_finite: bool,
        dtype: torch.dtype,
        device: torch.device | str | None,
        seed: int | None,
    ) -> None:
        check_int("num_envs", num_envs, 1)
        check_choice("mode", mode, MODES)
        self.num_envs = num_envs
        self.payload_shape = torch.Size(payload_shape)
        self._batch_payload_shape = torch.Size((num_envs, *payload_shape))
        self.mode, self.check_finite, self.dtype = mode, check_finite, dtype
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self._log_q_range, self._log_p_low = check_varying_ranges(q_range, p_low)
        self.generator = torch.Generator(device=self.device)
        self.manual_seed(seed)
        if mode == "fixed":
            p = per_env_rate("p", p, num_envs, self.device)
            q = per_env_rate("q", q, num_envs, self.device)
            if stable_check:
                check_stable(p, q)
            self._pq = torch.stack([p, q])
        else:
            self._pq = torch.empty(2, num_envs, dtype=torch.float32, device=self.device)

    # ------------------------------------------------------------------ what it shows
    @property
    def p(self) -> torch.Tensor:
        """float32 ``[N]``: arrival probability per slot (this episode's, in varying mode)."""
        return self._pq[0]

    @property
    def q(self) -> torch.Tensor:
        """float32 ``[N]``: service success probability per slot (this episode's)."""
        return self._pq[1]

    @property
    def probabilities(self) -> torch.Tensor:
        """float32 ``[2, N]``: ``[p; q]`` (a new tensor at every reset; do not modify)."""
        return self._pq

    # ---------------------------------------------------------------------- seeding
    def manual_seed(self, seed: int | None) -> None:
        """Re-seed the generator (``None``: a seed from torch's global RNG); the draws still
        pending in the current block are discarded, so the stream restarts."""
        self.generator.manual_seed(seed_from_global_rng() if seed is None else int(seed))
        self._discard_block()

    def _discard_block(self) -> None:
        """Forget the random numbers drawn ahead (a subclass's block of draws)."""

    def _draw_rates(self) -> torch.Tensor:
        """``[p; q]``, ``[2, N]``: this episode's probabilities (varying mode)."""
        return draw_varying_rates(
            self.num_envs, self._log_q_range, self._log_p_low, self.generator, self.device
        )

    # ------------------------------------------------------------------------ step
    def _checked_payload(self, payload: torch.Tensor) -> torch.Tensor:
        """``payload`` in the storage dtype, after the checks of a step.

        Raises:
            ValueError: ``payload`` of the wrong shape, or (``check_finite``) non-finite.
        """
        if payload.shape != self._batch_payload_shape:
            expected = tuple(self._batch_payload_shape)
            raise ValueError(f"payload must have shape {expected}, got {tuple(payload.shape)}")
        if self.check_finite and not all_finite(payload):
            raise ValueError(
                "a non-finite (NaN/inf) measurement reached the network; check the system, "
                "or pass check_finite=False to skip this check"
            )
        return payload if payload.dtype == self.dtype else payload.to(self.dtype)

    # -------------------------------------------------------------- state management
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to rebuild the network (tensors cloned, the generator's
        state)."""
        state = {k: _clone(v) for k, v in vars(self).items() if k != "generator"}
        state["generator_state"] = self.generator.get_state()
        return state

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> BatchedNetwork:
        """The network saved by :meth:`state_dict`."""
        network = cls.__new__(cls)
        vars(network).update({k: _clone(v) for k, v in state.items() if k != "generator_state"})
        network.generator = torch.Generator(device=network.device)
        network.generator.set_state(state["generator_state"])
        return network

    def clone(self) -> BatchedNetwork:
        """An independent copy: same packets, slots, counters and generator state."""
        return type(self).from_state_dict(self.state_dict())

    def apply(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> None:
        """Apply ``fn`` to every tensor (as ``nn.Module._apply`` does for ``.to()``).

        On a new device the generator is rebuilt there, seeded from the old one (the draws
        then differ from those the old device would have made); a new float dtype of the
        payloads becomes the storage dtype.
        """
        for name, value in list(vars(self).items()):
            if isinstance(value, (torch.Tensor, dict)):
                setattr(self, name, _apply(fn, value))
        storage = vars(self).get("_empty_payload", vars(self).get("_payloads"))
        device, self.dtype = self._pq.device, storage.dtype
        if device != self.device:
            seed = seed_from_global_rng(self.generator)
            self.device, self.generator = device, torch.Generator(device=device)
            self.generator.manual_seed(seed)
            self._discard_block()


def _clone(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return value.clone()
    if isinstance(value, dict):
        return {k: _clone(v) for k, v in value.items()}
    return value


def _apply(fn: Callable[[torch.Tensor], torch.Tensor], value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return fn(value)
    return {k: fn(v) if isinstance(v, torch.Tensor) else v for k, v in value.items()}
