"""The foreground segmenter (segmenter.py), trained on the shipped model's procedural renders with
stage 3's backgrounds (configs/general_clutter.py) and its query corruption (jittered boxes,
occluders, photometric changes):

    python -m effgrot_jax.train_segmenter --config configs/segmenter.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/segmenter

Validation: the last ``data.val_objects`` objects of the first folder (never trained on) on the
validation photos, queries' corruption, IoU of the thresholded mask.

pretrained/general_v3 (stage 3) carries the segmenter of this command, and stage 4
(pretrained/general_v4, configs/general_segmented.py) was trained behind it; segmenter_long.py
trains the shipped default's segmenter (3x the steps). Any model takes it with
    python -m effgrot_jax.predictor attach-segmenter MODEL ~/.cache/effgrot_jax/runs/segmenter/segmenter OUT
Measured on 2 cores (session 8, other jobs beside it): 2,000 steps in 40 minutes, about 1.1 steps/s,
validation IoU 0.73 at step 250, 0.83 at 1,000 and 0.87 at 2,000 (``metrics.jsonl``).
"""

import ml_collections

from effgrot_jax.configs import general_clutter


def get_config() -> ml_collections.ConfigDict:
    stage_3 = general_clutter.get_config()
    config = ml_collections.ConfigDict()
    config.seed = 0
    config.widths = (16, 32, 64, 64)
    config.init = ml_collections.ConfigDict()
    config.init.checkpoint = ""  # a folder holding a saved segmenter to start from; "" starts from scratch
    config.data = ml_collections.ConfigDict()
    config.data.path = ""
    config.data.crop_size = 64
    config.data.max_objects = 200  # per folder, the first ones: bounds memory (views kept as uint8)
    config.data.val_objects = 20
    config.data.background_mix = stage_3.data.background_mix
    config.data.corruption = stage_3.data.corruption
    config.data.grey_object_prob = 0.0  # augment.grey_objects, before the backgrounds
    config.data.stub_prob = 0.0  # augment.add_stubs, before greying
    config.train = ml_collections.ConfigDict()
    config.train.num_steps = 2000
    config.train.batch_size = 32
    config.train.lr = 2e-3
    config.train.end_lr = 2e-5
    config.train.warmup_steps = 100
    config.train.thin_weight = 0.0  # extra weight of thin parts' pixels in the loss (segmenter_objective.thin_parts)
    config.train.every_steps = 250  # log, validate and checkpoint
    return config
