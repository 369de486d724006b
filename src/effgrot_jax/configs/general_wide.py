"""A stage 4 candidate, measured and not shipped: stage 3 (general_clutter.py, pretrained/general_v3)
fine-tuned on a wider set of photographs, validated on photos it never trains on.

Measured (experiments/RESULTS.md, "Session 6"): +1.1 to +2.0 points Acc@15 on the procedural
tabletop photo row, but -1.5 and -2.5 at K = 64 and 32 on the dev meshes on black; within the
noise of 15 objects a row, so stage 3 stays the default.

Session 5 measured that more steps on stage 3's 13 training photos memorise them
(general_long.py lost 3-4 points on the unseen test photos), and stage 2 -> 3 measured that more
varied backgrounds gain (+10 points on the test photos). So this stage changes only the photos:
- ``background_mix.photos = "train_wide"``: the 13 training photos plus 5 from other registry
  wheels (effgrot_jax.photos), still none of the test photos;
- validation on detector views (held-out training objects, jittered query boxes) over the
  ``val`` photos, which neither training nor the test rows use.
Both caches are new (one encoder pass per view and variant, as general_clutter.py; measured on 2
cores: 90 minutes); the training mix and schedule are general_clutter.py's, 5,000 steps (34 minutes).

    python -m effgrot_jax.train --config configs/general_wide.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/general_wide
"""

import ml_collections

from effgrot_jax.configs import general_clutter


def get_config() -> ml_collections.ConfigDict:
    config = general_clutter.get_config()
    config.init.checkpoint = general_clutter.STAGE_3_MODEL
    config.train.num_steps = 5000
    config.data.background_mix.photos = "train_wide"
    config.eval.update(detector_views=True, photos="val", every_steps=1000)
    return config
