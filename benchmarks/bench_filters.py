"""Filter-steps/s of the batched KF / UKF vs a Python loop over filterpy filters.

``python benchmarks/bench.py filters [--batch 200 --slots 2000 --ps 0.01,0.1,0.297 --q 0.3
--models known --eval-slots 40000 --cholesky]``

Inputs are recorded once from the real stack (``make_env``, known controls, float64), then
fed to (a) the batched estimator slot by slot (``stepped``: the module as ``env.rollout``
calls it), (b) the batched estimator's whole-sequence path (``sequence``:
``filter_sequence``, what the evaluation uses) and (c) one filterpy filter per env doing the
same work (history, reset to the prior at the stamp, update, predict forward).
filterpy runs on ``--ref-envs`` envs and its rate is per env-slot, so both rates are
filter-steps/s (env-slots per second). The UKF's filterpy model is the same cartpole in
numpy. Torch runs with ``--threads`` intra-op threads (1: the ops are tiny). ``--models``
times the batched filters under each control model (``held``/``noise`` do the same work as
``known``, so they are compared with the same filterpy loop; a model a filter lacks is
skipped).

``--generic`` also times, in the same run, each filter without its shortcut: the cartpole
UKF with the generic :class:`~laa_rl.estimators.filtering.transition_model.TransitionModel`
over :func:`~laa_rl.estimators.filtering.cartpole_unscented.cartpole_transition` instead of
:class:`~laa_rl.estimators.filtering.cartpole_unscented.CartpoleModel`'s fast predictions
(the KF has no shortcut left: its scalar-``R`` update measured no faster and went); the
ratio fast / generic decides whether a shortcut stays (>= 1.05).

``--cholesky`` also times the UKF sequence path's closed-form 3 x 3 Cholesky against
``torch.linalg.cholesky_ex`` at the batch, 2048 and ``UKFEstimator.block_rows`` rows (the
reason the closed form is kept).

Evaluation time. ``eval_sequence_min`` is measured: the sequence path over ``--batch`` envs x
``--eval-slots`` slots (40000: one paper episode) of a FCFS Geo/Geo/1 simulation (numpy; the
filters' cost depends on the packets' timing, not on the measured values, which are drawn at
random), scaled to 200 episodes. For the stepped path (``eval_200x40000_*``, modelled): its
cost per slot grows with ``D_t``, the
largest age among the envs receiving at ``t``, and at heavy load the queue (hence the age)
is still growing after ``--slots`` slots, so the plain extrapolation ``200 * 40000 / rate``
(``..._naive_h``) is biased low. ``..._model_h`` fits ``time per slot = a + b * D_t`` on the
timed run (least squares) and sums it over a 40000-slot, ``--batch``-env FCFS Geo/Geo/1
simulation (numpy, the timing contract of ``laa_rl/keys.py``), i.e. one real episode length;
for the KF (cost independent of the age) the two agree.
"""

from __future__ import annotations

import argparse
import functools
import json
import time

import numpy as np
import torch
from filterpy.kalman import KalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter
from tensordict import TensorDict
from torchrl.envs.utils import RandomPolicy

from laa_rl.envs import make_env
from laa_rl.estimators import KalmanFilterEstimator, UKFEstimator
from laa_rl.estimators.filtering.cartpole_unscented import cartpole_transition, cholesky_3x3
from laa_rl.estimators.filtering.transition_model import TransitionModel
from laa_rl.systems import CartpoleParams

IN_KEYS = ("received_measurement", "age", "received", "is_init")
CONTROL_MODELS = {"kf": ("known", "held", "noise"), "ukf": ("known", "held")}


def record(system: str, p: float, q: float, batch: int, slots: int, seed: int) -> dict:
    """Slot-by-slot estimator inputs [N, T, ...] from make_env with known controls."""
    torch.manual_seed(seed)
    env = make_env(
        {"name": system},
        {"mode": "fixed", "p": p, "q": q},
        {"known_control": True},
        num_envs=batch,
        seed=seed,
        dtype=torch.float64,
    )
    roll = env.rollout(slots, policy=RandomPolicy(env.action_spec))
    return {k: roll[k] for k in IN_KEYS}


def time_batched(est, data: dict, per_slot: list[float] | None = None) -> float:
    """Env-slots per second; the duration of each slot is appended to ``per_slot``."""
    n, t_len = data["received"].shape[:2]
    state = None
    start = last = time.perf_counter()
    for t in range(t_len):
        td = TensorDict({k: v[:, t] for k, v in data.items()}, [n])
        if state is not None:
            td.update(state)
        state = est(td)["next"]
        if per_slot is not None:
            now = time.perf_counter()
            per_slot.append(now - last)
            last = now
    return n * t_len / (time.perf_counter() - start)


