"""The per-slot UKF's module-side history and its catch-up after an aged packet.

For every env the module keeps its filter's mean and covariance at each slot from the
env's anchor (the newest stamp used) to now, and the control applied from each slot to the
next, in rings indexed by the module's call counter (:mod:`laa_rl.ring_buffer`): the prior
at a packet's stamp ``s = t - lag`` is a lookup by lag, conditioned on everything received,
because each catch-up rewrites the slots it re-predicts.

Catch-up. After the packets of slot ``t`` every env needs ``steps_i`` unscented predictions
ending now: 1 (the one-slot prediction), ``lag`` (from a packet's posterior at its stamp) or
0 (at ``is_init``). All end at the current call, so the work is aligned at its end: with the
rows sorted by ``steps`` (descending), the rows still going at step ``j`` of ``D =
max(steps)`` are a prefix, and each step works on contiguous slices of a ``[D + 1, N]``
work space (no masks, no per-step gathers); the history is written back once per slot.
The sequential depth ``D`` is inherent to a nonlinear model.

Memory: ``2 x N x C x (n + n^2) x 8 + N x C x m x 8`` bytes (state size ``n``, control size
``m``), ``C`` the longest gap since the last packet rounded up to a power of two. One
module instance serves one batch of envs, called once per slot in order.
"""

from __future__ import annotations

import torch

from laa_rl.estimators.filtering.transition_model import RowPredictor, check_factorizations
from laa_rl.ring_buffer import LagBound, grow_ring, grown_capacity

__all__ = ["UnscentedHistory"]

_F64 = torch.float64

#: the rings of :meth:`UnscentedHistory.state`, whose leading dim is the ring's capacity
RING_NAMES = ("mean", "cov", "control")


def _ring_or_empty(ring: torch.Tensor | None, trailing: tuple[int, ...]) -> torch.Tensor:
    """A copy of ``ring``, or ``[0, 0, *trailing]`` when there is none yet."""
    return torch.zeros(0, 0, *trailing, dtype=_F64) if ring is None else ring.clone()


