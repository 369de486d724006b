"""Stage 5: stage 4 (general_segmented.py) fine-tuned behind the longer segmenter of
segmenter_long.py, on new caches of that segmenter's output. Changes to general_segmented.py:
- ``init.checkpoint``: stage 4, which has already learnt the crops a segmenter gives;
- ``segmenter.path``: segmenter_long.py's export (validation IoU 0.90 where segmenter.py's is 0.87);
- 3,000 steps at a lower peak rate (3e-5).

    python -m effgrot_jax.train_segmenter --config configs/segmenter_long.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/segmenter_long
    python -m effgrot_jax.train --config configs/general_resegmented.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/general_resegmented
"""

import ml_collections

from effgrot_jax.configs import general_segmented, segmenter_long


def get_config() -> ml_collections.ConfigDict:
    config = general_segmented.get_config()
    config.init.checkpoint = general_segmented.STAGE_4_MODEL
    config.segmenter.path = segmenter_long.SEGMENTER
    config.train.num_steps = 3000
    config.optimizer.update(lr=3e-5, warmup_steps=100, end_lr=1e-5)
    return config
