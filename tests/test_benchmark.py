"""The latency benchmark on a tiny net: the rows it reports and its argument checks."""

import argparse
import json

import pytest

from effgrot_jax import benchmark, model


def test_run_reports_one_row_per_setting():
    net = model.EffGRot(embed_dim=32, depth=1, num_heads=2)
    rows = list(benchmark.run("taesd", refs=[2, 3], queries=[1, 2], repeats=20, warmup=1, random_weights=True, net=net))
    assert [(r["refs"], r["queries"]) for r in rows] == [(2, 1), (2, 2), (3, 1), (3, 2)]
    for row in rows:
        assert row["encoder"] == "taesd" and row["weights"] == "random"
        assert 0 < row["encode_ms_per_query"] and 0 < row["ms_per_query"] < 10_000
        assert row["ms_per_call"] == pytest.approx(row["ms_per_query"] * row["queries"], rel=1e-2)
        assert row["peak_mem_mb"] > 50
        json.dumps(row)


def test_rejects_too_few_repeats_and_bad_lists():
    with pytest.raises(ValueError, match="repeats"):
        next(benchmark.run("taesd", [2], [1], repeats=5, random_weights=True))
    with pytest.raises(argparse.ArgumentTypeError):
        benchmark._int_list("16,0")