def time_sequence(est, data: dict) -> float:
    """Env-slots per second of ``est.filter_sequence`` over the recorded inputs."""
    n, t_len = data["received"].shape[:2]
    td = TensorDict(dict(data), [n, t_len])
    start = time.perf_counter()
    est.filter_sequence(td)
    return n * t_len / (time.perf_counter() - start)


def synthetic_inputs(est, n_env: int, n_slots: int, p: float, q: float, seed: int) -> dict:
    """Known-control inputs [N, T, ...] with the packets of a numpy FCFS simulation."""
    rng = np.random.default_rng(seed)
    received, stamp = simulate_packets(rng, n_env, n_slots, p, q)
    slots = np.arange(n_slots)[None]
    meas_dim = est.measurement_dim
    meas = 0.05 * rng.standard_normal((n_env, n_slots, meas_dim))
    meas[..., est.target_dim :] = rng.choice([-10.0, 10.0], (n_env, n_slots, 1))
    age = np.stack([slots - stamp, np.zeros_like(stamp)], -1).astype(np.float64)
    is_init = np.zeros((n_env, n_slots, 1), dtype=bool)
    is_init[:, 0] = True
    return {
        "received_measurement": torch.from_numpy(meas),
        "age": torch.from_numpy(age),
        "received": torch.from_numpy(received[..., None]),
        "is_init": torch.from_numpy(is_init),
    }


def simulate_packets(rng: np.random.Generator, n_env: int, n_slots: int, p: float, q: float):
    """received [N, T] and the stamp of the newest received packet [N, T] (0 before any)."""
    arrivals = np.zeros((n_env, n_slots + 1), dtype=np.int64)
    head = np.zeros(n_env, dtype=np.int64)
    tail = np.zeros(n_env, dtype=np.int64)
    rows = np.arange(n_env)
    received = np.zeros((n_env, n_slots), dtype=bool)
    stamp = np.zeros((n_env, n_slots), dtype=np.int64)
    for t in range(1, n_slots):
        arrive = rng.random(n_env) < p
        arrivals[rows[arrive], tail[arrive]] = t
        tail += arrive
        serve = (tail > head) & (rng.random(n_env) < q)
        stamp[:, t] = stamp[:, t - 1]
        stamp[serve, t] = arrivals[rows[serve], head[serve]]
        head += serve
        received[:, t] = serve
    return received, stamp


def depth(received: np.ndarray, age: np.ndarray) -> np.ndarray:
    """D_t = max(1, largest age among the envs receiving at t), [T] (received/age [N, T])."""
    lag = np.where(received, np.rint(age), 0.0)
    return np.maximum(lag.max(0), 1.0)


def simulate_depth(rng: np.random.Generator, n_env: int, n_slots: int, p: float, q: float):
    """D_t of a FCFS Geo/Geo/1 episode (arrival then service in each slot), [n_slots]."""
    arrivals = np.zeros((n_env, n_slots + 1), dtype=np.int64)
    head = np.zeros(n_env, dtype=np.int64)
    tail = np.zeros(n_env, dtype=np.int64)
    rows = np.arange(n_env)
    out = np.ones(n_slots)
    for t in range(1, n_slots + 1):
        arrive = rng.random(n_env) < p
        arrivals[rows[arrive], tail[arrive]] = t
        tail += arrive
        serve = (tail > head) & (rng.random(n_env) < q)
        if serve.any():
            out[t - 1] = max(1, int((t - arrivals[rows[serve], head[serve]]).max()))
        head += serve
    return out


def eval_hours(per_slot: list[float], data: dict, p: float, q: float, seed: int) -> float:
    """Hours of a 200-episode x 40000-slot evaluation, from ``a + b * D_t`` (see docstring)."""
    n = data["received"].shape[0]
    d_t = depth(data["received"].numpy()[..., 0], data["age"].numpy()[..., 0])
    secs = np.asarray(per_slot)
    design = np.stack([np.ones_like(d_t), d_t], 1)[1:]  # slot 0 is the reset
    (a, b), *_ = np.linalg.lstsq(design, secs[1:], rcond=None)
    d_eval = simulate_depth(np.random.default_rng(seed + 1), n, 40000, p, q)
    episode_s = float((a + b * d_eval).sum())
    return episode_s * (200 / n) / 3600


