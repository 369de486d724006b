"""A longer segmenter run than segmenter.py: 6,000 steps (3x) on up to 330 objects a folder
(segmenter.py: 200; the 20 held-out objects stay out), the rest as segmenter.py:

    python -m effgrot_jax.train_segmenter --config configs/segmenter_long.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/segmenter_long

Its export is committed as pretrained/segmenter_long; the net of pretrained/general_v5
(general_resegmented.py) was trained behind it (and shipped with it until session 22). Validation IoU (``metrics.jsonl``): 0.827 at step 1,000, 0.899 at 4,000
and 0.910 at 6,000, where segmenter.py's 2,000 steps end at 0.869. Measured on 2 cores: steps
1,500-6,000 in 37 min 50 s, about 2.0 steps/s (session 10); the first 1,500 ran in session 9
beside other jobs.
"""

from pathlib import Path

import ml_collections

from effgrot_jax.configs import segmenter

SEGMENTER = str(Path(__file__).resolve().parent.parent / "pretrained" / "segmenter_long")  # the command's export


def get_config() -> ml_collections.ConfigDict:
    config = segmenter.get_config()
    config.train.num_steps = 6000
    config.data.max_objects = 330
    return config
