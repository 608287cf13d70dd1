"""Benchmark: the TorchRL training pipeline against a plain PyTorch loop doing the same work.

    python benchmarks/bench_train.py                  # or: python benchmarks/bench.py train
    python benchmarks/bench_train.py --profile cprofile --json out.json

Measured side by side in one process, same model (one LAA), same batch (256), one thread:

* **updates/s**: one gradient step of Algorithm 1 (sample 256 transitions, one LSTM-cell step
  from the stored state, squared residual, backward, Adam). TorchRL: ``TensorDictReplayBuffer``
  over ``LazyTensorStorage`` + ``RandomSampler``; plain: a preallocated dict of tensors indexed
  with ``torch.randint``. Sequence replay (``SliceSampler``) is timed too, for the record.
* **env-steps/s** (frames collected per second, N envs x slots): TorchRL: ``env.rollout`` of
  the ``make_env`` stack with the LAA primer, online LAA + ``RandomPolicy``, then
  ``experiences`` + ``buffer.extend``; plain: the same system step
  (``linear_vehicle_step``), the same queue (``FCFSQueue``), the age bookkeeping and the LAA
  step written out in a loop of tensors, into a preallocated ring buffer. This plain side
  bypasses the TorchRL env stack (and skips its noisy age, freshness check, action clamp,
  ``InitTracker``, primer and spec checks), so its ratio is the *full* one. The
  ``same stack`` row drives the same ``make_env`` stack by hand (``env.step`` /
  ``step_mdp``, LAA step on raw tensors, same ring): the like-for-like ratio of what is ours.

``--profile cprofile`` (or ``torch``) prints where the TorchRL pipeline spends its time.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import pstats
import time
from dataclasses import replace
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import RandomPolicy, step_mdp

from laa_rl.envs import make_env
from laa_rl.estimators.laa import LAA
from laa_rl.factories import make_replay_buffer
from laa_rl.losses import sequence_loss, transition_loss
from laa_rl.network.queue import FCFSQueue
from laa_rl.settings import TrainSettings
from laa_rl.systems.linear_vehicle import linear_vehicle_step
from laa_rl.train import experiences

FIELDS = {"prev": 4, "y_tilde": 6, "age": 2, "h": 64, "c": 64, "target": 4}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num-envs", type=int, default=32)
    ap.add_argument("--chunk-len", type=int, default=50)
    ap.add_argument("--collect-chunks", type=int, default=20, help="chunks timed per side")
    ap.add_argument("--updates", type=int, default=400, help="gradient steps timed per side")
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3, help="best of this many timings")
    ap.add_argument("--profile", choices=["none", "cprofile", "torch"], default="none")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    return ap.parse_args(argv)


def train_settings(**changes) -> TrainSettings:
    """The quick preset's train settings (``conf/train/quick.yaml``) with ``changes``."""
    conf = Path(__file__).resolve().parents[1] / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(config_name="config")
    return replace(TrainSettings.from_config(cfg.train), **changes)


