"""segmenter_grey.py's segmenter (pretrained/segmenter_grey, the shipped default's) fine-tuned with
thin rods drawn onto half the training objects (``augment.add_stubs``), the rest as segmenter_grey.py:

    python -m effgrot_jax.train_segmenter --config configs/segmenter_stubs.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/segmenter_stubs

Why: on the dev meshes' photos the shipped segmenter drops the pins and axles (2-6 px across) of
the random_urdfs shapes, and those parts tell the near-symmetric bodies' orientations apart; the
dev meshes lose 11-18 points of Acc@15 on photos against black with the ground-truth box
(experiments/RESULTS.md, "Session 27"). Still procedural objects and training photos only.
"""

import ml_collections

from effgrot_jax.configs import segmenter_grey


def get_config() -> ml_collections.ConfigDict:
    config = segmenter_grey.get_config()
    config.init.checkpoint = segmenter_grey.SEGMENTER
    config.data.stub_prob = 0.5
    config.train.num_steps = 1500  # half segmenter_grey's: a fine-tune of a segmenter that already works
    return config
