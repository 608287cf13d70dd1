"""Plumbing shared by :class:`NetworkTransform` and :class:`AgeTransform`.

Keys, reset masks (the reset key must be at the root: :func:`check_root_reset_key`), the
errors that name a missing key, and the seeding rule both follow:

* ``seed=<int>`` (or ``set_seed(<int>)``) pins the transform's own ``torch.Generator``: the
  stream starts from that seed and runs on across resets;
* ``seed=None`` (the default) follows torch's global RNG: the generator is re-seeded from
  it at every full reset, and at the next reset or step after ``torch.manual_seed`` has
  re-seeded that RNG (:func:`laa_rl.network.seeding.torch_seed_epoch` says when).

TorchRL 0.15 has no seeding hook for transforms: ``TransformedEnv.set_seed`` seeds the base
env only. A seed reaches ``seed=None`` transforms through torch's global RNG, which
TorchRL's ``ParallelEnv`` workers and multiprocess collectors seed with each worker's seed
on ``set_seed`` (``torch.manual_seed(worker_seed)``, any start method). So
``collector.set_seed(s)`` over a ``ParallelEnv``, or of a ``MultiSyncCollector`` /
``MultiAsyncCollector``, gives every worker its own packets and replays them, with no reset
needed after it. The single-process ``Collector`` seeds no RNG of torch's: call
``torch.manual_seed(s)`` too (before the collector is built, or after it with a seed other
than the global seed in place; else ``collector.reset()`` after it), or build the env as
:class:`laa_rl.envs.NetworkedEnv`, whose ``set_seed`` seeds the transforms themselves
(fixed seeds derived from ``s``), so ``collector.set_seed(s)`` alone replays.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.envs.transforms import Transform

FORWARD_ERROR = (
    "{} is stateful: it runs inside env.reset / env.step only (it cannot be called on "
    "stored data, e.g. from a replay buffer)."
)
INT64_MAX = torch.iinfo(torch.int64).max


class MissingKeyError(KeyError):
    """A key a transform needs is absent; the message says what to do (printed as is)."""

    def __str__(self) -> str:
        return str(self.args[0])


def one_key(keys: NestedKey | Sequence[NestedKey] | None, name: str, default: NestedKey):
    """The single key of ``keys`` (a key, or a list holding one key; ``None``: ``default``).

    A ``str`` or a ``tuple`` is one (nested) key, as in TorchRL; a ``list`` holds keys.
    """
    if keys is None:
        return default
    if isinstance(keys, (str, tuple)):
        keys = [keys]
    keys = list(keys)
    if len(keys) != 1 or not isinstance(keys[0], (str, tuple)):
        raise ValueError(f"{name} takes exactly one key (a str or a nested tuple), got {keys!r}")
    return keys[0]


def write(td: TensorDictBase, key: NestedKey, value: torch.Tensor) -> None:
    """``td.set(key, value)`` for a value of the right shape, without the shape check.

    A string key of a plain ``TensorDict`` goes through ``_set_str(..., validated=True)``,
    as TorchRL writes in its own step loop (``step_mdp``): the transforms build every value
    on the tensordict's device from its batch shape, so the check (a few microseconds a
    key) is skipped; other keys and tensordict types take ``set``.
    """
    if type(key) is str and type(td) is TensorDict:
        td._set_str(key, value, validated=True, inplace=False)
    else:
        td.set(key, value)


def read(td: TensorDictBase, key: NestedKey) -> torch.Tensor | None:
    """``td.get(key, None)``; a string key of a plain ``TensorDict`` through ``_get_str``."""
    if type(key) is str and type(td) is TensorDict:
        return td._get_str(key, None)
    return td.get(key, None)


def require(td: TensorDictBase, key: NestedKey, owner: str, hint: str) -> torch.Tensor:
    """``td[key]``, or a :class:`MissingKeyError` naming the key, ``owner`` and ``hint``."""
    value = td.get(key, None)
    if value is None:
        present = sorted(str(k) for k in td.keys(True, True))
        raise MissingKeyError(f"{owner}: no {key!r} in the tensordict (it has {present}); {hint}")
    return value


def require_spec(spec, key: NestedKey, owner: str, hint: str):
    """``spec[key]``, or a :class:`MissingKeyError` listing the keys the spec does have."""
    found = spec.get(key, None)
    if found is None:
        present = sorted(str(k) for k in spec.keys(True, True))
        raise MissingKeyError(
            f"{owner}: {key!r} is not in the env's observation spec (it has {present}); {hint}"
        )
    return found


def reset_mask(tensordict: TensorDictBase, reset_key: NestedKey) -> torch.Tensor | None:
    """The partial-reset mask ``[*B]`` under ``reset_key``; ``None`` means "reset every env"."""
    reset = tensordict.get(reset_key, None)
    if reset is None:
        return None
    ndim = tensordict.batch_dims
    if reset.ndim > ndim:
        reset = reset.flatten(ndim, -1).any(-1)
    return reset.to(torch.bool)


def single_reset_key(transform: Transform, reset_key: NestedKey | None) -> NestedKey:
    """``reset_key`` if given, else the one reset key of ``transform``'s parent env; either
    must be a root key (:func:`check_root_reset_key`)."""
    if reset_key is None:
        parent = transform.parent
        if parent is None:
            return "_reset"
        reset_keys = parent.reset_keys
        if len(reset_keys) != 1:
            raise ValueError(
                f"{type(transform).__name__} needs one reset key, the env has {reset_keys}; "
                "pass reset_key explicitly"
            )
        reset_key = reset_keys[0]
    return check_root_reset_key(type(transform).__name__, reset_key)


def check_root_reset_key(owner: str, reset_key: NestedKey) -> NestedKey:
    """``reset_key`` if it is at the root, else a ``ValueError`` saying why and what works.

    The transforms keep one queue and one age per env of the root batch and write their
    keys at the root. Under a nested reset key (a multi-agent done, e.g. ``("agents",
    "_reset")``) TorchRL's auto-reset keeps only the entries of that key's group, so what
    the reset wrote at the root would be dropped while the queue was reset (ages < 0).
    """
    if isinstance(reset_key, tuple) and len(reset_key) == 1:
        reset_key = reset_key[0]
    if isinstance(reset_key, str):
        return reset_key
    group = reset_key[:-1]
    raise ValueError(
        f"{owner} needs a reset key at the root of the tensordict, got {reset_key!r}: at "
        f"an auto-reset TorchRL keeps only what the reset wrote in the group {group!r}, "
        "while this transform keeps one state per env of the root batch and writes its "
        "keys at the root (they would go stale: wrong slots, negative ages). Use an env "
        "with a root done (and pass reset_key='_reset' if it also has nested ones), or "
        "put the transforms on a single-agent env"
    )


def native_autoreset(transform, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
    """``transform._reset`` for the envs a base env reset natively (inside ``step``).

    TorchRL hands over one tensordict (the next slot's root, with the ``"_reset"`` mask)
    and keeps what the hook writes for every env, so the reset's outputs are written only
    where the mask is set; the other envs keep this slot's values.
    """
    mask = reset_mask(tensordict, transform.reset_key)
    reset = transform._reset(tensordict, tensordict_reset.copy())
    for key in transform.written_keys:
        new, old = reset.get(key), tensordict_reset.get(key, None)
        if mask is not None and old is not None:
            batch = tensordict_reset.batch_size
            new = torch.where(mask.view(*batch, *[1] * (new.ndim - len(batch))), new, old)
        tensordict_reset.set(key, new)
    return tensordict_reset


def float_dtype(dtype: torch.dtype) -> torch.dtype:
    """``dtype`` if it is a float dtype, else float32 (the dtype of ages of integer data)."""
    return dtype if dtype.is_floating_point else torch.float32
