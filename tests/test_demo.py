"""The main job end to end with the shipped model: unseen objects rendered, rotations predicted."""

import json
import os
from pathlib import Path

import pytest

from effgrot_jax import demo, predictor

WEIGHTS = Path(
    os.environ.get("EFFGROT_WEIGHTS_DIR") or Path(__file__).resolve().parents[1] / ".." / "shared" / "weights"
)


@pytest.mark.skipif(not (demo.PRETRAINED / predictor.METADATA).is_file(), reason="no shipped model")
def test_shipped_model_beats_the_oracle_on_unseen_objects(tmp_path, monkeypatch):
    if not (WEIGHTS / "taef2_encoder.pth").is_file():
        pytest.skip(f"real TAEF2 weights absent: no {WEIGHTS / 'taef2_encoder.pth'}")
    monkeypatch.setenv("EFFGROT_WEIGHTS_DIR", str(WEIGHTS))
    demo.main(["--out", str(tmp_path), "--objects", "2", "--views", "60", "--refs", "16"])
    results = json.loads((tmp_path / "results.json").read_text())
    acc = {method: results["refs"]["16"][method]["acc15"] for method in ("model", "oracle", "latent_nn")}
    # Sparse references: the trained model interpolates, copying the nearest reference cannot.
    assert acc["model"] > acc["oracle"] + 15, acc
    assert (tmp_path / "viewing_sphere.png").stat().st_size > 10_000
