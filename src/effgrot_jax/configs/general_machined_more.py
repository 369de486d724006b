"""Stage 8 (session 32; trained in session 33: dev meshes 58.6 / 75.8 / 84.9 on black and 41.3 / 55.9 / 65.6 on
photos, against stage 7's 57.1 / 74.9 / 84.0 and 40.2 / 55.0 / 64.7; session 34: the procedural tabletop rows hold, 83.4 /
97.2 / 99.7 on black and 76.4 / 92.8 / 97.1 on photos, the whole sphere on black 53.0 / 80.3 / 97.0; its photo row not
yet): stage 7 (the shipped default's net, pretrained/general) fine-tuned again on general_machined.py's three folders plus
a second folder of data_gen version 3's machined objects (seed 41), on caches encoded behind the segmenter the default
ships behind (segmenter_machined.py; stage 7's caches came from segmenter_grey.py's). The dev-mesh rows miss their
targets and gained most from the machined objects (session 28); this doubles them. Changes to general_machined.py: ``init.checkpoint``, ``segmenter.path``,
``data.path``; the recipe is stage 7's (3,000 steps at peak rate 3e-5 as from stage 5, 30% grey objects as from stage 6).

    python -m data_gen render --out ~/.cache/effgrot_jax/data/v3_train300_seed41 --procedural-version 3 \\
        --procedural 300 --views 100 --size 64 --seed 41 --sphere-fraction 0.4 --workers 2
    python -m effgrot_jax.train --config configs/general_machined_more.py \\
        --workdir ~/.cache/effgrot_jax/runs/general_machined_more
    python -m effgrot_jax.predictor export ~/.cache/effgrot_jax/runs/general_machined_more /tmp/stage8
    python -m effgrot_jax.predictor attach-segmenter /tmp/stage8 src/effgrot_jax/pretrained/segmenter_machined \\
        ~/.cache/effgrot_jax/models/general_machined_more --symmetries 8
    python -m effgrot_jax.predictor configure ~/.cache/effgrot_jax/models/general_machined_more \\
        ~/.cache/effgrot_jax/models/general_machined_more --estimate checked_regression --inplane-aug auto \\
        --flag-threshold 53.7 --adapt-steps 200 --adapt-learning-rate 1e-4

(the other folders and the clutter pool as in general_machined.py; 53.7 is stage 7's flag threshold, to be chosen again
for stage 8 by experiments/trust_scores.py. Should stage 8 ship, copy pretrained/general to pretrained/general_v7 and
point general_machined.STAGE_7_MODEL there first, so this config does not start from its own result.)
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
