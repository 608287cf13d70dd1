"""The paper's linear vehicle (eq. 7) as a batched pure-torch TorchRL env, and its model.

The pure functions (:func:`transition_matrices`, :func:`process_noise_cov`,
:func:`linear_vehicle_step`, :func:`apply_limits`) are what the Kalman filters use; the env
calls :func:`linear_vehicle_step`, so model and env never differ.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite

from laa_rl import keys
from laa_rl.checks import check_finite_positive
from laa_rl.systems._base import BatchedSystemEnv
from laa_rl.systems.params import LinearVehicleParams, with_overrides

__all__ = [
    "DEFAULT_VEHICLE",
    "LinearVehicleEnv",
    "LinearVehicleParams",
    "apply_limits",
    "linear_vehicle_step",
    "process_noise_cov",
    "transition_matrices",
]

#: the paper's vehicle, whose fields are the defaults of the functions here
DEFAULT_VEHICLE = LinearVehicleParams()


def _as_param(
    value: float | torch.Tensor, dtype: torch.dtype | None, device: torch.device | str | None
) -> torch.Tensor:
    if isinstance(value, torch.Tensor):
        return value.to(dtype=dtype or value.dtype, device=device or value.device)
    return torch.as_tensor(float(value), dtype=dtype or torch.get_default_dtype(), device=device)


def transition_matrices(
    dt: float | torch.Tensor = DEFAULT_VEHICLE.dt,
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The matrices ``F`` and ``B`` of eq. 7, ``x(k+1) = F x(k) + B u(k) + w(k)``.

    With ``x = (p_x, p_y, v_x, v_y)`` and ``u = (u_x, u_y)``::

        F = [[1, 0, dt, 0 ],      B = [[dt^2/2, 0     ],
             [0, 1, 0,  dt],           [0,      dt^2/2],
             [0, 0, 1,  0 ],           [dt,     0     ],
             [0, 0, 0,  1 ]]           [0,      dt    ]]

    Args:
        dt: time step in seconds, a float or a tensor of any shape ``[...]``.
        dtype: dtype of the result (default: ``dt``'s dtype if a tensor, else torch's
            default dtype). Filters pass ``torch.float64``.
        device: device of the result (default: ``dt``'s device, else CPU).

    Returns:
        ``(F, B)`` of shapes ``[..., 4, 4]`` and ``[..., 4, 2]``.
    """
    if not isinstance(dt, torch.Tensor):
        check_finite_positive("dt", dt)
    dt = _as_param(dt, dtype, device)
    eye = torch.eye(4, dtype=dt.dtype, device=dt.device)
    f = eye.expand(*dt.shape, 4, 4).clone()
    f[..., 0, 2] = dt
    f[..., 1, 3] = dt
    b = torch.zeros(*dt.shape, 4, 2, dtype=dt.dtype, device=dt.device)
    b[..., 0, 0] = b[..., 1, 1] = 0.5 * dt * dt
    b[..., 2, 0] = b[..., 3, 1] = dt
    return f, b


