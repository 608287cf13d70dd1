"""Closed-form mean age of information of the discrete-time single-server disciplines.

FCFS Geo/Geo/1 (the paper's queue), LCFS with preemption, blocking Geo/Geo/1/1 and
Geo/Geo/1/2* (:mod:`laa_rl.network.buffer`), each derived below in the slot convention of
:mod:`laa_rl.keys`. Finite buffers of other sizes and erasures have no closed form here:
:func:`laa_rl.network.chain.chain_average_age` computes them exactly.

The timing convention is the one of :mod:`laa_rl.keys` (arrival, then service, then age
update, all inside the same slot). Pure Python / torch, no TorchRL. The range check of a
probability is :func:`laa_rl.checks.check_probability` (importable from here too).
"""

from __future__ import annotations

import torch

from laa_rl.checks import check_probability

__all__ = ["DISCIPLINES", "average_age", "check_probability", "check_stable"]

#: the disciplines with a closed-form mean age
DISCIPLINES = ("fcfs", "lcfs_preemptive", "blocking", "replace")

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


def average_age(
    p: Number | torch.Tensor, q: Number | torch.Tensor, discipline: str = "fcfs"
) -> float | torch.Tensor:
    """Long-run mean true age (in slots) of ``discipline`` (one of :data:`DISCIPLINES`),
    with arrival probability ``p`` and service probability ``q`` per slot (floats or
    tensors, broadcast; a float for float inputs). ``"fcfs"`` needs ``p < q``; the others
    hold at most two packets and are stable for every ``p, q`` in ``(0, 1]``.

    Raises:
        ValueError: an unknown discipline, ``p`` or ``q`` outside ``(0, 1]`` (or bools),
            or ``p >= q`` for ``"fcfs"``.
    """
    if discipline not in DISCIPLINES:
        raise ValueError(f"discipline={discipline!r} is not one of {DISCIPLINES}")
    check_probability("p", p)
    check_probability("q", q)
    if discipline == "lcfs_preemptive":
        return lcfs_preemptive_age(p, q)
    if discipline == "blocking":
        return blocking_age(p, q)
    if discipline == "replace":
        return replace_age(p, q)
    return fcfs_age(p, q)


def lcfs_preemptive_age(p, q):
    r"""Mean age of LCFS with preemption (the newest packet replaces the one in service).

    .. math:: \bar\Delta = \frac1p + \frac1q - 2.

    Derivation. The system holds only the newest packet, so at the end of slot ``t`` the
    receiver holds the newest packet stamped ``a`` for which some service success fell in
    a slot ``j`` with ``a <= j <= t`` (at ``j`` the system held ``a`` or a newer packet and
    delivered it; conversely the delivered packet succeeded at its delivery slot). Going
    back from ``t``: the last success is ``X`` slots back, ``P(X = k) = (1 - q)^k q`` on
    ``{0, 1, ...}``; from that slot back, the last arrival is ``Y`` slots earlier, ``P(Y =
    k) = (1 - p)^k p`` (the arrival coin of slot ``j`` counts: arrival comes before
    service). The age is ``X + Y``, the coins independent, so the mean is ``(1 - q)/q + (1 -
    p)/p``. Checks: ``q = 1`` gives ``1/p - 1`` (the FCFS value, every packet delivered at
    once), ``p = 1`` gives ``(1 - q)/q`` (a fresh packet every slot, a geometric wait).
    """
    return 1 / p + 1 / q - 2


def blocking_age(p, q):
    r"""Mean age of blocking Geo/Geo/1/1 (an arrival finding the server busy is dropped).

    .. math::

        \bar\Delta = E[T] + \frac{E[C^2] - E[C]}{2 E[C]},\quad E[T] = \frac{1-q}{q},\
        E[C] = \frac1p + E[T],\ E[C^2] = \frac{1-p}{p^2} + \frac{1-q}{q^2} + E[C]^2.

    Derivation (renewal-reward, as for FCFS). After a delivery the system is empty; the
    next packet arrives ``Y`` slots later (geometric(``p``) on ``{1, 2, ...}``), is served
    after ``T`` more slots (``P(T = k) = (1 - q)^k q`` on ``{0, 1, ...}``: it may leave in
    its arrival slot) and every arrival meanwhile is dropped. The cycle between deliveries
    lasts ``C = Y + T``; during it the age runs ``T', T' + 1, ..., T' + C - 1`` with ``T'``
    the previous packet's system time, independent of ``C``. So the mean age is
    ``(E[C] E[T'] + E[C (C - 1)] / 2) / E[C]``, the formula above. Checks: ``q = 1`` gives
    ``(1 - p)/p``; ``p = 1`` gives ``2 (1 - q)/q``.
    """
    mean_service = (1 - q) / q
    mean_cycle = 1 / p + mean_service
    second_moment = (1 - p) / p**2 + (1 - q) / q**2 + mean_cycle**2
    return mean_service + (second_moment - mean_cycle) / (2 * mean_cycle)


def replace_age(p, q):
    r"""Mean age of Geo/Geo/1/2* (one in service, one waiting place the newest arrival
    takes).

    .. math::

        \bar\Delta = \frac1p + \frac2q - 2 + \frac{p}{r^2} + \frac{1 - 2p}{r}
        - \frac{(1 - p)(2p + 2q - 3pq)}{D},

    with ``r = p + q - pq`` (the probability that a slot has an arrival or a success) and
    ``D = q^2 (1 - p) + p q (1 - q) + p^2 (1 - q)^2``.

    Derivation (stationary first moments). At the end of a slot the system holds ``n`` in
    ``{0, 1, 2}`` packets: a chain with stationary law ``pi`` proportional to ``(q^2 (1 -
    p), p q (1 - q), p^2 (1 - q)^2)`` (normaliser ``D``). In each slot the ages ``x =
    (Delta, a_head, a_waiting)`` grow by one, an arrival sets the waiting place's age to 0
    (joining, or replacing the packet there), and a success sets ``Delta = a_head`` and
    moves the waiting packet to the head: every branch is an affine map of ``x`` taken
    with a probability that depends on ``n`` only. The stationary moments ``v_n = E[x 1{N
    = n}]`` therefore solve the nine equations ``v_m = sum_(n -> m) P(branch) (A v_n + b
    pi_n)`` (written out by :func:`laa_rl.network.chain.chain_average_age` for any
    buffer), and the mean age ``v_0[0] + v_1[0] + v_2[0]`` solved symbolically is the
    formula above. Checks: ``q = 1`` gives ``1/p - 1``; ``p = 1`` gives ``2/q - 1``.
    """
    either = p + q - p * q
    norm = q**2 * (1 - p) + p * q * (1 - q) + p**2 * (1 - q) ** 2
    return (
        1 / p
        + 2 / q
        - 2
        + p / either**2
        + (1 - 2 * p) / either
        - (1 - p) * (2 * p + 2 * q - 3 * p * q) / norm
    )


def fcfs_age(p: Number | torch.Tensor, q: Number | torch.Tensor) -> float | torch.Tensor:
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
