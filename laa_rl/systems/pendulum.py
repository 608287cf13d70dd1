"""gymnasium's Pendulum-v1 as a model for the filters, on its observation.

The env (``conf/system/pendulum.yaml``) is gymnasium's own; this is its ``step`` written in
torch on the observation ``(cos theta, sin theta, theta_dot)`` (rad/s), batched, so a
filter's state is what laa-rl estimates. ``theta`` is read back with ``atan2`` (sigma points
off the unit circle are projected onto it).
"""

from __future__ import annotations

import torch

__all__ = ["pendulum_step"]


def pendulum_step(
    obs: torch.Tensor,
    torque: torch.Tensor,
    dt: float = 0.05,
    *,
    g: float = 10.0,
    mass: float = 1.0,
    length: float = 1.0,
    max_speed: float = 8.0,
    max_torque: float = 2.0,
) -> torch.Tensor:
    """One step of ``gymnasium.envs.classic_control.PendulumEnv`` on observations.

    ``theta_dot' = clip(theta_dot + (3 g / (2 l) sin theta + 3 / (m l^2) u) dt, +-max_speed)``,
    ``theta' = theta + theta_dot' dt``, with ``u`` clipped to ``+-max_torque`` (N m).

    Args:
        obs: ``[..., 3]`` ``(cos theta, sin theta, theta_dot)``.
        torque: ``[..., 1]`` (or ``[...]``), N m.
        dt: the step, s (gymnasium's 0.05).
        g, mass, length: m/s^2, kg, m (gymnasium's defaults).
        max_speed, max_torque: rad/s, N m.

    Returns:
        ``[..., 3]``, the next observation.
    """
    if torque.shape == obs.shape[:-1]:
        torque = torque[..., None]
    theta = torch.atan2(obs[..., 1], obs[..., 0])
    u = torque[..., 0].clamp(-max_torque, max_torque)
    accel = 3 * g / (2 * length) * torch.sin(theta) + 3.0 / (mass * length**2) * u
    theta_dot = (obs[..., 2] + accel * dt).clamp(-max_speed, max_speed)
    theta = theta + theta_dot * dt
    return torch.stack([torch.cos(theta), torch.sin(theta), theta_dot], dim=-1)
