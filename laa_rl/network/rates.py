"""The queue's arrival and service probabilities: fixed per env, or drawn per episode.

Fixed mode: ``p`` and ``q`` are given (a float, or one entry per env) and checked here.
Time-varying mode: at every reset, each reset env draws ``q = 10**U`` with
``U ~ Uniform[log10 q_low, log10 q_high)`` and then ``p = 10**V`` with
``V ~ Uniform[log10 p_low, log10 q)``: both log-uniform, lower ends closed, upper ends open
(``torch.rand`` is on ``[0, 1)``), so ``p < q`` strictly and every drawn queue is stable.
Defaults follow the paper: ``q`` in ``[1e-2, 1)``, ``p`` in ``[1e-3, q)``. Pure torch.
"""

from __future__ import annotations

import math

import torch

from laa_rl.checks import check_probability
from laa_rl.network.theory import check_stable

__all__ = ["check_fixed_rates", "check_varying_ranges", "draw_varying_rates", "per_env_rate"]


def check_fixed_rates(p: float | torch.Tensor, q: float | torch.Tensor, allow_unstable: bool):
    """``ValueError`` unless ``p``, ``q`` lie in ``(0, 1]``, per-env tensors of both have the
    same number of entries, and (unless ``allow_unstable``) ``p < q`` everywhere."""
    check_probability("p", p)
    check_probability("q", q)
    sizes = {v.numel() for v in (p, q) if isinstance(v, torch.Tensor) and v.numel() > 1}
    if len(sizes) > 1:
        raise ValueError(
            f"per-env p and q must have the same number of entries, got {sorted(sizes)}"
        )
    if not allow_unstable:
        check_stable(torch.as_tensor(p).flatten(), torch.as_tensor(q).flatten())


def per_env_rate(name: str, value: float | torch.Tensor, num_envs: int, device) -> torch.Tensor:
    """``value`` (float, 0-d or ``num_envs``-entry tensor) as float32 ``[num_envs]``, else
    a ``ValueError`` naming the sizes."""
    check_probability(name, value)
    rate = torch.as_tensor(value, dtype=torch.float32, device=device).flatten()
    if rate.numel() == 1:
        return rate.expand(num_envs).clone()
    if rate.numel() != num_envs:
        raise ValueError(
            f"per-env {name} has {rate.numel()} entries but the batch has {num_envs} envs; "
            f"pass a float or a tensor with {num_envs} entries"
        )
    return rate.clone()


def check_varying_ranges(
    q_range: tuple[float, float], p_low: float
) -> tuple[tuple[float, float], float]:
    """Validate the varying-mode ranges; return ``(log10 q_low, log10 q_high), log10 p_low``.

    Raises ``ValueError`` unless ``0 < p_low < q_low < q_high <= 1``.
    """
    q_low, q_high = q_range
    check_probability("q_range[0]", q_low)
    check_probability("q_range[1]", q_high)
    check_probability("p_low", p_low)
    if not q_low < q_high:
        raise ValueError(f"q_range must satisfy low < high, got {q_range!r}")
    if not p_low < q_low:
        raise ValueError(f"p_low must be < q_range[0]={q_low!r}, got {p_low!r}")
    return (math.log10(q_low), math.log10(q_high)), math.log10(p_low)


def draw_varying_rates(
    num_envs: int,
    log_q_range: tuple[float, float],
    log_p_low: float,
    generator: torch.Generator,
    device: torch.device,
) -> torch.Tensor:
    """float32 ``[p; q]``, ``[2, num_envs]``: log-uniform ``q``, then ``p`` below it (see the
    module docstring); one ``torch.rand(2, num_envs)`` from ``generator``."""
    uniforms = torch.rand(2, num_envs, generator=generator, device=device).to(torch.float64)
    (log_q_low, log_q_high), log_p_low = log_q_range, log_p_low
    log_q = log_q_low + (log_q_high - log_q_low) * uniforms[0]
    log_p = log_p_low + (log_q - log_p_low) * uniforms[1]
    q = torch.pow(10.0, log_q).to(torch.float32)
    p = torch.pow(10.0, log_p).to(torch.float32)
    # keep the upper ends open after rounding to float32
    q_high = torch.tensor(10.0**log_q_high, dtype=torch.float32, device=device)
    q = torch.minimum(q, torch.nextafter(q_high, torch.zeros_like(q_high)))
    p = torch.minimum(p, torch.nextafter(q, torch.zeros_like(q)))
    return torch.stack([p, q])
