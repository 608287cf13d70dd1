"""Trace replay: the loaders on hand-written files (quantisation, merged rows, every refused
file naming the file, row and value), the replay against the trace from each env's offset,
a delivery-opportunity trace as the service process, and the shipped traces regenerated."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from laa_rl.network import FCFS, Blocking, PacketTrace
from laa_rl.network.traces import load_opportunity_trace, load_packet_trace

ROOT = Path(__file__).resolve().parents[1]


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_packet_log_is_quantised_to_the_slot(tmp_path):
    path = _write(
        tmp_path,
        "log.csv",
        "sent_at,received_at\n"
        "10.00,10.05\n"  # slot 0, delivered in its own slot
        "10.30,10.62\n"  # slot 3 -> received in slot 6: delay 3
        "10.35,10.41\n"  # slot 3 again: merged, the one received first kept (delay 1)
        "10.50,\n"  # slot 5, lost
        "10.70,11.00\n",  # slot 7 -> delay 3 (floor(110.0) - floor(107.0))
    )
    trace = load_packet_trace(path, 0.1)
    assert trace.sent.tolist() == [True, False, False, True, False, True, False, True]
    assert trace.delay[trace.sent].tolist() == [0, 1, 0, 3]
    assert trace.lost[trace.sent].tolist() == [False, False, True, False]
    assert trace.merged_rows == 1


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "is empty"),
        ("sent_at,received_at\n", "no packet rows"),
        ("sent,received\n1,2\n", "lacks the column"),
        ("sent_at,received_at\n1.0,1.5\nabc,2\n", "row 3: sent_at='abc' is not a number"),
        ("sent_at,received_at\n2.0,2.5\n1.0,1.5\n", "row 3: sent_at=1.0 is smaller"),
        ("sent_at,received_at\n1.0,0.5\n", "row 2: received_at=0.5 < sent_at=1.0"),
    ],
)
def test_bad_packet_logs_are_refused_naming_file_row_value(tmp_path, text, message):
    path = _write(tmp_path, "bad.csv", text)
    with pytest.raises(ValueError, match=message) as err:
        PacketTrace(path=str(path), dt=0.1)
    assert str(path) in str(err.value)


def test_mahimahi_trace_and_its_refusals(tmp_path):
    path = _write(tmp_path, "up.txt", "0\n5\n130\n250\n400\n")
    assert load_opportunity_trace(path, 0.1).tolist() == [True, True, True, False]
    for text, message in [
        ("3\nx\n", "row 2: 'x' is not an integer"),
        ("30\n20\n", "row 2: 20 ms is smaller"),
        ("10\n50\n", "shorter than one slot"),
    ]:
        with pytest.raises(ValueError, match=message):
            load_opportunity_trace(_write(tmp_path, "bad.txt", text), 0.1)
    with pytest.raises(ValueError, match="does not exist"):
        load_opportunity_trace(tmp_path / "none.txt", 0.1)


def test_replay_follows_the_trace_from_each_envs_offset_and_wraps(tmp_path):
    rows = ["sent_at,received_at"] + [
        f"{k * 0.1:.2f}," if k % 5 == 4 else f"{k * 0.1:.2f},{k * 0.1 + (k % 3) * 0.1:.2f}"
        for k in range(23)
    ]
    model = PacketTrace(path=str(_write(tmp_path, "t.csv", "\n".join(rows) + "\n")), dt=0.1)
    network = model.build(6, (), rates={"p": 0.5, "q": 0.5}, seed=0)
    offset = network.trace_offset.clone()
    slots = 60  # wraps around the 23-slot trace twice
    stamps = torch.stack([network.step(torch.zeros(6)).stamp for _ in range(slots)])
    for env in range(6):
        want = [-1] * slots
        for slot in range(1, slots + 1):
            row = (int(offset[env]) + slot - 1) % 23
            if row % 5 != 4 and slot + row % 3 <= slots:
                want[slot + row % 3 - 1] = slot
        assert stamps[:, env].tolist() == want
    assert int(network.lost.sum()) > 0
    assert len(set(offset.tolist())) > 1  # the envs play from different offsets


def test_an_opportunity_trace_is_the_service_process(tmp_path):
    path = _write(tmp_path, "op.txt", "\n".join(str(ms) for ms in (100, 400, 500, 900, 1000)))
    for model in (FCFS(service_trace=str(path), dt=0.1), Blocking(service_trace=str(path), dt=0.1)):
        network = model.build(4, (), rates={"p": 0.9, "q": 0.5}, seed=0)
        offset = network.trace_offset
        for slot in range(1, 41):
            delivered = network.step(torch.zeros(4)).delivered
            opportunity = (
                torch.tensor([0, 1, 4, 5, 9]).eq(((offset + slot - 1) % 10)[:, None]).any(1)
            )
            assert bool((delivered <= opportunity).all())
        assert int(network.deliveries.sum()) > 20


@pytest.mark.parametrize("kind", ["trace", "loss"])
def test_the_planned_infinite_queue_equals_its_slot_recursion(tmp_path, kind):
    """FCFS with a service trace or losses plans its blocks; a step naming every env as
    active takes the slot-by-slot recursion instead, on the same coins: the same slots."""
    path = _write(tmp_path, "op.txt", "\n".join(str(ms) for ms in (100, 400, 500, 900, 1000)))
    model = FCFS(service_trace=str(path), dt=0.1) if kind == "trace" else FCFS(loss=0.2)
    rates = {"p": 0.4, "q": 0.5, "allow_unstable": True}
    planned, recursion = (model.build(6, (2,), rates=rates, seed=2) for _ in range(2))
    every = torch.ones(6, dtype=torch.bool)
    for slot in range(1, 121):
        payload = torch.full((6, 2), float(slot))
        a, b = planned.step(payload), recursion.step(payload, active=every)
        assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True)), f"slot {slot}"
        if slot % 37 == 0:  # a partial reset plans the rest of the block again
            mask = torch.tensor([True, False, False, True, False, True])
            planned.reset(mask), recursion.reset(mask)
    assert int(planned.deliveries.sum()) > 50 and torch.equal(planned.length, recursion.length)


def test_the_shipped_traces_are_what_the_script_makes(tmp_path):
    subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "make_trace.py"), "--out", str(tmp_path)],
        check=True,
        capture_output=True,
    )
    for name in ("link.csv", "opportunities.txt"):
        assert (tmp_path / name).read_text() == (ROOT / "examples" / "traces" / name).read_text()
    load_packet_trace(ROOT / "examples" / "traces" / "link.csv", 0.1)
    load_opportunity_trace(ROOT / "examples" / "traces" / "opportunities.txt", 0.1)


def test_a_partial_reset_replays_from_a_new_offset(tmp_path):
    """Mid-block: the reset env restarts from its new offset, the others go on in line."""
    rows = ["sent_at,received_at"] + [f"{k * 0.1:.2f},{k * 0.1:.2f}" for k in range(0, 40, 3)]
    model = PacketTrace(path=str(_write(tmp_path, "t.csv", "\n".join(rows) + "\n")), dt=0.1)
    network = model.build(5, (), rates={"p": 0.5, "q": 0.5}, seed=3)
    for _ in range(7):
        network.step(torch.zeros(5))
    mask = torch.tensor([True, False, True, False, False])
    network.reset(mask)
    offset, start = network.trace_offset.clone(), network.slot.clone()
    period = 40  # slots 0, 3, ..., 39
    for _ in range(30):
        stamp = network.step(torch.zeros(5)).stamp
        rows = (offset + network.slot - 1) % period  # delay 0: sent and delivered at once
        assert torch.equal(stamp >= 0, rows % 3 == 0)
    assert torch.equal(start[mask], torch.zeros(2, dtype=torch.int64))


def test_a_trace_loss_and_an_erasure_in_one_slot_both_count(tmp_path):
    # every third packet is lost in the trace, the others arrive after one slot, and the
    # erasure channel takes every delivered packet: a slot then loses the trace's packet and
    # the one leaving, and the conservation law holds only if both count.
    rows = ["sent_at,received_at"] + [
        f"{k * 0.1:.2f}," if k % 3 == 0 else f"{k * 0.1:.2f},{k * 0.1 + 0.1:.2f}" for k in range(30)
    ]
    path = _write(tmp_path, "t.csv", "\n".join(rows) + "\n")
    model = PacketTrace(path=str(path), dt=0.1, loss=1.0)
    for steps in ("planned", "partial"):
        network = model.build(4, (), rates={"p": 0.5, "q": 0.5}, seed=1)
        active = torch.tensor([True, True, True, False]) if steps == "partial" else None
        for _ in range(45):
            network.step(torch.zeros(4), active=active)
        assert int(network.deliveries.sum()) == 0
        held = network.arrivals - network.deliveries - network.dropped - network.lost
        assert held.tolist() == network.length.tolist()
        assert (held >= 0).all() and (held <= 1).all()
