"""The paper's cartpole (eq. 8, gym's equations) as a batched pure-torch TorchRL env.

:func:`cartpole_step` is the model the UKF uses; the env calls it, so model and env never
differ. The equations and their order of evaluation are gymnasium's
``CartPoleEnv.step`` (``gymnasium/envs/classic_control/cartpole.py``), so a float64 run
reproduces gymnasium's states to rounding.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded

from laa_rl import keys
from laa_rl.systems._base import BatchedSystemEnv
from laa_rl.systems.params import INTEGRATORS, CartpoleParams, with_overrides

__all__ = [
    "DEFAULT_CARTPOLE",
    "INTEGRATORS",
    "CartpoleEnv",
    "CartpoleParams",
    "cartpole_accelerations",
    "cartpole_energy",
    "cartpole_integrate",
    "cartpole_step",
]

#: the paper's cartpole, the default of every function and class here
DEFAULT_CARTPOLE = CartpoleParams()


def cartpole_step(
    state: torch.Tensor,
    force: torch.Tensor | float,
    params: CartpoleParams = DEFAULT_CARTPOLE,
) -> torch.Tensor:
    """One step of the cartpole (eq. 8), as gymnasium computes it.

    With ``m = mass_cart + mass_pole`` and ``l = half_length``::

        temp      = (F + m_p l theta_dot^2 sin(theta)) / m
        theta_acc = (g sin(theta) - cos(theta) temp) / (l (4/3 - m_p cos(theta)^2 / m))
        x_acc     = temp - m_p l theta_acc cos(theta) / m

    then ``"euler"`` (gymnasium's default, the paper's) updates every coordinate from the
    old derivatives, ``x += dt x_dot; x_dot += dt x_acc; theta += dt theta_dot;
    theta_dot += dt theta_acc``, while ``"semi-implicit"`` updates the velocities first and
    moves the positions with the new ones. Explicit Euler adds energy to the undamped pole:
    it swings ever higher and ends up spinning, ``theta`` (never wrapped) growing without
    bound. The semi-implicit rule drifts much less, and downwards (slightly dissipative for
    this coupled system); both drifts are measured in ``docs/training.md`` ("The cartpole's
    integrators over an episode"). See :func:`cartpole_energy`. After the update the cart
    velocity is clamped to ``[-vel_limit, vel_limit]`` (in ``"semi-implicit"`` mode before
    it moves the cart); gymnasium clamps nothing.

    Args:
        state: ``[..., 4]`` in gym order ``(x [m], x_dot [m/s], theta [rad],
            theta_dot [rad/s])``; ``theta = 0`` is upright. Any leading dims (e.g. UKF
            sigma points ``[B, 2n+1, 4]``).
        force: force on the cart in newtons, a float or a tensor broadcast against
            ``state[..., 0]``.
        params: the cartpole (default: the paper's).

    Returns:
        the next state ``[..., 4]`` with ``state``'s dtype (``force`` is cast to it).
    """
    force = torch.as_tensor(force, dtype=state.dtype, device=state.device)
    if force.dim() and force.shape != state.shape[:-1]:  # in-place ops below need the full batch
        state = state.expand(*torch.broadcast_shapes(state.shape[:-1], force.shape), 4)
    x, x_dot, theta, theta_dot = state.unbind(-1)
    x_acc, theta_acc = cartpole_accelerations(theta, theta_dot, force, params)
    new_x_dot, new_theta, new_theta_dot = cartpole_integrate(
        x_dot, theta, theta_dot, x_acc, theta_acc, params
    )
    moved_by = x_dot if params.integrator == "euler" else new_x_dot
    new_x = torch.add(x, moved_by, alpha=params.dt)
    return torch.stack((new_x, new_x_dot, new_theta, new_theta_dot), dim=-1)


def cartpole_accelerations(
    theta: torch.Tensor,
    theta_dot: torch.Tensor,
    force: torch.Tensor,
    params: CartpoleParams = DEFAULT_CARTPOLE,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(x_acc, theta_acc)`` of eq. 8 (m/s^2, rad/s^2), in gymnasium's order of evaluation.

    Neither depends on ``x`` or ``x_dot``: the UKF evaluates them once for sigma points that
    differ only in ``x_dot``. With :func:`cartpole_integrate`, this is :func:`cartpole_step`
    on separate component tensors of any shape and layout (tested equal).
    """
    total_mass, polemass_length = params.total_mass, params.polemass_length
    mass_pole = params.mass_pole
    costheta, sintheta = torch.cos(theta), torch.sin(theta)
    # few fused / in-place ops on fresh intermediates: this is the env's and the UKF's hot
    # path, where the fixed cost of each torch op dominates
    temp = torch.addcmul(force, theta_dot * theta_dot, sintheta, value=polemass_length)
    temp = temp.div_(total_mass)
    theta_acc = torch.mul(sintheta, params.gravity).addcmul_(costheta, temp, value=-1.0)
    denom = (costheta * costheta).mul_(-mass_pole / total_mass).add_(4.0 / 3.0)
    theta_acc = theta_acc.div_(denom.mul_(params.half_length))
    x_acc = torch.addcmul(temp, theta_acc, costheta, value=-polemass_length / total_mass)
    return x_acc, theta_acc


def cartpole_integrate(
    x_dot: torch.Tensor,
    theta: torch.Tensor,
    theta_dot: torch.Tensor,
    x_acc: torch.Tensor,
    theta_acc: torch.Tensor,
    params: CartpoleParams = DEFAULT_CARTPOLE,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """New ``(x_dot, theta, theta_dot)`` by the integrator of :func:`cartpole_step`.

    The cart's ``(x_dot, x_acc)`` and the pole's ``(theta, theta_dot, theta_acc)`` never
    mix, so the two groups may have different shapes.
    """
    dt = params.dt
    new_x_dot = torch.add(x_dot, x_acc, alpha=dt)
    if params.vel_limit is not None:
        new_x_dot = new_x_dot.clamp(-params.vel_limit, params.vel_limit)
    new_theta_dot = torch.add(theta_dot, theta_acc, alpha=dt)
    moved_by = theta_dot if params.integrator == "euler" else new_theta_dot
    return new_x_dot, torch.add(theta, moved_by, alpha=dt), new_theta_dot


def cartpole_energy(state: torch.Tensor, params: CartpoleParams = DEFAULT_CARTPOLE) -> torch.Tensor:
    """Total mechanical energy (J) of the cartpole, zero potential at the pivot height.

    Cart ``m_c`` at ``x``; the pole is a uniform rod of mass ``m_p``, length ``2 l``,
    inertia ``m_p l^2 / 3`` about its centre, which is at ``(x + l sin(theta),
    l cos(theta))``. Exactly conserved by eq. 8 with ``F = 0``: a check of an integrator.

    Args:
        state: ``[..., 4]`` gym-order state.
        params: the cartpole (``dt``, ``vel_limit`` and ``integrator`` unused).

    Returns:
        ``[...]`` energy.
    """
    _, x_dot, theta, theta_dot = state.unbind(-1)
    l, m_c, m_p = params.half_length, params.mass_cart, params.mass_pole
    vx = x_dot + l * torch.cos(theta) * theta_dot
    vy = -l * torch.sin(theta) * theta_dot
    kinetic = 0.5 * m_c * x_dot**2 + 0.5 * m_p * (vx**2 + vy**2)
    kinetic = kinetic + 0.5 * (m_p * l**2 / 3.0) * theta_dot**2
    return kinetic + m_p * params.gravity * l * torch.cos(theta)


class CartpoleEnv(BatchedSystemEnv):
    """The cartpole of the paper: gym's equations, a heavier cart, random pushes.

    ## Description

    A pole (half-length ``l = 1`` m, ``m_p = 1`` kg) hinged on a cart (``m_c = 5`` kg)
    on a frictionless track; each step of ``dt = 0.01`` s pushes the cart with a force
    ``+-force_mag`` (10 N). The dynamics are gymnasium's ``CartPoleEnv.step``
    (:func:`cartpole_step`) with the paper's parameters, no termination, and the cart
    velocity clamped to ``[-vel_limit, vel_limit]``.

    **Integrator.** ``integrator="euler"`` (default) is gymnasium's default explicit Euler
    and, as far as the paper says ("as implemented by OpenAI gym"), the paper's. It is not
    energy-preserving: it adds energy to the undamped pole every step, so under the random
    pushes the pole falls, swings ever higher and spins faster and faster.
    ``integrator="semi-implicit"`` is gymnasium's other option (velocities first): its own
    energy drift is much smaller, so mostly the work of the random pushes changes the
    energy (the pole starts upright, at the separatrix, so it still goes over the top now
    and then). ``theta`` is never wrapped in either mode. How far each integrator drifts
    over an episode is measured in ``docs/training.md``.

    ## Action Space

    ``"action"``: int64 ``[*B]``, ``Categorical(2)``:

    | Num | Action                               |
    |-----|--------------------------------------|
    | 0   | push the cart left, ``F = -force_mag`` |
    | 1   | push the cart right, ``F = +force_mag`` |

    ``RandomPolicy(env.action_spec)`` draws the paper's controls (each with probability 1/2).

    ## Observation Space

    ``"state"`` x(t), float ``[*B, 4]`` (gym order), and ``"measurement"`` y(t), float
    ``[*B, 4]``:

    | state | measurement | Entry                   | Unit  | Range                      |
    |-------|-------------|-------------------------|-------|----------------------------|
    | 0     | -           | cart position x         | m     | unbounded                  |
    | 1     | 2           | cart velocity x_dot     | m/s   | [-vel_limit, vel_limit]    |
    | 2     | 0           | pole angle theta        | rad   | unbounded (not wrapped)    |
    | 3     | 1           | pole angular vel.       | rad/s | unbounded                  |
    | -     | 3           | force F(t-1)            | N     | {-force_mag, 0, force_mag} |

    ``theta = 0`` is upright, positive clockwise as in gymnasium. The measurement is
    ``(theta, theta_dot, x_dot, F)``, the force being the one that moved the system into the
    current state (0 at reset); ``target_dim = 3`` (the first three), ``control_dim = 1``.

    ## Rewards

    None: ``"reward"`` is zeros ``[*B, 1]``.

    ## Starting State

    As gymnasium: all four state entries ``U(-0.05, 0.05)``; force 0.

    ## Episode End

    Never terminates (gymnasium's angle and position thresholds are not used): ``"done"``
    and ``"terminated"`` are always ``False``; episodes end by truncation. Partial resets
    via ``"_reset"`` redraw only the named envs.

    ## Arguments

    | Parameter     | Default   | Description                                         |
    |---------------|-----------|-----------------------------------------------------|
    | `batch_size`  | `()`      | number of envs simulated at once, e.g. `[N]`         |
    | `device`      | CPU       | torch device of every tensor and of the generator   |
    | `dtype`       | `float32` | floating dtype of states and measurements           |
    | `seed`        | random    | seed of the env's `torch.Generator` (initial states) |
    | `params`      | paper's   | a `CartpoleParams`: the physics (see below)         |
    | `**overrides` |           | fields of `params` to replace, e.g. `dt=0.02`        |

    The parameters and their defaults live in :class:`~laa_rl.systems.params.CartpoleParams`
    (``env.params``): ``dt = 0.01`` s, ``force_mag = 10`` N, ``half_length = 1`` m (gym's
    ``length``), ``mass_cart = 5`` kg, ``mass_pole = 1`` kg, ``gravity = 9.8`` m/s^2,
    ``vel_limit = 10`` m/s, ``integrator = "euler"``.

    Examples:
        >>> from torchrl.envs.utils import RandomPolicy
        >>> env = CartpoleEnv(batch_size=[1024], seed=0)
        >>> td = env.rollout(100, RandomPolicy(env.action_spec))
        >>> td["next", "measurement"].shape
        torch.Size([1024, 100, 4])
    """

    measurement_dim = 4
    target_dim = 3
    control_dim = 1
    state_dim = 4
    init_high = 0.05

    def __init__(
        self,
        batch_size: Sequence[int] | int | torch.Size = (),
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
        params: CartpoleParams | None = None,
        **overrides: float | str | None,
    ) -> None:
        self.params = with_overrides(CartpoleParams, params, overrides)
        super().__init__(batch_size, device=device, dtype=dtype, seed=seed)
        self._make_specs()
        force_mag = self.params.force_mag
        self._forces = torch.tensor([-force_mag, force_mag], dtype=self.dtype, device=self.device)
        self._state = torch.zeros(
            (*self.batch_size, self.state_dim), dtype=self.dtype, device=self.device
        )
        self._last_force = torch.zeros(self.batch_size, dtype=self.dtype, device=self.device)

    @property
    def dt(self) -> float:
        """The time step (one slot), s."""
        return self.params.dt

    def _make_specs(self) -> None:
        batch, dev, dtype = self.batch_size, self.device, self.dtype
        self.observation_spec = Composite(
            {
                keys.MEASUREMENT: Unbounded(shape=(*batch, 4), dtype=dtype, device=dev),
                keys.STATE: Unbounded(shape=(*batch, 4), dtype=dtype, device=dev),
            },
            shape=batch,
            device=dev,
        )
        self.action_spec = Categorical(2, shape=batch, dtype=torch.int64, device=dev)

    @staticmethod
    def _measure(state: torch.Tensor, last_force: torch.Tensor) -> torch.Tensor:
        # (theta, theta_dot, x_dot, F)
        return torch.cat((state[..., 2:], state[..., 1:2], last_force[..., None]), dim=-1)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDict:
        state = self._given_state(tensordict, kwargs)
        if state is None:
            shape = (*self.batch_size, self.state_dim)
            u01 = torch.rand(shape, generator=self.rng, dtype=self.dtype, device=self.device)
            state = (2.0 * self.init_high) * u01 - self.init_high
        force = torch.zeros_like(self._last_force)
        mask = self._reset_mask(tensordict)
        if mask is not None:
            state = torch.where(mask[..., None], state, self._state)
            force = torch.where(mask, force, self._last_force)
        self._state, self._last_force = state, force
        return self._output(state, self._measure(state, force), reward=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        force = torch.take(self._forces, tensordict.get(keys.ACTION))  # 0 -> -F, 1 -> +F
        state = cartpole_step(self._state, force, self.params)
        mask = self._step_mask(tensordict)
        if mask is not None:
            state = torch.where(mask[..., None], state, self._state)
            force = torch.where(mask, force, self._last_force)
        self._state, self._last_force = state, force
        return self._output(state, self._measure(state, force))
