"""segmenter_long.py's data with a wider U-Net (widths 24-48-96-96 against 16-32-64-64, about 2.2x
the FLOPs) and 4,000 steps (segmenter_long.py: 6,000), so that it trains in about 70 minutes on 2 cores:

    python -m effgrot_jax.train_segmenter --config configs/segmenter_wide.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/segmenter_wide
"""

import ml_collections

from effgrot_jax.configs import segmenter_long


def get_config() -> ml_collections.ConfigDict:
    config = segmenter_long.get_config()
    config.widths = (24, 48, 96, 96)
    config.train.num_steps = 4000
    return config
