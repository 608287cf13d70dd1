"""The LAA's LSTM cell: the public ``nn.LSTMCell`` call against torch's private kernel.

``LAA.step`` calls its cell as ``self.lstm(x, (h, c))``. The private ``torch._VF.lstm_cell``
(the kernel ``nn.LSTMCell.forward`` calls after its argument checks) skips the module's
per-call overhead; this measures what that is worth where the LAA spends its time:

* ``train step``: one gradient step of Algorithm 1 at batch 256 (features, one cell step from
  zero state, FC1/FC2, squared error, backward, Adam);
* ``online step``: one slot of the online LAA during collection (no grad) at batch 128 (the
  quick preset's ``num_envs``);
* ``sequence``: ``LAA.filter_sequence`` over ``T`` slots (no grad) at the evaluation's batch
  sizes (200 and 1024 episodes).

Both variants run in the same process, in alternating rounds, in CPU time with one torch
thread; each keeps its best round. Read the ratio ``private / public`` (time per call).

    python benchmarks/lstm_cell.py [--rounds 5] [--slots 200]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F
from tensordict import TensorDict

from laa_rl import keys
from laa_rl.estimators import LAA


def private_step(self: LAA, prev, y_tilde, age, h, c):
    """``LAA.step`` with the cell and linears called through torch's private kernels."""
    x = self.features(prev, y_tilde, age)
    lead = x.shape[:-1]
    h, c = torch._VF.lstm_cell(
        x.reshape(-1, x.shape[-1]),
        (h.reshape(-1, self.hidden_size), c.reshape(-1, self.hidden_size)),
        self.lstm.weight_ih,
        self.lstm.weight_hh,
        self.lstm.bias_ih,
        self.lstm.bias_hh,
    )
    hidden = torch.relu(F.linear(h, self.fc1.weight, self.fc1.bias))
    out = F.linear(hidden, self.fc2.weight, self.fc2.bias)
    h, c = h.reshape(*lead, self.hidden_size), c.reshape(*lead, self.hidden_size)
    return self.decode(out.reshape(*lead, self.target_dim), y_tilde, age), h, c


def make_laa() -> LAA:
    torch.manual_seed(0)
    return LAA(6, 4, angle_components=[], invariant_components=[0, 1])


def train_step(laa: LAA, batch: int) -> Callable[[], None]:
    gen = torch.Generator().manual_seed(0)
    prev, target = torch.randn(batch, 4, generator=gen), torch.randn(batch, 4, generator=gen)
    y_tilde, age = torch.randn(batch, 6, generator=gen), torch.rand(batch, 2, generator=gen)
    zeros = torch.zeros(batch, laa.hidden_size)
    opt = torch.optim.Adam(laa.parameters(), lr=1e-4, weight_decay=1e-3)

    def run() -> None:
        estimate = laa.step(prev, y_tilde, age * 50, zeros, zeros)[0]
        loss = (estimate - target).pow(2).sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return run


def online_step(laa: LAA, envs: int) -> Callable[[], None]:
    gen = torch.Generator().manual_seed(2)
    prev, y_tilde = torch.randn(envs, 4, generator=gen), torch.randn(envs, 6, generator=gen)
    age, zeros = torch.rand(envs, 2, generator=gen) * 50, torch.zeros(envs, laa.hidden_size)

    def run() -> None:
        with torch.no_grad():
            laa.step(prev, y_tilde, age, zeros, zeros)

    return run


def sequence(laa: LAA, envs: int, slots: int) -> Callable[[], None]:
    gen = torch.Generator().manual_seed(1)
    is_init = torch.zeros(envs, slots, 1, dtype=torch.bool)
    is_init[:, 0] = True
    td = TensorDict(
        {
            keys.RECEIVED_MEASUREMENT: torch.randn(envs, slots, 6, generator=gen),
            keys.AGE: torch.randint(0, 30, (envs, slots, 2), generator=gen).float(),
            keys.RECEIVED: torch.rand(envs, slots, 1, generator=gen) < 0.1,
            keys.IS_INIT: is_init,
        },
        [envs, slots],
    )

    def run() -> None:
        with torch.no_grad():
            laa.filter_sequence(td.clone(False))

    return run


def best_times(cases: dict[str, Callable[[LAA], Callable[[], None]]], rounds: int, reps: int):
    public_step = LAA.step
    laas = {"public": make_laa(), "private": make_laa()}
    best = {(case, v): float("inf") for case in cases for v in laas}
    runs = {(case, v): make(laas[v]) for case, make in cases.items() for v in laas}
    for _ in range(rounds):
        for (case, variant), run in runs.items():
            LAA.step = public_step if variant == "public" else private_step
            run()  # warm-up
            start = time.process_time()
            for _ in range(reps):
                run()
            best[case, variant] = min(best[case, variant], (time.process_time() - start) / reps)
    LAA.step = public_step
    return best


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--slots", type=int, default=200, help="slots per sequence")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    cases = {
        "train step, batch 256": (lambda laa: train_step(laa, 256), 50),
        "online step, batch 128": (lambda laa: online_step(laa, 128), 200),
        f"sequence 200 x {args.slots}": (lambda laa: sequence(laa, 200, args.slots), 2),
        f"sequence 1024 x {args.slots}": (lambda laa: sequence(laa, 1024, args.slots), 1),
    }
    best = {}
    for case, (make, reps) in cases.items():
        best.update(best_times({case: make}, args.rounds, reps))
    print(f"{'case':<28} {'public ms':>10} {'private ms':>11} {'private / public':>17}")
    for case in cases:
        pub, priv = best[case, "public"] * 1e3, best[case, "private"] * 1e3
        print(f"{case:<28} {pub:>10.3f} {priv:>11.3f} {priv / pub:>17.3f}")


if __name__ == "__main__":
    main()
