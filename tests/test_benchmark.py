"""The latency benchmark on a tiny net: the rows it reports and its argument checks."""

import argparse
import json

import jax
import numpy as np
import pytest

from effgrot_jax import benchmark, encoders, model, predictor, runtime, segmenter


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


def test_interleaved_timing_goes_round_robin():
    order = []
    calls = [lambda name=name: order.append(name) for name in "ab"]
    times = benchmark.interleaved_ms(calls, repeats=4, warmup=1, rounds=2)
    assert order == ["a", "b"] + ["a", "a", "b", "b"] * 2
    assert [t.shape for t in times] == [(4,), (4,)] and all((t >= 0).all() for t in times)
    with pytest.raises(ValueError, match="rounds"):
        benchmark.interleaved_ms(calls, repeats=1, warmup=0, rounds=2)


def test_interleaved_timing_reports_each_round_on_stderr_when_asked(capsys):
    calls = [lambda: None]
    benchmark.interleaved_ms(calls, repeats=3, warmup=0, rounds=3)
    assert capsys.readouterr().err == ""
    benchmark.interleaved_ms(calls, repeats=3, warmup=0, rounds=3, progress=True)
    lines = capsys.readouterr().err.splitlines()
    assert [line.split(" of ")[0] for line in lines] == [f"timing: round {r}/3" for r in (1, 2, 3)]


def test_table_has_one_line_per_implementation_and_a_column_per_query_count():
    row = {
        "implementation": "A",
        "encoder": "taesd",
        "weights": "random",
        "net": "n",
        "refs": 64,
        "min_ms_per_query": 1.0,
        "encode_ms_per_query": 0.5,
        "peak_mem_mb": 1.0,
        "repeats": 20,
        "rounds": 4,
        "xla_flags": "",
        "load_avg_1min": [1.0, 1.0],
    }
    rows = [{**row, "queries": q, "ms_per_query": 10.0 / q} for q in (1, 30)] + [
        {**row, "implementation": "B", "queries": 30, "ms_per_query": 2.0}
    ]
    lines = benchmark.format_table(rows).splitlines()
    assert "batch of 30" in lines[0] and lines[2].startswith("| A |") and lines[3].startswith("| B |")
    assert "| 10.00 | 0.33 |" in lines[2] and "|  | 2.00 |" in lines[3]


def test_shipped_setting_predicts_rotations():
    settings = benchmark.shipped_settings([2], [1], (1, 2))
    if not settings:
        pytest.skip("the shipped model's TAEF2 weights are not on this machine")
    rows = {setting.row["implementation"]: setting.row["encoder"] for setting in settings}
    # the shipped default has a segmenter: its rows, the same model without it, and its queries at the other symmetries asked
    shipped_symmetries = segmenter.for_queries(segmenter.load(benchmark.SHIPPED)).symmetries
    averaged = {f"effgrot-jax shipped, segmenter x{n}": "taef2+segmenter" for n in (1, 2) if n != shipped_symmetries}
    assert rows == {"effgrot-jax shipped": "taef2+segmenter", "effgrot-jax shipped, no segmenter": "taef2", **averaged}
    for setting in settings:
        R = np.asarray(setting.call())
        np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)


def test_peer_rows_are_left_out_with_a_note_when_the_script_is_missing(monkeypatch, tmp_path, capsys):
    monkeypatch.setattr(benchmark, "PEER", tmp_path / "absent.py")
    assert benchmark.peer_settings([2], [1]) == []
    assert "no PyTorch peer" in capsys.readouterr().err


def test_bfloat16_variant_casts_weights_and_stays_close_to_float32():
    encoder, net = encoders.random_encoder("taesd", 0), model.EffGRot(embed_dim=32, depth=1, num_heads=2)
    variables = model.init_variables(net, jax.random.key(0), (8, 8, 4))
    (reference,) = benchmark.jax_settings("f32", predictor.Predictor(net, variables, encoder), "random", [3], [2])
    for encoder_too in (False, True):
        bf16_net, bf16_variables, bf16_encoder = benchmark.bfloat16_variant(net, variables, encoder, encoder_too)
        assert bf16_net.dtype == "bfloat16" and bf16_variables["params"]["latent_proj"]["kernel"].dtype == "bfloat16"
        assert (next(iter(bf16_encoder.params.values())).dtype == "bfloat16") == encoder_too
        bundle = predictor.Predictor(bf16_net, bf16_variables, bf16_encoder)
        (setting,) = benchmark.jax_settings("bf16", bundle, "random", [3], [2])
        R, R32 = np.asarray(setting.call()), np.asarray(reference.call())
        assert R.dtype == np.float32 and 0 < np.abs(R - R32).max() < 0.1


def test_variant_rows_compute_what_the_predictor_computes():
    encoder, net = encoders.random_encoder("taesd", 0), model.EffGRot(embed_dim=32, depth=1, num_heads=2)
    bundle = predictor.Predictor(net, model.init_variables(net, jax.random.key(0), (8, 8, 4)), encoder)
    (plain,) = benchmark.jax_settings("a", bundle, "random", [3], [2])
    (variant,) = benchmark.jax_settings("b", bundle, "random", [3], [2], runtime.JAX_DEFAULT_OPTIONS)
    np.testing.assert_allclose(variant.call(), plain.call(), atol=1e-4)


def test_run_with_variants_labels_every_row():
    net = model.EffGRot(embed_dim=32, depth=1, num_heads=2)
    rows = benchmark.run(
        "taesd",
        [2],
        [1],
        repeats=20,
        warmup=1,
        random_weights=True,
        net=net,
        rounds=2,
        xla_variants=True,
        bf16_variants=True,
    )
    assert [r["implementation"] for r in rows] == ["effgrot-jax"] + [
        f"effgrot-jax, {label}" for label in [*benchmark.XLA_VARIANTS, *benchmark.BFLOAT16_VARIANTS]
    ]
