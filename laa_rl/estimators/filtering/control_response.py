"""The open-loop response of known controls, ``c(t) = F c(t-1) + B u(t-1)``, ``c = 0`` at
``is_init``: how the KF's ``known`` control model enters its equations.

``x - c`` is not moved by the controls, so the filter runs on it (the *base*), measures it as
``z - c(s)`` and estimates ``x(t) = base(t) + c(t)``. Over a whole sequence ``c`` is one
``addmm`` a slot (:meth:`ControlResponse.of_sequence`); the per-slot module keeps it in a
ring covering slots ``a..t`` (:meth:`ControlResponse.next_call`, :mod:`laa_rl.ring_buffer`):
module-side, not in the tensordict, so one instance serves one batch of envs, called once
per slot in order; ``is_init`` restarts an env's response.
"""

from __future__ import annotations

import torch

from laa_rl.estimators.filtering.kalman_equations import predict_mean_rows
from laa_rl.ring_buffer import LagBound, grow_ring, grown_capacity

__all__ = ["ControlResponse"]


class ControlResponse:
    """``c(t)`` of a linear model ``F [n, n]``, ``B [n, c]``.

    Args:
        initial_capacity: calls the per-slot ring holds at first (doubled when needed).
    """

    def __init__(self, F: torch.Tensor, B: torch.Tensor, initial_capacity: int = 16) -> None:
        self.F, self.B = F, B
        self.initial_capacity = initial_capacity
        self.ring: torch.Tensor | None = None  # c(k) at [call k % C, env]
        self.calls = 0  # module call counter: the ring's clock

    def of_sequence(self, u_prev: torch.Tensor, is_init: torch.Tensor) -> torch.Tensor:
        """``c`` [N, T, n] of a sequence: ``u_prev`` [N, T, c] is ``u(t-1)`` (the control
        part of y~(t)), ``is_init`` [N, T]."""
        bu = u_prev @ self.B.mT  # [N, T, n]
        out = torch.empty_like(bu)
        out[:, 0] = 0.0
        restarts = is_init[:, 1:].any(0).tolist()
        for t in range(1, bu.shape[1]):
            torch.addmm(bu[:, t], out[:, t - 1], self.F.mT, out=out[:, t])
            if restarts[t - 1]:
                out[:, t].masked_fill_(is_init[:, t, None], 0.0)
        return out

    def next_call(
        self,
        u_prev: torch.Tensor,
        is_init: torch.Tensor,
        any_init: bool,
        since: torch.Tensor,
        lag_bound: LagBound,
    ) -> torch.Tensor:
        """``c(t)`` [N, n] of this call, written into the ring, which is (re)allocated for
        ``N`` envs or grown to cover ``max(since)`` slots back (``lag_bound`` its bound)."""
        self.calls += 1
        n_env = u_prev.shape[0]
        if self.ring is None or self.ring.shape[1] != n_env:
            if not bool(is_init.all()):
                raise ValueError("batch size changed outside a full reset (is_init everywhere)")
            self.ring = u_prev.new_zeros(self.initial_capacity, n_env, self.F.shape[0])
        cap = self.ring.shape[0]
        if not lag_bound.below(cap, since):
            new_cap = grown_capacity(cap, lag_bound.value + 1)
            self.ring = grow_ring(self.ring, new_cap, first=self.calls - cap)
            cap = new_cap
        previous, now = self.ring[(self.calls - 1) % cap], self.ring[self.calls % cap]
        c_now = predict_mean_rows(previous, self.F, u_prev, self.B, out=now)
        if any_init:
            c_now.masked_fill_(is_init[:, None], 0.0)
        return c_now

    def state(self) -> dict[str, torch.Tensor]:
        """The ring (``[0, 0, n]`` before the first call) and its call counter, as copies."""
        n = self.F.shape[0]
        ring = self.F.new_zeros(0, 0, n) if self.ring is None else self.ring.clone()
        return {"ring": ring, "calls": torch.tensor(self.calls, dtype=torch.int64)}

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state` (a ring with a leading 0 is none yet)."""
        self.ring = None if state["ring"].shape[0] == 0 else state["ring"].clone()
        self.calls = int(state["calls"])

    def at_lag(self, lag: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """``c(t - lag)`` [K, n] of envs ``rows`` [K]."""
        return self.ring[(self.calls - lag) % self.ring.shape[0], rows]
