"""Stage 7, the shipped default in sessions 30-34 (pretrained/general_v7; general_machined_more.py's stage 8
replaced it): general_grey.py (stage 5's net, pretrained/general_v5, fine-tuned on caches where 30% of the
objects are grey, behind the grey segmenter) with data_gen version 3's machined objects (bars, drums, brackets
carrying pins, axles, plates and blocks at right angles) as a third training folder; shipped behind
segmenter_machined.py's segmenter, which was fine-tuned on the same three folders, at 8 symmetries.
Changes to general_grey.py: ``data.path``. (Its predictor.json records its start model as pretrained/general:
where stage 5 was when it trained.)

    python -m data_gen render --out ~/.cache/effgrot_jax/data/v3_train300 --procedural-version 3 --procedural 300 \\
        --views 100 --size 64 --seed 40 --sphere-fraction 0.4 --workers 2
    python -m effgrot_jax.train --config configs/general_machined.py --workdir ~/.cache/effgrot_jax/runs/general_machined
    python -m effgrot_jax.train_segmenter --config configs/segmenter_machined.py \\
        --workdir ~/.cache/effgrot_jax/runs/segmenter_machined
    python -m effgrot_jax.predictor export ~/.cache/effgrot_jax/runs/general_machined /tmp/stage7
    python -m effgrot_jax.predictor attach-segmenter /tmp/stage7 ~/.cache/effgrot_jax/runs/segmenter_machined/segmenter \\
        src/effgrot_jax/pretrained/general_v7 --symmetries 8
    python -m effgrot_jax.predictor configure src/effgrot_jax/pretrained/general_v7 src/effgrot_jax/pretrained/general_v7 \\
        --estimate checked_regression --inplane-aug auto --flag-threshold 53.7 --adapt-steps 200 --adapt-learning-rate 1e-4

(versions 1 and 2's folders and the clutter pool as in general.py and general_clutter.py. Measured in session 28 on
2 cores: the render 67 s, version 3's two caches 30 minutes, the 3,000 steps 24 minutes beside the segmenter's
training, which took 92 minutes niced beside everything else. The flag threshold is the one trust_scores.py chose for
this model in session 32, 57.4 before; experiments/RESULTS.md, "Session 32".) Acc@15 at K = 16 / 32 / 64 on experiments/generalisation.py's rows against the
previous default (pretrained/general_v5): dev meshes on black 57.1 / 74.9 / 84.0 (55.1 / 73.7 / 84.2), on photos
40.2 / 55.0 / 64.7 (36.1 / 52.2 / 60.8); procedural on black 83.9 / 97.6 / 99.8 (83.6 / 97.2 / 99.7), on photos
75.6 / 92.6 / 97.0 (75.4 / 92.1 / 96.6); over the whole sphere on black 53.1 / 80.2 / 97.1 (51.9 / 79.9 / 97.0);
experiments/RESULTS.md, "Session 28" to "Session 30".
"""

from pathlib import Path

import ml_collections

from effgrot_jax.configs import general_grey

# this config's model (pretrained/general until session 35), the start of general_machined_more.py
STAGE_7_MODEL = str(Path(__file__).resolve().parent.parent / "pretrained" / "general_v7")

TRAINING_DATA = ",".join(f"~/.cache/effgrot_jax/data/{name}" for name in ("v2_train360", "v1_train300", "v3_train300"))


def get_config() -> ml_collections.ConfigDict:
    config = general_grey.get_config()
    config.data.path = TRAINING_DATA
    return config
