"""Stage 6 (tried in session 12): stage 5 (general_resegmented.py) fine-tuned with a third dataset of
whole-sphere views of version-1 objects. The training sets view version-1 objects (the textured
primitives of the procedural test sets) from the tabletop band only, and whole-sphere views are
version-2 objects: 144 of the 660 objects. v1_sphere200 adds 200 version-1 objects seen from the
whole sphere with roll +-30 deg, as the whole-sphere test set is, from another seed.
Changes to general_resegmented.py: ``init.checkpoint`` is stage 5's net (pretrained/general then,
general_v5 since session 30; its segmenter stays segmenter_long.py's, pretrained/segmenter_long); the data paths below.

    python -m data_gen render --out ~/.cache/effgrot_jax/data/v1_sphere200 --procedural-version 1 \\
        --procedural 200 --views 100 --size 64 --seed 50 --elevation -90 90 --roll 30 --workers 2
    python -m effgrot_jax.train --config configs/general_sphere.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300,~/.cache/effgrot_jax/data/v1_sphere200 \\
        --workdir ~/.cache/effgrot_jax/runs/general_sphere
    python -m effgrot_jax.predictor export ~/.cache/effgrot_jax/runs/general_sphere OUT --estimate checked_regression --inplane-aug auto

Measured on 2 cores in session 12: the six training caches and their validation sets 72 minutes
(about 2.4 s per object and cache, 4 s beside evaluations), the 3,000 steps 15 min 51 s. Not shipped:
the whole-sphere rows gain 0.8-3.5 points at K = 32 and 64, and every row but one loses 0.3-1.6 at K = 16
(experiments/RESULTS.md, "Session 12").
"""

import ml_collections

from effgrot_jax.configs import general_resegmented


def get_config() -> ml_collections.ConfigDict:
    config = general_resegmented.get_config()
    config.init.checkpoint = general_resegmented.STAGE_5_MODEL
    return config
