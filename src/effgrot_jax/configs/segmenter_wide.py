"""segmenter_long.py's data with a wider U-Net (widths 24-48-96-96 against 16-32-64-64, about 2.2x
the FLOPs) and 4,000 steps (segmenter_long.py: 6,000):

    python -m effgrot_jax.train_segmenter --config configs/segmenter_wide.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/segmenter_wide

Measured in session 13, on 2 cores beside other jobs: 87 minutes. Validation IoU 0.848 at step 1,000, 0.894 at 2,250 and 0.918
at 4,000 (segmenter_long.py: 0.910 at 6,000). Attached to the shipped default's net in place of segmenter_long's segmenter, it
gains 0.3-1.9 points on the procedural photo rows and loses up to 1.9 on the real meshes (experiments/RESULTS.md, "Session 13 (segmenter)"):
tried, not shipped.
"""

import ml_collections

from effgrot_jax.configs import segmenter_long


def get_config() -> ml_collections.ConfigDict:
    config = segmenter_long.get_config()
    config.widths = (24, 48, 96, 96)
    config.train.num_steps = 4000
    return config
