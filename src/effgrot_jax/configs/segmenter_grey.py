"""segmenter_long.py's segmenter (pretrained/segmenter_long, shipped in pretrained/general until
session 22) fine-tuned with grey objects on grey photos, the rest as segmenter_long.py; shipped in
pretrained/general in sessions 23-29, at 8 symmetries (pretrained/general_v5 since session 30):

    python -m effgrot_jax.train_segmenter --config configs/segmenter_grey.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/segmenter_grey

Why: on photos the shipped segmenter misses 11.8% of a dev mesh and 4.7% of a procedural object
(experiments/segmenter_iou.py). The dev meshes render grey (mean channel spread 2 of 255 where the
procedural test objects have 34-104), and the misses sit on grey parts in front of grey photos.
Here 40% of the training objects are turned a shaded grey (``augment.grey_objects``) and 30% of
the photo crops grey (``photo_grey_prob``), beside the 1 in 8 that ``photo_colour_prob`` already
greys. Still procedural objects and training photos only.

Measured (session 20, 2 cores to itself): 3,000 steps in 26 minutes; validation IoU 0.908 at step
1,000 and 0.920 at 3,000 (the shipped segmenter 0.910). Its export is committed as
pretrained/segmenter_grey. In front of the shipped net with 8 symmetries
(``attach-segmenter ... --symmetries 8``) the dev meshes' photo IoU goes 0.837 -> 0.866 and the
procedural one 0.922 -> 0.940 (experiments/RESULTS.md, "Session 20"). Shipped as
``attach-segmenter src/effgrot_jax/pretrained/general_v5 src/effgrot_jax/pretrained/segmenter_grey
src/effgrot_jax/pretrained/general_v5 --symmetries 8`` (the model was pretrained/general then; experiments/RESULTS.md,
"Session 23").
"""

from pathlib import Path

import ml_collections

from effgrot_jax.configs import segmenter_long

SEGMENTER = str(Path(__file__).resolve().parent.parent / "pretrained" / "segmenter_grey")  # the export


def get_config() -> ml_collections.ConfigDict:
    config = segmenter_long.get_config()
    config.init.checkpoint = segmenter_long.SEGMENTER
    config.train.num_steps = 3000
    config.train.lr = 5e-4
    config.data.grey_object_prob = 0.4
    config.data.background_mix.photo_grey_prob = 0.3
    return config
