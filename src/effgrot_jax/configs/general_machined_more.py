"""Stage 8, the shipped default since session 35 (pretrained/general): stage 7 (the default of sessions 30-34,
pretrained/general_v7) fine-tuned again on general_machined.py's three folders plus a second folder of data_gen version
3's machined objects (seed 41), on caches encoded behind the segmenter the default ships behind (segmenter_machined.py;
stage 7's caches came from segmenter_grey.py's). The dev-mesh rows miss their targets and gained most from the machined
objects (session 28); this doubles them. Changes to general_machined.py: ``init.checkpoint``, ``segmenter.path``,
``data.path``; the recipe is stage 7's (3,000 steps at peak rate 3e-5 as from stage 5, 30% grey objects as from stage 6).
(Its predictor.json records its start model as pretrained/general: where stage 7 was when it trained.)

    python -m data_gen render --out ~/.cache/effgrot_jax/data/v3_train300_seed41 --procedural-version 3 \\
        --procedural 300 --views 100 --size 64 --seed 41 --sphere-fraction 0.4 --workers 2
    python -m effgrot_jax.train --config configs/general_machined_more.py \\
        --workdir ~/.cache/effgrot_jax/runs/general_machined_more
    python -m effgrot_jax.predictor export ~/.cache/effgrot_jax/runs/general_machined_more /tmp/stage8
    python -m effgrot_jax.predictor attach-segmenter /tmp/stage8 src/effgrot_jax/pretrained/segmenter_machined \\
        src/effgrot_jax/pretrained/general --symmetries 8
    python -m effgrot_jax.predictor configure src/effgrot_jax/pretrained/general src/effgrot_jax/pretrained/general \\
        --estimate checked_regression --inplane-aug auto --flag-threshold 53.7 --adapt-steps 200 --adapt-learning-rate 1e-4

(the other folders and the clutter pool as in general_machined.py; 53.7 is stage 7's flag threshold:
trust_scores.py chose 53.8 for stage 8 in session 35, and 53.7 did as well on the held-out objects. Measured on
2 cores: the render 3 minutes (session 32), the last of the caches 46 minutes, resumed from session 32's, and the
3,000 steps 29 minutes (session 33).) Acc@15 at K = 16 / 32 / 64 on experiments/generalisation.py's rows against stage 7
(experiments/results/general_machined_more.json and general_machined.json): dev meshes on black 58.6 / 75.8 / 84.9
(57.1 / 74.9 / 84.0), on photos 41.3 / 55.9 / 65.6 (40.2 / 55.0 / 64.7); procedural on black 83.4 / 97.2 / 99.7
(83.9 / 97.6 / 99.8), on photos 76.4 / 92.8 / 97.1 (75.6 / 92.6 / 97.0); over the whole sphere on black 53.0 / 80.3 /
97.0 (53.1 / 80.2 / 97.1), on photos 40.6 / 67.6 / 86.9 (41.2 / 67.3 / 87.2); experiments/RESULTS.md, "Session 33" to
"Session 35".
"""

import ml_collections

from effgrot_jax.configs import general_machined, segmenter_machined

TRAINING_DATA = general_machined.TRAINING_DATA + ",~/.cache/effgrot_jax/data/v3_train300_seed41"


def get_config() -> ml_collections.ConfigDict:
    config = general_machined.get_config()
    config.init.checkpoint = general_machined.STAGE_7_MODEL
    config.segmenter.path = segmenter_machined.SEGMENTER
    config.data.path = TRAINING_DATA
    return config