def best_rate(fn, work: float, repeats: int) -> float:
    """``work / seconds`` of the fastest of ``repeats`` calls of ``fn``."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return work / best


# --------------------------------------------------------------------------- TorchRL side
def torchrl_pipeline(args):
    env = make_env(
        {"name": "linear_vehicle"},
        {"mode": "fixed", "p": 0.1, "q": 0.3},
        {"known_control": False},
        num_envs=args.num_envs,
        seed=0,
    )
    laa = LAA(6, 4, invariant_components=[0, 1])
    env.append_transform(laa.make_tensordict_primer())
    policy = TensorDictSequential(laa, RandomPolicy(env.action_spec))
    buffer = make_replay_buffer(
        train_settings(buffer_size=1_000_000, replay="transition", batch_size=args.batch_size)
    )
    state = {"td": env.reset(), "segments": 0}

    def collect(chunks: int) -> None:
        for _ in range(chunks):
            with torch.no_grad():
                roll = env.rollout(
                    args.chunk_len,
                    policy,
                    tensordict=state["td"],
                    auto_reset=False,
                    break_when_any_done=False,
                )
            state["td"] = step_mdp(roll[..., -1])
            buffer.extend(experiences(laa, roll, state["segments"]))
            state["segments"] += args.num_envs

    return env, laa, buffer, collect


def torchrl_updates(laa, buffer, opt, n: int) -> None:
    for _ in range(n):
        loss = transition_loss(laa, buffer.sample())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()


# --------------------------------------------------------------------------- plain side
class PlainCollector:
    """The env stack and the online LAA as plain tensor code, into a preallocated ring."""

    def __init__(self, laa: LAA, num_envs: int, capacity: int, seed: int = 0) -> None:
        self.laa, self.n = laa, num_envs
        self.gen = torch.Generator().manual_seed(seed)
        self.queue = FCFSQueue(num_envs, (6,), 0.1, 0.3, seed=seed + 1)
        self.ring = {k: torch.zeros(capacity, d) for k, d in FIELDS.items()}
        self.capacity, self.cursor, self.size = capacity, 0, 0
        x = (2 * torch.rand(num_envs, 4, generator=self.gen) - 1) * torch.tensor(
            [1000.0, 1000.0, 10.0, 10.0]
        )
        self.y = torch.cat([x, torch.zeros(num_envs, 2)], -1)
        self.y_tilde, self.stamp = self.y.clone(), torch.zeros(num_envs)
        self.t = 0
        self.prev = self.y[:, :4].clone()
        self.h = torch.zeros(num_envs, 64)
        self.c = torch.zeros(num_envs, 64)

    def write(self, **cols: torch.Tensor) -> None:
        idx = (self.cursor + torch.arange(self.n)) % self.capacity
        for k, v in cols.items():
            self.ring[k][idx] = v
        self.cursor = (self.cursor + self.n) % self.capacity
        self.size = min(self.size + self.n, self.capacity)

    @torch.no_grad()
    def collect(self, slots: int) -> None:
        noise_std = 0.2**0.5
        for _ in range(slots):
            age = (self.t - self.stamp).unsqueeze(-1).expand(-1, 2)
            est, h, c = self.laa.step(self.prev, self.y_tilde, age, self.h, self.c)
            self.write(
                prev=self.prev,
                y_tilde=self.y_tilde,
                age=age,
                h=self.h,
                c=self.c,
                target=self.y[:, :4],
            )
            self.prev, self.h, self.c = est, h, c
            u = (2 * torch.rand(self.n, 2) - 1) * 3.0  # RandomPolicy: torch's global RNG
            noise = torch.randn(self.n, 4, generator=self.gen) * noise_std
            x = linear_vehicle_step(self.y[:, :4], u, noise)
            self.y = torch.cat([x, u], -1)
            self.t += 1
            got = self.queue.step(self.y)
            self.y_tilde = torch.where(got.delivered[:, None], got.payload, self.y_tilde)
            self.stamp = torch.where(got.delivered, got.stamp.float(), self.stamp)


class PlainStackCollector:
    """Like-for-like plain side: the same ``make_env`` stack driven by hand.

    A Python loop of ``env.step`` / ``step_mdp`` with the LAA step on raw tensors and the
    same ``RandomPolicy`` draw, into the preallocated ring of :class:`PlainCollector`. It
    does every piece of env-stack work the TorchRL side does (system, queue, age and noisy
    age, ``InitTracker``, spec checks), so the ratio against it isolates what is ours:
    ``env.rollout``, the LAA as a TensorDict module, ``experiences`` and ``buffer.extend``.
    """

    def __init__(self, laa: LAA, num_envs: int, capacity: int, seed: int = 0) -> None:
        self.env = make_env(
            {"name": "linear_vehicle"},
            {"mode": "fixed", "p": 0.1, "q": 0.3},
            {"known_control": False},
            num_envs=num_envs,
            seed=seed,
        )
        self.laa, self.n = laa, num_envs
        self.ring = PlainCollector.__new__(PlainCollector)
        self.ring.ring = {k: torch.zeros(capacity, d) for k, d in FIELDS.items()}
        self.ring.n, self.ring.capacity, self.ring.cursor, self.ring.size = num_envs, capacity, 0, 0
        self.td = self.env.reset()
        y_tilde = self.td["received_measurement"]
        self.prev = y_tilde[:, :4].clone()
        self.h = torch.zeros(num_envs, 64)
        self.c = torch.zeros(num_envs, 64)
        self.low, self.high = -3.0, 3.0

    @torch.no_grad()
    def collect(self, slots: int) -> None:
        td = self.td
        for _ in range(slots):
            y_tilde, age = td["received_measurement"], td["age"]
            est, h, c = self.laa.step(self.prev, y_tilde, age, self.h, self.c)
            self.ring.write(
                prev=self.prev,
                y_tilde=y_tilde,
                age=age,
                h=self.h,
                c=self.c,
                target=td["measurement"][:, :4],
            )
            self.prev, self.h, self.c = est, h, c
            td["action"] = (2 * torch.rand(self.n, 2) - 1) * 3.0
            td = step_mdp(self.env.step(td))
        self.td = td


def plain_updates(laa, ring, size, opt, n: int, batch: int) -> None:
    for _ in range(n):
        idx = torch.randint(size, (batch,))
        b = {k: v[idx] for k, v in ring.items()}
        est, _, _ = laa.step(b["prev"], b["y_tilde"], b["age"], b["h"], b["c"])
        loss = (est - b["target"]).pow(2).sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()


# --------------------------------------------------------------------------- main
def profile_pipeline(args, laa, buffer, collect, opt) -> str:
    if args.profile == "torch":
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CPU]) as prof:
            collect(2)
            torchrl_updates(laa, buffer, opt, 50)
        return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15)
    pr = cProfile.Profile()
    pr.enable()
    collect(4)
    torchrl_updates(laa, buffer, opt, 100)
    pr.disable()
    out = io.StringIO()
    pstats.Stats(pr, stream=out).sort_stats("tottime").print_stats(18)
    return out.getvalue()


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmark, print a table; returns the numbers."""
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    env, laa, buffer, collect = torchrl_pipeline(args)
    collect(max(1, 20_000 // (args.num_envs * args.chunk_len)))  # warm up + fill the buffer
    frames = args.num_envs * args.chunk_len * args.collect_chunks
    results = {"torchrl": {}, "plain": {}}
    results["torchrl"]["env_steps_per_s"] = best_rate(
        lambda: collect(args.collect_chunks), frames, args.repeats
    )

    plain_laa = LAA(6, 4, invariant_components=[0, 1])
    plain_laa.load_state_dict(laa.state_dict())
    plain = PlainCollector(plain_laa, args.num_envs, capacity=1_000_000)
    plain.collect(args.chunk_len)
    results["plain"]["env_steps_per_s"] = best_rate(
        lambda: plain.collect(args.chunk_len * args.collect_chunks), frames, args.repeats
    )
    stack = PlainStackCollector(plain_laa, args.num_envs, capacity=1_000_000)
    stack.collect(args.chunk_len)
    results["plain_stack"] = {
        "env_steps_per_s": best_rate(
            lambda: stack.collect(args.chunk_len * args.collect_chunks), frames, args.repeats
        )
    }

    # same data on both sides for the updates: copy the TorchRL storage into the ring
    stored = buffer.storage[: len(buffer)]
    ring = {k: stored[k].clone() for k in FIELDS}
    opt_rl = torch.optim.Adam(laa.parameters(), lr=1e-4, weight_decay=1e-3)
    opt_plain = torch.optim.Adam(plain_laa.parameters(), lr=1e-4, weight_decay=1e-3)
    torchrl_updates(laa, buffer, opt_rl, 20)
    plain_updates(plain_laa, ring, len(buffer), opt_plain, 20, args.batch_size)
    results["torchrl"]["updates_per_s"] = best_rate(
        lambda: torchrl_updates(laa, buffer, opt_rl, args.updates), args.updates, args.repeats
    )
    results["plain"]["updates_per_s"] = best_rate(
        lambda: plain_updates(
            plain_laa, ring, len(buffer), opt_plain, args.updates, args.batch_size
        ),
        args.updates,
        args.repeats,
    )

    seq_buffer = make_replay_buffer(
        train_settings(
            buffer_size=1_000_000,
            replay="sequence",
            batch_size=args.batch_size,
            seq_len=32,
            burn_in=8,
            chunk_len=args.chunk_len,
        )
    )
    seq_buffer.extend(stored)

    def seq_updates(n: int = 40) -> None:
        for _ in range(n):
            loss = sequence_loss(laa, seq_buffer.sample(), 32, 8, False)
            opt_rl.zero_grad(set_to_none=True)
            loss.backward()
            opt_rl.step()

    results["torchrl"]["sequence_updates_per_s"] = best_rate(seq_updates, 40, args.repeats)
    ratios = {k: results["torchrl"][k] / results["plain"][k] for k in results["plain"]}
    results["ratio_torchrl_over_plain"] = ratios
    results["config"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}

    print(f"{'metric':<22} {'torchrl':>10} {'plain':>10} {'ratio':>7}")
    for k in ("updates_per_s", "env_steps_per_s"):
        tr, pl = results["torchrl"][k], results["plain"][k]
        print(f"{k:<22} {tr:>10.1f} {pl:>10.1f} {ratios[k]:>7.2f}")
    tr, st = results["torchrl"]["env_steps_per_s"], results["plain_stack"]["env_steps_per_s"]
    ratios["env_steps_per_s_same_stack"] = tr / st
    print(f"{'env_steps (same stack)':<22} {tr:>10.1f} {st:>10.1f} {tr / st:>7.2f}")
    seq = results["torchrl"]["sequence_updates_per_s"]
    print(f"{'sequence_updates_per_s':<22} {seq:>10.1f}")
    if args.profile != "none":
        results["profile"] = profile_pipeline(args, laa, buffer, collect, opt_rl)
        print(results["profile"])
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return results


if __name__ == "__main__":
    main()
