"""The physical parameters of the paper's systems, one frozen dataclass each.

As TorchRL's ``PendulumEnv`` keeps its parameters in one place (``gen_params``), every
default of a system lives here: the env, its model functions and the model-based filters
take a params object, so they can never disagree. The fields are the keyword arguments of
the envs (and the keys of ``conf/system/<name>.yaml``'s ``env`` block); each is checked at
construction, with a ``ValueError`` naming the value and its allowed range.

* :class:`CartpoleParams` -- eq. 8 (gym's cartpole) with the paper's values (``l = 1`` m,
  ``m_c = 5`` kg, ``m_p = 1`` kg, ``dt = 0.01`` s, ``F = 10`` N).
* :class:`LinearVehicleParams` -- eq. 7 (``dt = 0.1`` s, ``w ~ N(0, 0.2 I)``, controls
  ``U[-3, 3]^2`` m/s^2) and its box.

:func:`with_overrides` builds one from an optional base and keyword overrides (what the envs
and filters do with their ``params=None, **overrides`` arguments).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, TypeVar

from laa_rl.checks import check_choice, check_finite_positive, check_positive, closest

__all__ = ["INTEGRATORS", "CartpoleParams", "LinearVehicleParams", "with_overrides"]

INTEGRATORS = ("euler", "semi-implicit")
ParamsT = TypeVar("ParamsT", "CartpoleParams", "LinearVehicleParams")


def _set(obj: object, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)  # frozen: normalised once, in __post_init__


def _finite(name: str, value: Any) -> float:
    """``float(value)`` for a finite number (no string, no bool), else a ``ValueError``."""
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if not ok or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class CartpoleParams:
    """The cartpole of the paper (gym's ``CartPoleEnv`` names in brackets).

    Attributes:
        dt: time step, s (``tau``).
        force_mag: push magnitude ``F``, N (``force_mag``).
        half_length: half the pole's length ``l``, m (``length``: gym's is the half-length).
        mass_cart: ``m_c``, kg (``masscart``).
        mass_pole: ``m_p``, kg (``masspole``).
        gravity: ``g``, m/s^2 (``gravity``).
        vel_limit: cart speed limit, m/s; ``None`` or ``inf``: no clamp, as gym (stored as
            ``None``).
        integrator: ``"euler"`` (gym's default, the paper's) or ``"semi-implicit"``
            (``kinematics_integrator``).
    """

    dt: float = 0.01
    force_mag: float = 10.0
    half_length: float = 1.0
    mass_cart: float = 5.0
    mass_pole: float = 1.0
    gravity: float = 9.8
    vel_limit: float | None = 10.0
    integrator: str = "euler"

    def __post_init__(self) -> None:
        _set(self, "dt", check_finite_positive("dt", self.dt))
        _set(self, "force_mag", check_finite_positive("force_mag", self.force_mag, allow_zero=True))
        for name in ("half_length", "mass_cart", "mass_pole"):
            _set(self, name, check_finite_positive(name, getattr(self, name)))
        _set(self, "gravity", _finite("gravity", self.gravity))
        if self.vel_limit is not None:
            limit = check_positive("vel_limit", self.vel_limit)
            _set(self, "vel_limit", None if math.isinf(limit) else limit)
        check_choice("integrator", self.integrator, INTEGRATORS)

    @property
    def total_mass(self) -> float:
        """``m_c + m_p``, kg."""
        return self.mass_pole + self.mass_cart

    @property
    def polemass_length(self) -> float:
        """``m_p l``, kg m."""
        return self.mass_pole * self.half_length


@dataclass(frozen=True)
class LinearVehicleParams:
    """The vehicle of eq. 7 and its box.

    Attributes:
        dt: time step, s.
        noise_var: variance of each component of the process noise ``w``, (m or m/s)^2.
        accel_max: control bound, m/s^2 (the random controls are ``U[-accel_max,
            accel_max]^2``).
        pos_limit: position box half-width, m (``inf``: no box).
        vel_limit: speed limit per component, m/s (``inf``: none).
        init_pos_limit: initial positions ``U(-init_pos_limit, init_pos_limit)``, m
            (``None``: ``pos_limit``).
        init_vel_limit: initial velocities likewise, m/s (``None``: ``vel_limit``).
    """

    dt: float = 0.1
    noise_var: float = 0.2
    accel_max: float = 3.0
    pos_limit: float = 1000.0
    vel_limit: float = 10.0
    init_pos_limit: float | None = None
    init_vel_limit: float | None = None

    def __post_init__(self) -> None:
        _set(self, "dt", check_finite_positive("dt", self.dt))
        _set(self, "noise_var", check_finite_positive("noise_var", self.noise_var, allow_zero=True))
        _set(self, "accel_max", check_finite_positive("accel_max", self.accel_max))
        _set(self, "pos_limit", check_positive("pos_limit", self.pos_limit))
        _set(self, "vel_limit", check_positive("vel_limit", self.vel_limit))
        for name in ("init_pos_limit", "init_vel_limit"):
            if getattr(self, name) is not None:
                _set(self, name, check_positive(name, getattr(self, name), allow_zero=True))
        check_finite_positive("init_pos_limit", self.init_pos_high, allow_zero=True)
        check_finite_positive("init_vel_limit", self.init_vel_high, allow_zero=True)
        if self.init_pos_high > self.pos_limit or self.init_vel_high > self.vel_limit:
            raise ValueError(
                f"init_pos_limit must be in [0, pos_limit={self.pos_limit}] and init_vel_limit"
                f" in [0, vel_limit={self.vel_limit}], got {self.init_pos_high}, "
                f"{self.init_vel_high}"
            )

    @property
    def init_pos_high(self) -> float:
        """Bound of the initial positions, m: ``init_pos_limit``, else ``pos_limit``."""
        return self.pos_limit if self.init_pos_limit is None else self.init_pos_limit

    @property
    def init_vel_high(self) -> float:
        """Bound of the initial velocities, m/s: ``init_vel_limit``, else ``vel_limit``."""
        return self.vel_limit if self.init_vel_limit is None else self.init_vel_limit

    @property
    def control_var(self) -> float:
        """Variance of one control axis under the random controls, ``accel_max^2 / 3``
        ((m/s^2)^2; 3 for ``U[-3, 3]``)."""
        return self.accel_max**2 / 3.0


def with_overrides(
    cls: type[ParamsT], params: ParamsT | None, overrides: Mapping[str, Any]
) -> ParamsT:
    """``params`` (default ``cls()``) with the fields in ``overrides`` replaced.

    Raises:
        ValueError: an override that is not a field of ``cls`` (naming it and the fields),
            or a field value outside its range.
    """
    base = cls() if params is None else params
    if not isinstance(base, cls):
        raise ValueError(f"params must be a {cls.__name__}, got {type(params).__name__}")
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(overrides) - set(names))
    if unknown:
        raise ValueError(
            f"unknown {cls.__name__} field(s) {unknown}; allowed: {names}"
            f"{closest(unknown[0], names)}"
        )
    return dataclasses.replace(base, **overrides) if overrides else base
