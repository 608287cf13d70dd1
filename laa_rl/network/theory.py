"""Closed-form mean age of information of the discrete-time FCFS Geo/Geo/1 queue.

The timing convention is the one of :mod:`laa_rl.keys` (arrival, then service, then age
update, all inside the same slot). Pure Python / torch, no TorchRL. The range check of a
probability is :func:`laa_rl.checks.check_probability` (importable from here too).
"""

from __future__ import annotations

import torch

from laa_rl.checks import check_probability

__all__ = ["average_age", "check_probability", "check_stable"]

Number = float | int


def check_stable(p: Number | torch.Tensor, q: Number | torch.Tensor) -> None:
    """Raise ``ValueError`` unless the queue is stable everywhere: ``p < q`` (utilisation
    < 1), or ``q = 1`` (every packet is delivered in its own slot, so even ``p = q = 1``, a
    packet every slot, never queues)."""
    p_t, q_t = torch.as_tensor(p), torch.as_tensor(q)
    unstable = (p_t >= q_t) & (q_t < 1)
    if bool(unstable.any()):
        raise ValueError(
            f"the queue is unstable unless p < q (utilisation p/q < 1) or q = 1, got p={p!r}, "
            f"q={q!r}; pass allow_unstable=True to simulate it anyway"
        )


def average_age(p: Number | torch.Tensor, q: Number | torch.Tensor) -> float | torch.Tensor:
    r"""Long-run mean true age (in slots) of the FCFS Geo/Geo/1 queue of :mod:`laa_rl.keys`.

    .. math::

        \bar\Delta(p, q) = \frac1p + \frac1q - 2 + \frac{p^2 (1 - q)}{q^2 (q - p)},
        \qquad 0 < p < q \le 1 \text{ or } p = q = 1.

    Derivation (timing of ``keys.py``). Packet ``k`` arrives in slot ``a_k`` (interarrival
    ``Y_k = a_k - a_{k-1}``, geometric(``p``) on ``{1, 2, ...}``) and is delivered in slot
    ``d_k``; its system time is ``T_k = d_k - a_k >= 0`` (0 when it arrives to an empty queue
    and succeeds at once), which is also the age on its slot of delivery. Service of packet
    ``k`` starts in slot ``max(a_k, d_{k-1} + 1)`` and takes ``S_k`` slots, geometric(``q``)
    on ``{1, 2, ...}``, so the sojourn ``V_k = T_k + 1`` obeys the Lindley recursion

        ``V_k = (V_{k-1} - Y_k)^+ + S_k``.

    Its stationary law is geometric on ``{1, 2, ...}`` with parameter
    ``r = (q - p) / (1 - p)`` (mean ``(1 - p)/(q - p)``); for ``q = 1`` it is 1 surely.
    Between deliveries ``d_{k-1}`` and ``d_k - 1`` the age runs ``T_{k-1}, ...,
    Y_k + T_k - 1``; summing these ages and dividing by the mean cycle length ``E[Y] = 1/p``
    (renewal-reward) gives

        ``mean age = (E[Y^2] - E[Y] + 2 E[Y_k T_k]) / (2 E[Y])
                   = (1 - p)/p + E[Y_k T_k] / E[Y]``.

    With ``W_k = (V_{k-1} - Y_k)^+`` the waiting time, ``T_k = W_k + S_k - 1`` and
    ``S_k`` independent of ``Y_k``: ``E[Y_k T_k] = E[Y](1/q - 1) + E[Y_k W_k]``.
    Memorylessness of ``V`` gives ``E[(V - y)^+] = (1 - r)^y / r``, so
    ``E[Y W] = E[Y s^Y] / r`` with ``s = 1 - r = (1 - q)/(1 - p)``, and
    ``E[Y s^Y] = p s / (1 - (1 - p) s)^2 = p s / q^2``. Hence
    ``E[Y W] = p (1 - q) / (q^2 (q - p))`` and

        ``mean age = (1 - p)/p + 1/q - 1 + p^2 (1 - q) / (q^2 (q - p))``,

    the formula above. Check: ``q = 1`` (every packet delivered in its own slot) gives
    ``1/p - 1``, the mean of the age ``0, 1, ..., Y - 1`` over geometric cycles; its last
    term is 0 there (``1 - q = 0``), also at ``p = q = 1`` (a packet every slot, age 0),
    where the formula as written reads 0/0.

    Args:
        p: arrival (update) probability per slot, in ``(0, 1]``; float or tensor.
        q: service success probability per slot, in ``(0, 1]``; float or tensor
            (broadcast with ``p``).

    Returns:
        The mean age in slots: a float for float inputs, else a tensor.

    Raises:
        ValueError: ``p`` or ``q`` outside ``(0, 1]``, or ``p >= q < 1`` (no stationary
            age).
    """
    check_probability("p", p)
    check_probability("q", q)
    check_stable(p, q)
    if isinstance(p, torch.Tensor) or isinstance(q, torch.Tensor):
        p_t, q_t = torch.as_tensor(p), torch.as_tensor(q)
        waiting = torch.where(q_t == 1, 0.0, p_t**2 * (1 - q_t) / (q_t**2 * (q_t - p_t)))
        return 1 / p_t + 1 / q_t - 2 + waiting
    waiting = 0.0 if q == 1 else p**2 * (1 - q) / (q**2 * (q - p))
    return 1 / p + 1 / q - 2 + waiting
