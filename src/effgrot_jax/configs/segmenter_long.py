"""A longer segmenter run than segmenter.py: 6,000 steps (3x) on the first 330 objects of each folder
(segmenter.py: 200), the rest as segmenter.py:

    python -m effgrot_jax.train_segmenter --config configs/segmenter_long.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/segmenter_long
"""

import ml_collections

from effgrot_jax import photos
from effgrot_jax.configs import segmenter

SEGMENTER = str(photos.default_root().parent / "runs" / "segmenter_long" / "segmenter")  # the command's export


def get_config() -> ml_collections.ConfigDict:
    config = segmenter.get_config()
    config.train.num_steps = 6000
    config.data.max_objects = 330
    return config
