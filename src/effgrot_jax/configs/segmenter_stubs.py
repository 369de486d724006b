"""segmenter_grey.py's segmenter (pretrained/segmenter_grey, the default's in sessions 23-29) fine-tuned with
thin rods drawn onto half the training objects (``augment.add_stubs``), the rest as segmenter_grey.py:

    python -m effgrot_jax.train_segmenter --config configs/segmenter_stubs.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/segmenter_stubs

Why: on the dev meshes' photos the shipped segmenter drops the pins and axles (2-6 px across) of
the random_urdfs shapes, and those parts tell the near-symmetric bodies' orientations apart; the
dev meshes lose 12-18 points of Acc@15 on photos against black with the ground-truth box
(experiments/RESULTS.md, "Session 27"). Still procedural objects and training photos only.

Measured (session 27, 2 cores): 1,500 steps in 21 minutes, validation IoU 0.922 (segmenter_grey
0.920). In front of the shipped net of the time (``attach-segmenter src/effgrot_jax/pretrained/general_v5
WORKDIR/segmenter OUT --symmetries 8``) the dev meshes' photo IoU goes 0.866 -> 0.882
(experiments/segmenter_iou.py), but the photo rows do not move beyond their noise: dev meshes
36.1 / 52.2 / 60.8 -> 35.6 / 51.4 / 61.7, procedural 75.4 / 92.1 / 96.6 -> 75.2 / 91.6 / 96.1
(Acc@15 at K = 16 / 32 / 64).
Not shipped.

Session 28 ran it with ``--config.data.stub_prob 0`` on data_gen version 3's machined objects as a third folder
(``~/.cache/effgrot_jax/data/v3_train300``, the command in general_machined.py's docstring): validation IoU 0.922, the
dev meshes' photo IoU 0.866 -> 0.885, about what the rods gave; behind stage 7's net the dev photo row is
40.2 / 55.0 / 64.7 (the default 36.1 / 52.2 / 60.8; experiments/RESULTS.md, "Session 28"). That run is segmenter_machined.py, shipped
in session 30.
"""

import ml_collections

from effgrot_jax.configs import segmenter_grey


def get_config() -> ml_collections.ConfigDict:
    config = segmenter_grey.get_config()
    config.init.checkpoint = segmenter_grey.SEGMENTER
    config.data.stub_prob = 0.5
    config.train.num_steps = 1500  # half segmenter_grey's: a fine-tune of a segmenter that already works
    return config