class UnscentedHistory:
    """Rings of the filter's mean ``[C, N, n]``, covariance ``[C, N, n, n]`` and applied
    control ``[C, N, m]`` (the entry of call ``k`` in cell ``k mod C``), and the catch-up.

    Args:
        predict: the unscented prediction of a batch of rows.
        state_dim, control_dim: ``n``, ``m``.
        initial_capacity: calls the rings hold at first (doubled when a gap needs more).
    """

    def __init__(
        self, predict: RowPredictor, state_dim: int, control_dim: int, initial_capacity: int = 16
    ) -> None:
        self.predict = predict
        self.n, self.m = state_dim, control_dim
        self.initial_capacity = initial_capacity
        self.calls = 0  # module call counter: the clock of the rings
        self.lag_bound = LagBound()  # of max(since_anchor)
        self.mean: torch.Tensor | None = None
        self.cov: torch.Tensor | None = None
        self.control: torch.Tensor | None = None  # applied from call k to call k + 1
        self._work_mean_chol: torch.Tensor | None = None  # [C, N, n, n + 1] catch-up work space
        self._work_cov: torch.Tensor | None = None  # [C, N, n, n]

    @property
    def capacity(self) -> int:
        return self.mean.shape[0]

    def next_call(self, since: torch.Tensor, init: torch.Tensor, control: torch.Tensor) -> None:
        """Start call ``calls + 1``: rings for ``N`` envs covering ``max(since)`` slots back,
        and the control ``[N, m]`` that moved every env from the previous call to this one."""
        self.calls += 1
        self.lag_bound.advance()
        n_env = since.shape[0]
        if self.mean is None or self.mean.shape[1] != n_env:
            if not bool(init.all()):
                raise ValueError("batch size changed outside a full reset (is_init everywhere)")
            cap = self.initial_capacity
            self.mean = torch.zeros(cap, n_env, self.n, dtype=_F64)
            self.cov = torch.zeros(cap, n_env, self.n, self.n, dtype=_F64)
            self.control = torch.zeros(cap, n_env, self.m, dtype=_F64)
            self._new_work_space()
        elif not self.lag_bound.below(self.capacity, since):
            cap = self.capacity
            new_cap = grown_capacity(cap, self.lag_bound.value + 1)
            first = self.calls - cap  # the rings hold calls - C .. calls - 1
            self.mean = grow_ring(self.mean, new_cap, first)
            self.cov = grow_ring(self.cov, new_cap, first)
            self.control = grow_ring(self.control, new_cap, first)
            self._new_work_space()
        self.control[(self.calls - 1) % self.capacity] = control

    def state(self) -> dict[str, torch.Tensor]:
        """The rings ``mean``, ``cov``, ``control`` (``[0, 0, ...]`` before the first call),
        the call counter ``calls`` and the lag bound ``lag_bound``, as copies: what a
        restored filter needs to continue exactly (the catch-up's work space is rebuilt)."""
        n, m = self.n, self.m
        return {
            "mean": _ring_or_empty(self.mean, (n,)),
            "cov": _ring_or_empty(self.cov, (n, n)),
            "control": _ring_or_empty(self.control, (m,)),
            "calls": torch.tensor(self.calls, dtype=torch.int64),
            "lag_bound": torch.tensor(self.lag_bound.value, dtype=torch.int64),
        }

    def load_state(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state` (a ring with a leading 0 is none yet)."""
        rings = [None if state[k].shape[0] == 0 else state[k].clone() for k in RING_NAMES]
        self.mean, self.cov, self.control = rings
        self.calls = int(state["calls"])
        self.lag_bound.value = int(state["lag_bound"])
        if self.mean is not None:
            self._new_work_space()

    def _new_work_space(self) -> None:
        cap, n_env = self.mean.shape[:2]
        self._work_mean_chol = self.mean.new_empty(cap, n_env, self.n, self.n + 1)
        self._work_cov = torch.empty_like(self.cov)

    def at_lag(self, lag: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The filter's ``(mean, cov)`` at ``t - lag`` of envs ``rows`` [K]."""
        where = ((self.calls - lag) % self.capacity, rows)
        return self.mean[where], self.cov[where]

    def record(self, mean: torch.Tensor, cov: torch.Tensor) -> None:
        """The filter's mean and covariance at the current call."""
        cell = self.calls % self.capacity
        self.mean[cell], self.cov[cell] = mean, cov

    def catch_up(
        self,
        steps: torch.Tensor,
        start_mean: torch.Tensor,
        start_cov: torch.Tensor,
        held: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Predict every env ``steps[i]`` slots from ``start`` to now (see the module
        docstring), writing the rings; controls from the ring, or ``held`` [N, m] if given."""
        depth = int(steps.max())
        if depth == 0:
            return start_mean, start_cov
        n_env, cap = steps.shape[0], self.capacity
        order = torch.argsort(steps, descending=True, stable=True)
        sorted_steps = steps.index_select(0, order)
        first_col = depth - sorted_steps  # work-space column of each sorted row's start
        counts = torch.bincount(sorted_steps, minlength=depth + 1).tolist()
        active, n_active = [], 0  # rows going at step j: steps >= depth - j (python: tiny)
        for d in range(depth, 0, -1):
            n_active += counts[d]
            active.append(n_active)
        work_mean_chol, work_cov = self._work_mean_chol, self._work_cov
        work_mean = work_mean_chol[..., 0]  # the other columns take each step's factor
        sorted_rows = torch.arange(n_env)
        work_mean[first_col, sorted_rows] = start_mean.index_select(0, order)
        work_cov[first_col, sorted_rows] = start_cov.index_select(0, order)
        cells = (self.calls - depth + torch.arange(depth + 1)) % cap  # calls t - D .. t
        if held is None:
            controls = self.control[cells[:-1, None], order[None, :]]  # [D, N, m]
        else:
            controls = held.index_select(0, order).expand(depth, n_env, self.m)
        infos: list[torch.Tensor] = []
        for j, n in enumerate(active):
            self.predict(
                work_mean_chol[j, :n],
                work_cov[j, :n],
                controls[j, :n],
                work_mean[j + 1, :n],
                work_cov[j + 1, :n],
                infos,
            )
        check_factorizations(infos)
        # write back the slots start .. t - 1 of every row ([D, N] -> the cells they fill)
        filled = torch.arange(depth)[:, None] >= first_col[None, :]
        step_idx, row_idx = filled.nonzero().unbind(1)
        where = (cells[step_idx], order[row_idx])
        self.mean.index_put_(where, work_mean[step_idx, row_idx])
        self.cov.index_put_(where, work_cov[step_idx, row_idx])
        # back to env order: scatter the sorted rows (no inverse permutation)
        end_mean = torch.empty_like(start_mean).index_copy_(0, order, work_mean[depth])
        return end_mean, torch.empty_like(start_cov).index_copy_(0, order, work_cov[depth])