def process_noise_cov(
    noise_var: float | torch.Tensor = DEFAULT_VEHICLE.noise_var,
    *,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The covariance ``Q = noise_var * I_4`` of the process noise ``w(k)`` of eq. 7.

    The paper adds ``w ~ N(0, 0.2 I)`` to all four state components (positions in m,
    velocities in m/s), per step.

    Args:
        noise_var: per-component variance, a float or a tensor of any shape ``[...]``.
        dtype, device: as in :func:`transition_matrices`.

    Returns:
        ``Q`` of shape ``[..., 4, 4]``.
    """
    if not isinstance(noise_var, torch.Tensor):
        check_finite_positive("noise_var", noise_var, allow_zero=True)
    var = _as_param(noise_var, dtype, device)
    eye = torch.eye(4, dtype=var.dtype, device=var.device)
    return var[..., None, None] * eye


def apply_limits(
    state: torch.Tensor,
    pos_limit: float = DEFAULT_VEHICLE.pos_limit,
    vel_limit: float = DEFAULT_VEHICLE.vel_limit,
) -> torch.Tensor:
    """The boundary rule of the vehicle, applied after each linear update.

    1. each velocity component saturates to ``[-vel_limit, vel_limit]`` m/s;
    2. a position component outside ``[-pos_limit, pos_limit]`` m is clamped to the wall,
       and if its velocity component points out of the box it is set to 0 (an inelastic
       wall: the vehicle stops at the wall and may drive away from it later).

    Zeroing the outward velocity keeps the kinematics consistent: a vehicle standing at a
    wall does not report a velocity that its position does not follow, so measurements
    never show ``v != 0`` with ``p`` frozen.

    Args:
        state: ``[..., 4]`` tensor ``(p_x, p_y, v_x, v_y)``.
        pos_limit: half-width of the position box, m.
        vel_limit: speed limit per component, m/s.

    Returns:
        a new tensor, same shape and dtype, inside the box (differentiable almost
        everywhere, as ``clamp``).
    """
    pos, vel = state[..., :2], state[..., 2:]
    vel = vel.clamp(-vel_limit, vel_limit)
    outward = (pos * vel > 0) & (pos.abs() > pos_limit)
    return torch.cat((pos.clamp(-pos_limit, pos_limit), vel.masked_fill(outward, 0.0)), dim=-1)


def linear_vehicle_step(
    state: torch.Tensor,
    accel: torch.Tensor,
    noise: torch.Tensor | None = None,
    *,
    dt: float = DEFAULT_VEHICLE.dt,
    pos_limit: float = DEFAULT_VEHICLE.pos_limit,
    vel_limit: float = DEFAULT_VEHICLE.vel_limit,
) -> torch.Tensor:
    """One step of eq. 7 followed by the boundary rule of :func:`apply_limits`.

    ``x' = limits(F x + B u + w)``, computed elementwise: ``p' = p + dt v + dt^2/2 u``,
    ``v' = v + dt u`` (plus ``w``), equal to the matrices of :func:`transition_matrices`.

    Args:
        state: ``[..., 4]`` state ``(p_x, p_y, v_x, v_y)`` in m and m/s.
        accel: ``[..., 2]`` acceleration ``(u_x, u_y)`` in m/s^2 (broadcast with ``state``).
        noise: optional ``[..., 4]`` sample of ``w`` (already scaled; ``None``: no noise).
        dt: time step in s.
        pos_limit, vel_limit: the box, see :func:`apply_limits` (``inf`` disables).

    Returns:
        the next state ``[..., 4]``, in the promoted dtype of the inputs.
    """
    half_dt2 = 0.5 * dt * dt
    pos, vel = state[..., :2], state[..., 2:]
    new_pos = torch.add(torch.add(pos, vel, alpha=dt), accel, alpha=half_dt2)
    nxt = torch.cat((new_pos, torch.add(vel, accel, alpha=dt)), dim=-1)
    return apply_limits(nxt if noise is None else nxt + noise, pos_limit, vel_limit)


class LinearVehicleEnv(BatchedSystemEnv):
    """A vehicle in the plane with random accelerations (the paper's linear system, eq. 7).

    ## Description

    A point mass moves in a 2-D box under Newtonian kinematics. Each step of
    ``dt = 0.1`` s applies the acceleration ``u`` (the action) and Gaussian process noise
    ``w ~ N(0, noise_var I_4)`` on all four state components::

        x(k+1) = limits(F x(k) + B u(k) + w(k))

    with ``F``, ``B`` from :func:`transition_matrices` and the boundary rule of
    :func:`apply_limits`: velocities saturate at ``+-vel_limit``; a position leaving
    ``[-pos_limit, pos_limit]`` is clamped to the wall and its outward velocity set to 0.
    Noise is drawn before the limits, so the state never leaves the box.

    ## Action Space

    ``"action"``: float ``[*B, 2]``, ``Bounded(-accel_max, accel_max)``, the acceleration
    ``(u_x, u_y)`` in m/s^2. Values outside the box are clipped before they are applied
    (and the clipped value is what the measurement reports).
    ``RandomPolicy(env.action_spec)`` draws the paper's controls, ``U[-3, 3]^2``.

    ## Observation Space

    ``"state"`` x(t), float ``[*B, 4]``, and ``"measurement"`` y(t), float ``[*B, 6]``:

    | Num | Entry                    | Unit   | Min        | Max       | In state | Target |
    |-----|--------------------------|--------|------------|-----------|----------|--------|
    | 0   | position p_x             | m      | -pos_limit | pos_limit | yes      | yes    |
    | 1   | position p_y             | m      | -pos_limit | pos_limit | yes      | yes    |
    | 2   | velocity v_x             | m/s    | -vel_limit | vel_limit | yes      | yes    |
    | 3   | velocity v_y             | m/s    | -vel_limit | vel_limit | yes      | yes    |
    | 4   | acceleration u_x(t-1)    | m/s^2  | -accel_max | accel_max | no       | no     |
    | 5   | acceleration u_y(t-1)    | m/s^2  | -accel_max | accel_max | no       | no     |

    The measurement carries the control that moved the system into the current state
    (zero at reset). ``target_dim = 4`` (the estimated part), ``control_dim = 2``.

    ## Rewards

    None: ``"reward"`` is zeros ``[*B, 1]`` (this is a simulator, not a task).

    ## Starting State

    The paper is silent; positions are drawn ``U(-init_pos_limit, init_pos_limit)`` and
    velocities ``U(-init_vel_limit, init_vel_limit)``, by default the whole box
    (``U(-1000, 1000)`` m, ``U(-10, 10)`` m/s): no point of the state space is preferred,
    and the estimator starts from ``y(0)`` with age 0 anyway. The control part is 0.

    ## Episode End

    Never terminates: ``"done"`` and ``"terminated"`` are always ``False``. Episodes end by
    truncation (e.g. ``env.rollout(max_steps)`` or ``StepCounter``). Partial resets via
    ``"_reset"`` redraw only the named envs.

    ## Arguments

    | Parameter        | Default       | Description                                          |
    |------------------|---------------|------------------------------------------------------|
    | `batch_size`     | `()`          | number of envs simulated at once, e.g. `[N]`          |
    | `device`         | CPU           | torch device of every tensor and of the generator    |
    | `dtype`          | `float32`     | floating dtype of states, measurements and actions   |
    | `seed`           | random        | seed of the env's `torch.Generator`                   |
    | `params`         | paper's       | a `LinearVehicleParams`: the physics (see below)      |
    | `**overrides`    |               | fields of `params` to replace, e.g. `noise_var=0.0`   |

    The parameters and their defaults live in
    :class:`~laa_rl.systems.params.LinearVehicleParams` (``env.params``): ``dt = 0.1`` s,
    ``noise_var = 0.2``, ``accel_max = 3`` m/s^2, ``pos_limit = 1000`` m, ``vel_limit = 10``
    m/s, ``init_pos_limit`` / ``init_vel_limit`` (default: the box).

    Seeding: one ``torch.Generator`` per env instance draws the initial states and the
    noise, so the same seed and the same actions give the same trajectories. A
    ``RandomPolicy`` draws its actions from torch's global generator: seed that too.

    Examples:
        >>> from torchrl.envs.utils import RandomPolicy
        >>> env = LinearVehicleEnv(batch_size=[1024], seed=0)
        >>> td = env.rollout(100, RandomPolicy(env.action_spec))
        >>> td["next", "measurement"].shape
        torch.Size([1024, 100, 6])
    """

    measurement_dim = 6
    target_dim = 4
    control_dim = 2
    state_dim = 4

    def __init__(
        self,
        batch_size: Sequence[int] | int | torch.Size = (),
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
        params: LinearVehicleParams | None = None,
        **overrides: float | None,
    ) -> None:
        self.params = with_overrides(LinearVehicleParams, params, overrides)
        super().__init__(batch_size, device=device, dtype=dtype, seed=seed)
        self._noise_std = self.params.noise_var**0.5
        self._make_specs()
        shape = (*self.batch_size, self.state_dim)
        self._state = torch.zeros(shape, dtype=self.dtype, device=self.device)
        self._last_u = torch.zeros(
            (*self.batch_size, self.control_dim), dtype=self.dtype, device=self.device
        )
        init_pos, init_vel = self.params.init_pos_high, self.params.init_vel_high
        self._init_high = torch.tensor(
            [init_pos] * 2 + [init_vel] * 2, dtype=self.dtype, device=self.device
        )

    @property
    def dt(self) -> float:
        """The time step (one slot), s."""
        return self.params.dt

    def _make_specs(self) -> None:
        batch, dev, dtype = self.batch_size, self.device, self.dtype
        pos_limit, vel_limit, accel_max = (
            self.params.pos_limit,
            self.params.vel_limit,
            self.params.accel_max,
        )
        state_high = torch.tensor([pos_limit] * 2 + [vel_limit] * 2, dtype=dtype)
        meas_high = torch.cat((state_high, torch.full((2,), accel_max, dtype=dtype)))
        self.observation_spec = Composite(
            {
                keys.MEASUREMENT: Bounded(
                    -meas_high.expand(*batch, 6),
                    meas_high.expand(*batch, 6),
                    dtype=dtype,
                    device=dev,
                ),
                keys.STATE: Bounded(
                    -state_high.expand(*batch, 4),
                    state_high.expand(*batch, 4),
                    dtype=dtype,
                    device=dev,
                ),
            },
            shape=batch,
            device=dev,
        )
        self.action_spec = Bounded(
            -accel_max, accel_max, shape=(*batch, 2), dtype=dtype, device=dev
        )

    def _measure(self, state: torch.Tensor, last_u: torch.Tensor) -> torch.Tensor:
        return torch.cat((state, last_u), dim=-1)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDict:
        state = self._given_state(tensordict, kwargs)
        if state is None:
            shape = (*self.batch_size, self.state_dim)
            u01 = torch.rand(shape, generator=self.rng, dtype=self.dtype, device=self.device)
            state = (2.0 * u01 - 1.0) * self._init_high
        last_u = torch.zeros_like(self._last_u)
        mask = self._reset_mask(tensordict)
        if mask is not None:
            state = torch.where(mask[..., None], state, self._state)
            last_u = torch.where(mask[..., None], last_u, self._last_u)
        self._state, self._last_u = state, last_u
        return self._output(state, self._measure(state, last_u), reward=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        accel_max = self.params.accel_max
        u = tensordict.get(keys.ACTION).clamp(-accel_max, accel_max)
        noise = None
        if self._noise_std > 0.0:
            noise = torch.randn(
                self._state.shape, generator=self.rng, dtype=self.dtype, device=self.device
            ).mul_(self._noise_std)
        params = self.params
        state = linear_vehicle_step(
            self._state,
            u,
            noise,
            dt=params.dt,
            pos_limit=params.pos_limit,
            vel_limit=params.vel_limit,
        )
        mask = self._step_mask(tensordict)
        if mask is not None:
            state = torch.where(mask[..., None], state, self._state)
            u = torch.where(mask[..., None], u, self._last_u)
        self._state, self._last_u = state, u
        return self._output(state, self._measure(state, u))
