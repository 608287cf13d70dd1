"""The online error bar: the table by age (bins, lookup, file), measured at evaluation time,
and its calibration: on other held-out episodes the RMSE per age bin is within 10% of the
stored one wherever the bins hold enough samples."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from _online_replay import rollout

from laa_rl.error_by_age import measure_error_tables, write_error_by_age
from laa_rl.online import ERROR_FILE_NAME, ErrorByAge, OnlineEstimator, read_error_file
from laa_rl.online.error_table import bin_edges, table_from_samples, write_error_file
from laa_rl.online.models import checkpoint_of_name, estimator_from_checkpoint, model_config
from laa_rl.storage.checkpoint import load_checkpoint

LV = "fig4_age_vs_noage/linear_vehicle_pq-q03_p01_estimator.use_age-True"
K = 4.5  # standard errors (CONTRIBUTING)


def test_bins_are_one_slot_wide_then_grow_and_cover_every_age():
    assert bin_edges(5) == [0, 1, 2, 3, 4, 5, 6]
    edges = bin_edges(40)
    assert edges[:9] == list(range(9)) and edges[-1] == 41
    widths = [b - a for a, b in zip(edges, edges[1:], strict=False)]
    assert widths[:-1] == sorted(widths[:-1]) and max(widths) > 1


def test_table_from_samples_is_the_rmse_of_each_bin():
    age = torch.tensor([0, 0, 1, 1, 1, 2, 7])
    sq = torch.tensor([[1.0], [3.0], [4.0], [4.0], [4.0], [9.0], [16.0]])
    table = table_from_samples(sq, age, ["x"], min_count=2)
    # bins [0,1) 2 samples, [1,2) 3, then [2,3) has 1 < 2: merged with the rest [2, 8)
    assert table.age_lo.tolist() == [0, 1, 2] and table.age_hi.tolist() == [1, 2, 8]
    assert table.count.tolist() == [2, 3, 2]
    expected = [math.sqrt(2.0), 2.0, math.sqrt(12.5)]
    assert table.rmse[:, 0].tolist() == pytest.approx(expected)
    # lookup: the bin holding the age, the last bin past the end
    at = table.at(torch.tensor([0, 1, 5, 7, 100]))[:, 0].tolist()
    assert at == pytest.approx([expected[0], expected[1], expected[2], expected[2], expected[2]])


def test_the_file_round_trips_and_reaches_the_online_estimate(tmp_path):
    table = ErrorByAge(
        torch.tensor([0, 2]),
        torch.tensor([2, 5]),
        torch.tensor([[0.5, 1.0], [2.0, 4.0]]),
        torch.tensor([10, 10]),
        ("a", "b"),
    )
    write_error_file(tmp_path / ERROR_FILE_NAME, {"components": ["a", "b"]}, {"hold": table})
    json.loads((tmp_path / ERROR_FILE_NAME).read_text())  # strict JSON
    back = read_error_file(tmp_path / ERROR_FILE_NAME)["tables"]["hold"]
    assert torch.equal(back.rmse, table.rmse) and back.components == ("a", "b")
    from laa_rl.estimators import HoldEstimator

    online = OnlineEstimator(HoldEstimator(2, 3), dt=0.1, error_table=back)
    online.receive([1.0, 1.0, 0.0], 0.0)
    assert online.estimate(0.1).error.tolist() == [0.5, 1.0]  # age 1
    assert online.estimate(0.3).error.tolist() == [2.0, 4.0]  # age 3
    with pytest.raises(ValueError, match="rmse has shape"):
        ErrorByAge(table.age_lo, table.age_hi, table.rmse[:, :1], table.count, ("a", "b"))


def _model():
    path = checkpoint_of_name(LV)
    laa, _ = estimator_from_checkpoint(path)
    return model_config(load_checkpoint(path), path), laa


def test_the_stored_error_is_calibrated_on_other_held_out_episodes():
    cfg, laa = _model()
    episodes, slots = 768, 400
    _, tables = measure_error_tables(cfg, laa, num_episodes=episodes, episode_len=slots, seed=21)
    stored = tables["laa"]
    # other held-out episodes (another seed), scored here independently of the table code
    td = rollout(
        "linear_vehicle", 0.1, 0.3, known_control=False, envs=episodes, slots=slots, seed=22
    )
    with torch.no_grad():
        estimate = laa.filter_sequence(td.clone())["estimate"].double()
    sq = (estimate - td["measurement"][..., :4].double()).pow(2)  # [E, T, 4]
    age = td["age"][..., 0].long()
    tested = torch.zeros(4)  # samples in the bins tested, per component
    for b in range(stored.count.numel()):
        inside = (age >= stored.age_lo[b]) & (age < stored.age_hi[b])  # [E, T]
        n_e = inside.sum(1).double()  # per-episode samples and sums: episodes are i.i.d.
        s_e = (sq * inside[..., None]).sum(1)  # [E, 4]
        if n_e.sum() < 2:
            continue
        mse = s_e.sum(0) / n_e.sum()
        # standard error of a ratio of sums over episodes, relative to the MSE
        rel_se = ((s_e - mse * n_e[:, None]).pow(2).sum(0).sqrt() / n_e.sum()) / mse
        # the stored MSE's error is alike, scaled by its sample count; sqrt halves both
        rel_se_ratio = 0.5 * rel_se * math.sqrt(1.0 + float(n_e.sum() / stored.count[b]))
        enough = K * rel_se_ratio <= 0.10
        ratio = mse.sqrt() / stored.rmse[b]
        assert bool(((ratio - 1).abs() <= 0.10)[enough].all()), (b, ratio, rel_se_ratio)
        tested += enough * n_e.sum()
    # the bins with enough samples hold most of the samples, for every component
    assert bool((tested >= 0.5 * episodes * slots).all()), tested / (episodes * slots)


def test_the_evaluation_hook_writes_the_file_and_a_summary(tmp_path):
    cfg, laa = _model()
    cfg.eval.num_episodes, cfg.eval.episode_len = 4, 300
    summary = write_error_by_age(cfg, laa, tmp_path)
    body = read_error_file(tmp_path / ERROR_FILE_NAME)
    assert summary["file"] == ERROR_FILE_NAME and set(summary["estimators"]) == set(body["tables"])
    assert "laa" in body["tables"] and "hold" in body["tables"]
    assert body["num_episodes"] == 4 and body["episode_len"] == 300
    assert int(sum(body["tables"]["laa"].count)) == 4 * 300
    assert "not a posterior" in summary["meaning"]


def test_every_reference_model_ships_its_error_table():
    index = Path(__file__).resolve().parents[1] / "outputs" / "reference" / "models.json"
    entries = json.loads(index.read_text())
    for entry in entries:
        path = checkpoint_of_name(entry["name"])
        body = read_error_file(path.parent / ERROR_FILE_NAME)
        assert body["system"] == entry["system"], entry["name"]
        network = {k: body["network"][k] for k in entry["network"]}  # its training network
        assert network == entry["network"], entry["name"]
        table = body["tables"]["laa"]
        assert int(table.count.sum()) == body["num_episodes"] * body["episode_len"]
        assert bool((table.rmse > 0).all()) and bool(torch.isfinite(table.rmse).all())
    online = OnlineEstimator.from_name(LV)
    online.receive(torch.zeros(6), 0.0)
    error = online.estimate(0.5).error  # age 5: the table's bin [5, 6)
    stored = read_error_file(checkpoint_of_name(LV).parent / ERROR_FILE_NAME)["tables"]["laa"]
    assert error.tolist() == stored.rmse[5].tolist() and stored.age_lo[5] == 5
