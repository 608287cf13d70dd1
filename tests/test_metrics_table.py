"""laa_rl.figures.metrics_table: a metrics dict printed as a table, checked on a hand-made case."""

from laa_rl.figures.metrics_table import table_from_metrics


def _scores(total, low, high, components):
    return {"rmse_total": total, "rmse_total_ci95": [low, high], "rmse_components": components}


def test_table_has_a_header_and_one_row_per_setting_and_estimator():
    metrics = {
        "settings": [
            {
                "label": "p=0.1,q=0.3 age",
                "estimators": {
                    "laa": _scores(1.5, 1.25, 1.75, {"p_x": 1.0, "v_x": 0.5}),
                    "hold": _scores(12.0, 11.0, 13.0, {"p_x": 10.0, "v_x": 2.0}),
                },
            },
            {
                "label": "p=0.1,q=0.3 noisy_age",
                "estimators": {"laa": _scores(2.0, 1.5, 2.5, {"p_x": 1.5, "v_x": 0.75})},
            },
        ]
    }
    header, rule, *rows = table_from_metrics(metrics).split("\n")
    assert header.split() == ["setting", "estimator", "RMSE", "95%", "CI", "p_x", "v_x"]
    assert set(rule) == {"-"} and len(rule) == len(header)
    assert [row.split() for row in rows] == [
        ["p=0.1,q=0.3", "age", "laa", "1.5", "[1.25,", "1.75]", "1", "0.5"],
        ["p=0.1,q=0.3", "age", "hold", "12", "[11,", "13]", "10", "2"],
        ["p=0.1,q=0.3", "noisy_age", "laa", "2", "[1.5,", "2.5]", "1.5", "0.75"],
    ]
    assert all(len(row) == len(header) for row in rows)  # the columns line up
