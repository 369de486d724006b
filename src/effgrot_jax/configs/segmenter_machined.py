"""The shipped default's segmenter since session 30 (pretrained/segmenter_machined, in pretrained/general at 8
symmetries): segmenter_grey.py's segmenter fine-tuned 1,500 steps as segmenter_stubs.py does, without its rods
and with data_gen version 3's machined objects as a third folder (general_machined.py's training data):

    python -m effgrot_jax.train_segmenter --config configs/segmenter_machined.py \\
        --workdir ~/.cache/effgrot_jax/runs/segmenter_machined

Measured (session 28, 2 cores, niced beside other jobs: 92 minutes): validation IoU 0.922 (segmenter_grey 0.920);
in front of stage 7's net the dev meshes' photo IoU 0.885 against the previous default's 0.866 (segmenter_iou.py's
dev photo row); experiments/RESULTS.md, "Session 28" and "Session 29".
"""

from pathlib import Path

import ml_collections

from effgrot_jax.configs import general_machined, segmenter_stubs

SEGMENTER = str(Path(__file__).resolve().parent.parent / "pretrained" / "segmenter_machined")  # the export


def get_config() -> ml_collections.ConfigDict:
    config = segmenter_stubs.get_config()
    config.data.stub_prob = 0.0
    config.data.path = general_machined.TRAINING_DATA
    return config