def np_cartpole(s: np.ndarray, force: float, params: CartpoleParams) -> np.ndarray:
    """One Euler step of the cartpole on (theta, theta_dot, x_dot), in numpy (filterpy's)."""
    th, thd, xd = s[0], s[1], s[2]
    m, ml, l, dt = params.total_mass, params.polemass_length, params.half_length, params.dt
    temp = (force + ml * thd * thd * np.sin(th)) / m
    thacc = (params.gravity * np.sin(th) - np.cos(th) * temp) / (
        l * (4 / 3 - params.mass_pole * np.cos(th) ** 2 / m)
    )
    xacc = temp - ml * thacc * np.cos(th) / m
    limit = params.vel_limit or np.inf
    return np.array([th + dt * thd, thd + dt * thacc, min(max(xd + dt * xacc, -limit), limit)])


def make_kf(est: KalmanFilterEstimator):
    kf = KalmanFilter(dim_x=4, dim_z=4, dim_u=2)
    kf.F, kf.B, kf.Q = est.F.numpy(), est.B.numpy(), est.Q.numpy()
    kf.H, kf.R = np.eye(4), est.R.numpy()
    return kf, lambda f, u: f.predict(u=u), lambda f, z, *_: f.update(z)


def make_ukf(est: UKFEstimator):
    pts = MerweScaledSigmaPoints(3, alpha=1.0, beta=2.0, kappa=0.0)
    params = est.params
    ukf = UnscentedKalmanFilter(
        3, 3, params.dt, hx=lambda s: s, fx=lambda s, dt, u: np_cartpole(s, u, params), points=pts
    )
    ukf.Q, ukf.R = est.Q.numpy(), est.R.numpy()

    def update(f, z, x, p):
        f.sigmas_f = pts.sigma_points(x, p)
        f.update(z)

    return ukf, lambda f, u: f.predict(u=float(u[0])), update


def time_filterpy(factory, est, data: dict, n_ref: int) -> float:
    """Known controls: the control in y~(t) is u(t-1)."""
    d = est.target_dim
    meas = data["received_measurement"].numpy()
    age = data["age"].numpy()[..., 0]
    rec = data["received"].numpy()[..., 0]
    t_len = rec.shape[1]
    start = time.perf_counter()
    for i in range(n_ref):
        f, predict, update = factory(est)
        x, p, anchor = meas[i, 0, :d].copy(), est.R.numpy().copy(), 0
        hist, ctrl = {0: (x, p)}, {}
        for t in range(1, t_len):
            ctrl[t - 1] = meas[i, t, d:]
            f.x, f.P = x, p
            predict(f, ctrl[t - 1])
            hist[t] = (f.x, f.P)
            s = t - int(round(age[i, t]))
            if rec[i, t] and s > anchor:
                f.x, f.P = hist[s]
                update(f, meas[i, t, :d], f.x, f.P)
                anchor, hist[s] = s, (f.x, f.P)
                for k in range(s + 1, t + 1):
                    predict(f, ctrl[k - 1])
                    hist[k] = (f.x, f.P)
            x, p = f.x, f.P
    return n_ref * t_len / (time.perf_counter() - start)


def time_cholesky(rows: int, repeats: int = 20) -> tuple[float, float]:
    """Seconds per call of the UKF sequence path's closed-form 3 x 3 Cholesky
    (:func:`cholesky_3x3`, component-major ``[3, 3, rows]``) and of
    ``torch.linalg.cholesky_ex`` on the same matrices (LAPACK, ``[rows, 3, 3]`` views)."""
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(rows, 3, 3, generator=gen, dtype=torch.float64)
    cov = (a @ a.mT + torch.eye(3, dtype=torch.float64)).permute(1, 2, 0).contiguous()
    calls = {
        "closed form": lambda: cholesky_3x3(cov),
        "lapack": lambda: torch.linalg.cholesky_ex(cov.permute(2, 0, 1)),
    }
    best = dict.fromkeys(calls, float("inf"))
    for _ in range(5):  # rounds visiting both in turn; the best round of each (shared CPU)
        for name, call in calls.items():
            call()
            start = time.perf_counter()
            for _ in range(repeats):
                call()
            best[name] = min(best[name], (time.perf_counter() - start) / repeats)
    return best["closed form"], best["lapack"]


