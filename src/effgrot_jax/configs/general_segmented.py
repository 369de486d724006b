"""Stage 4 (pretrained/general_v4, the default in session 9): stage 3 (general_clutter.py,
pretrained/general_v3) fine-tuned behind the segmenter it was shipped with in session 8, so that it
learns the crops the segmenter gives it (objects on black, centred on their foreground) instead of
meeting them first at test time.

Stage 3 behind that segmenter, untrained for it, gained 9-26 points Acc@15 on the photo rows of
experiments/generalisation.py and lost up to 2.4 on black. Changes to general_clutter.py:
- ``segmenter.path``: the segmenter of pretrained/general_v3; both caches (queries and references)
  are latents of its output, keyed by its fingerprint, and validation and the exported model go
  through it;
- ``data.background_variants=1``: one query variant per view (stage 3 had 2): behind the segmenter
  little of the background is left to vary, and one variant halves the query cache's encoding;
- 4,000 steps from stage 3 at a lower peak rate (5e-5).

    python -m effgrot_jax.train --config configs/general_segmented.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/general_segmented
    python -m effgrot_jax.predictor export ~/.cache/effgrot_jax/runs/general_segmented src/effgrot_jax/pretrained/general_v4

(the datasets and the clutter pool as in general.py and general_clutter.py. Both caches are new;
measured on 2 cores, with other jobs for the first half: 2.1-4.2 s per object and cache, 22 + 18
minutes for v2_train360's query and reference caches, 10.5 + 9.5 for v1_train300's. The 4,000
steps then took about 20 minutes, 3.2-4.0 steps/s.)
"""

from pathlib import Path

import ml_collections

from effgrot_jax.configs import general_clutter

STAGE_4_MODEL = str(Path(__file__).resolve().parent.parent / "pretrained" / "general_v4")  # this config's model


def get_config() -> ml_collections.ConfigDict:
    config = general_clutter.get_config()
    config.init.checkpoint = general_clutter.STAGE_3_MODEL
    config.segmenter.path = general_clutter.STAGE_3_MODEL  # the folder holds the segmenter too
    config.train.num_steps = 4000
    config.optimizer.update(lr=5e-5, warmup_steps=200, end_lr=1e-5)
    config.data.background_variants = 1
    return config
