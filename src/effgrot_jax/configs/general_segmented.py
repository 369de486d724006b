"""Stage 4 candidate: stage 3's net (general_clutter.py, the net of pretrained/general) fine-tuned
behind the segmenter it ships with, so that it learns the crops the segmenter gives it (objects on
black, centred on their foreground) instead of meeting them first at test time.

Session 8 put the segmenter (configs/segmenter.py) in front of stage 3 without training the net on
its output: +9-26 points Acc@15 on the photo rows of experiments/generalisation.py, -2.4 at most on
black, where the centring moves crops that were already right. Changes to general_clutter.py:
- ``segmenter.path``: the shipped segmenter; both caches (queries and references) are latents of its
  output, keyed by its fingerprint, and validation and the exported model go through it;
- ``data.background_variants=1``: one query variant per view (stage 3 had 2); behind the segmenter
  the background varies little, and one variant halves the query cache's encoding;
- 4,000 steps from stage 3 at a lower peak rate (5e-5).

    python -m effgrot_jax.train --config configs/general_segmented.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/general_segmented

(the datasets and the clutter pool as in general.py and general_clutter.py; both caches are new.)
"""

from pathlib import Path

import ml_collections

from effgrot_jax.configs import general_clutter

STAGE_3_MODEL = str(Path(__file__).resolve().parent.parent / "pretrained" / "general")


def get_config() -> ml_collections.ConfigDict:
    config = general_clutter.get_config()
    config.init.checkpoint = STAGE_3_MODEL
    config.segmenter.path = STAGE_3_MODEL  # the folder holds the segmenter too
    config.train.num_steps = 4000
    config.optimizer.update(lr=5e-5, warmup_steps=200, end_lr=1e-5)
    config.data.background_variants = 1
    return config