def generic_variant(name: str, model: str):
    """The filter of ``name`` without its shortcut (see ``--generic``)."""
    if name == "kf":  # the scalar R measured no faster (removed): the same filter
        return KalmanFilterEstimator(model)
    params = CartpoleParams()
    transition = functools.partial(cartpole_transition, params=params)
    return UKFEstimator(model, model=TransitionModel(transition, 3, 1, params.dt))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=200)
    parser.add_argument("--slots", type=int, default=2000)
    parser.add_argument("--ref-envs", type=int, default=10)
    parser.add_argument("--ps", default="0.01,0.1,0.297")
    parser.add_argument("--q", type=float, default=0.3)
    parser.add_argument("--filters", default="kf,ukf")
    parser.add_argument("--models", default="known", help="e.g. known,held,noise")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--eval-slots", type=int, default=40000, help="0: skip")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", default=None, help="write the results here")
    parser.add_argument(
        "--generic",
        action="store_true",
        help="also time each filter without its shortcut (generic UKF model, matrix R)",
    )
    parser.add_argument(
        "--cholesky",
        action="store_true",
        help="also time the closed-form 3x3 Cholesky against LAPACK (block sizes)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.cholesky:
        for rows in (args.batch, 2048, UKFEstimator.block_rows):
            closed, lapack = time_cholesky(rows)
            print(
                f"cholesky {rows:6d} rows: closed form {closed * 1e6:8.1f} us | "
                f"torch.linalg.cholesky_ex {lapack * 1e6:8.1f} us | x{lapack / closed:5.1f}",
                flush=True,
            )
    systems = {
        "kf": ("linear_vehicle", KalmanFilterEstimator, make_kf),
        "ukf": ("cartpole", UKFEstimator, make_ukf),
    }
    results = []
    models = args.models.split(",")
    for name in args.filters.split(","):
        system, cls, factory = systems[name]
        for p in (float(v) for v in args.ps.split(",")):
            data = record(system, p, args.q, args.batch, args.slots, args.seed)
            ref = time_filterpy(factory, cls("known"), data, args.ref_envs)
            for model in models:
                if model not in CONTROL_MODELS[name]:
                    continue
                per_slot: list[float] = []
                ours = time_batched(cls(model), data, per_slot)
                seq = time_sequence(cls(model), data)
                row = dict(
                    filter=name,
                    model=model,
                    p=p,
                    q=args.q,
                    batch=args.batch,
                    slots=args.slots,
                    stepped_steps_per_s=ours,
                    sequence_steps_per_s=seq,
                    filterpy_steps_per_s=ref,
                    speedup_stepped=ours / ref,
                    speedup_sequence=seq / ref,
                    eval_200x40000_naive_h=200 * 40000 / ours / 3600,
                    eval_200x40000_model_h=eval_hours(per_slot, data, p, args.q, args.seed),
                )
                if args.generic:  # alternating rounds, the best of each (a shared CPU)
                    ours, seq, gen_ours, gen_seq = 0.0, 0.0, 0.0, 0.0
                    for _ in range(3):
                        ours = max(ours, time_batched(cls(model), data))
                        gen_ours = max(gen_ours, time_batched(generic_variant(name, model), data))
                        seq = max(seq, time_sequence(cls(model), data))
                        gen_seq = max(gen_seq, time_sequence(generic_variant(name, model), data))
                    row.update(
                        generic_stepped_steps_per_s=gen_ours,
                        generic_sequence_steps_per_s=gen_seq,
                        shortcut_gain_stepped=ours / gen_ours,
                        shortcut_gain_sequence=seq / gen_seq,
                    )
                    print(
                        f"{name:3s} {model:5s} p={p:<6} without the shortcut: stepped "
                        f"{gen_ours:9.0f} (shortcut x{ours / gen_ours:5.2f}) | sequence "
                        f"{gen_seq:10.0f} (shortcut x{seq / gen_seq:5.2f})",
                        flush=True,
                    )
                if args.eval_slots:
                    est = cls(model)
                    long = synthetic_inputs(est, args.batch, args.eval_slots, p, args.q, args.seed)
                    if model != "known":
                        long["age"][..., 1] = long["age"][..., 0]
                    rate = time_sequence(est, long)
                    row["eval_sequence_min"] = 200 * args.eval_slots / rate / 60
                results.append(row)
                print(
                    f"{name:3s} {model:5s} p={p:<6} filterpy {ref:7.0f} steps/s | stepped "
                    f"{ours:9.0f} x{ours / ref:6.1f} | sequence {seq:10.0f} x{seq / ref:7.1f} | "
                    f"200x{args.eval_slots} eval, sequence: "
                    f"{row.get('eval_sequence_min', float('nan')):6.2f} min (stepped, "
                    f"modelled: {row['eval_200x40000_model_h'] * 60:7.1f} min)",
                    flush=True,
                )
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
