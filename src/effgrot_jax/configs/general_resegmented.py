"""Stage 5, the shipped default's net in sessions 10-29 (pretrained/general_v5 since session 30, behind
segmenter_grey.py's segmenter as shipped in sessions 23-29; behind segmenter_long.py's until then): stage 4
(general_segmented.py) fine-tuned behind the longer-trained segmenter of segmenter_long.py, on new caches
of that segmenter's output.
Changes to general_segmented.py:
- ``init.checkpoint``: stage 4, which has already learnt the crops a segmenter gives;
- ``segmenter.path``: segmenter_long.py's export (validation IoU 0.91 where segmenter.py's is 0.87);
- 3,000 steps at a lower peak rate (3e-5), warmup 100 steps.

    python -m effgrot_jax.train_segmenter --config configs/segmenter_long.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/segmenter_long
    python -m effgrot_jax.train --config configs/general_resegmented.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/general_resegmented
    python -m effgrot_jax.predictor export ~/.cache/effgrot_jax/runs/general_resegmented src/effgrot_jax/pretrained/general_v5

(the datasets and the clutter pool as in general.py and general_clutter.py. Measured on 2 cores in
session 10: the four new caches 44 minutes, 1.8-2.0 s per object and cache (v2_train360's query
cache, beside an evaluation, 2.9); the 3,000 steps 11 min 44 s, about 4.3 steps/s. Against stage 4
it gains on every row of experiments/generalisation.py at every K: experiments/RESULTS.md,
"Session 10".)
"""

from pathlib import Path

import ml_collections

from effgrot_jax.configs import general_segmented, segmenter_long

STAGE_5_MODEL = str(Path(__file__).resolve().parent.parent / "pretrained" / "general_v5")  # this config's model


def get_config() -> ml_collections.ConfigDict:
    config = general_segmented.get_config()
    config.init.checkpoint = general_segmented.STAGE_4_MODEL
    config.segmenter.path = segmenter_long.SEGMENTER
    config.train.num_steps = 3000
    config.optimizer.update(lr=3e-5, warmup_steps=100, end_lr=1e-5)
    return config
