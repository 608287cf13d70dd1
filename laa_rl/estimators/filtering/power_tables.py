"""The ``k``-step matrices of a time-invariant linear model, tabulated for every ``k``.

``x(a + k) = F^k x(a) + sum_{j<k} F^j B u + sum_{j<k} F^j w``, so ``k`` steps of
:func:`~laa_rl.estimators.filtering.kalman_equations.predict` with a constant control are
one ``predict`` with the matrices ``F^k``, ``Qsum_k = sum_{j<k} F^j Q F^jT`` and
``Gsum_k = sum_{j<k} F^j B``. The filters look these up at each row's gap, so a prediction
over any gap costs the same few batched ops.
"""

from __future__ import annotations

import torch

__all__ = ["PowerTables"]


class PowerTables:
    """``F^k``, ``Qsum_k`` and ``Gsum_k`` for ``k = 0 .. size - 1``, grown by doubling.

    Doubling uses ``F^{m+j} = F^m F^j``, ``Qsum_{m+j} = Qsum_m + F^m Qsum_j F^mT`` and
    ``Gsum_{m+j} = Gsum_m + F^m Gsum_j``; the entry of each ``k`` is the same whenever the
    tables grow (the sizes are always powers of two).

    Args:
        F: ``[n, n]``; B: ``[n, c]``; Q: ``[n, n]``.
    """

    def __init__(self, F: torch.Tensor, B: torch.Tensor, Q: torch.Tensor) -> None:
        n, c = B.shape
        self.n, self.c = n, c
        eye = torch.eye(n, dtype=F.dtype, device=F.device)
        self.fpow = torch.stack([eye, F])
        self.qsum = torch.stack([torch.zeros_like(Q), Q])
        self.gsum = torch.stack([torch.zeros_like(B), B])
        self._packed: torch.Tensor | None = None
        self._packed_mean: torch.Tensor | None = None

    @property
    def size(self) -> int:
        """Number of steps held (``k < size`` can be looked up)."""
        return self.fpow.shape[0]

    def ensure(self, k_max: int) -> None:
        """Grow the tables until ``k_max`` can be looked up."""
        while self.size <= k_max:
            last = self.fpow[-1]  # F^(m-1), with m = size
            fm = last @ self.fpow[1]  # F^m
            qm = self.qsum[-1] + last @ self.qsum[1] @ last.mT  # Qsum_m
            gm = self.gsum[-1] + last @ self.gsum[1]  # Gsum_m
            self.fpow = torch.cat([self.fpow, fm @ self.fpow])
            self.qsum = torch.cat([self.qsum, qm + fm @ self.qsum @ fm.mT])
            self.gsum = torch.cat([self.gsum, gm + fm @ self.gsum])
            self._packed = self._packed_mean = None

    def at(self, k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(F^k [K, n, n], Qsum_k [K, n, n], Gsum_k [K, n, c])`` at the steps ``k`` (int64
        ``[K]``, each ``< size``): one gather of the packed table, then views."""
        n, c = self.n, self.c
        rows = self.packed.index_select(0, k)
        f_k = rows[:, : n * n].view(-1, n, n)
        q_k = rows[:, n * n : 2 * n * n].view(-1, n, n)
        return f_k, q_k, rows[:, 2 * n * n :].view(-1, n, c)

    def mean_at(self, k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(F^k [K, n, n], Gsum_k [K, n, c])``: what a prediction of the mean needs (one
        gather of a packed table without ``Qsum``)."""
        if self._packed_mean is None:
            size = self.size
            self._packed_mean = torch.cat(
                [self.fpow.reshape(size, -1), self.gsum.reshape(size, -1)], 1
            )
        n, c = self.n, self.c
        rows = self._packed_mean.index_select(0, k)
        return rows[:, : n * n].view(-1, n, n), rows[:, n * n :].view(-1, n, c)

    @property
    def packed(self) -> torch.Tensor:
        """``[size, n*n + n*n + n*c]``: ``F^k``, ``Qsum_k``, ``Gsum_k`` flattened."""
        if self._packed is None:
            k = self.size
            self._packed = torch.cat(
                [self.fpow.reshape(k, -1), self.qsum.reshape(k, -1), self.gsum.reshape(k, -1)], 1
            )
        return self._packed
