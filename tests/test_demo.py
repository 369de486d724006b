"""The main job end to end with the shipped model: unseen objects rendered, rotations predicted."""

import json

import pytest

from effgrot_jax import demo, predictor


@pytest.mark.skipif(not (demo.PRETRAINED / predictor.METADATA).is_file(), reason="no shipped model")
@pytest.mark.usefixtures("real_taef2")
def test_shipped_model_beats_the_oracle_on_unseen_objects(tmp_path):
    demo.main(["--out", str(tmp_path), "--objects", "2", "--views", "60", "--refs", "16"])
    results = json.loads((tmp_path / "results.json").read_text())
    acc = {method: results["refs"]["16"][method]["acc15"] for method in ("model", "oracle", "latent_nn")}
    # Sparse references: the trained model interpolates, copying the nearest reference cannot.
    assert acc["model"] > acc["oracle"] + 15, acc
    assert (tmp_path / "viewing_sphere.png").stat().st_size > 10_000
