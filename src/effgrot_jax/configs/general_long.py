"""A stage 4 candidate, measured and not shipped: stage 3 (general_clutter.py, pretrained/general_v3)
trained longer, at a higher learning rate, on exactly stage 3's caches and background mix.

Stage 3 underfits: its training Acc@15 rose only from 33 to 38.5 over its 6,000 steps at 1e-4 and
was still rising. This run changes nothing but the schedule, so the caches are reused and no
encoder pass is needed. It took 66 minutes and reached a training Acc@15 of 46, but lost 3-4 points
on the test photo rows (experiments/RESULTS.md, "Session 5"): more steps on 13 training photos
memorise them.

    python -m effgrot_jax.train --config configs/general_long.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/general_long
"""

import ml_collections

from effgrot_jax.configs import general_clutter


def get_config() -> ml_collections.ConfigDict:
    config = general_clutter.get_config()
    config.init.checkpoint = general_clutter.STAGE_3_MODEL
    config.train.num_steps = 9000
    config.optimizer.update(lr=2e-4, warmup_steps=300, end_lr=1e-5)
    return config
