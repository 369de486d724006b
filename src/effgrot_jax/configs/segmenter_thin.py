"""The shipped segmenter (segmenter_machined.py's, pretrained/segmenter_machined) fine-tuned 1,500 more steps with
the cross-entropy of thin parts' pixels (narrower than ``segmenter_objective.THIN_PX``) weighted 5 times, the rest as
segmenter_machined.py (the parts the session-27 look found were 2-6 px across; this weights those under 5 px):

    python -m effgrot_jax.train_segmenter --config configs/segmenter_thin.py \\
        --workdir ~/.cache/effgrot_jax/runs/segmenter_thin

Why: on the dev meshes' photos the segmenter drops the pins, axles and stubs (2-6 px across) of the random_urdfs
shapes (experiments/RESULTS.md, "Session 27"), and the dev photo row is the furthest from its target. Drawing rods
(segmenter_stubs.py) and machined training objects (segmenter_machined.py) each raised the dev photo IoU by
about 0.02; here the loss itself asks for the thin parts. Still procedural objects and training photos only.

Measured (session 31, 2 cores beside other jobs): 27 minutes, validation IoU 0.922 (segmenter_machined 0.922); in front
of the shipped net at 8 symmetries the dev meshes' photo IoU 0.885 -> 0.891 (experiments/segmenter_iou.py), and the dev
photo row on its first 9 objects 36.9 / 52.9 / 63.0 -> 36.4 / 51.4 / 60.7 (Acc@15 at K = 16 / 32 / 64; better / worse on
3 / 5, 4 / 5, 1 / 6 objects). Not shipped: experiments/RESULTS.md, "Session 31".
"""

import ml_collections

from effgrot_jax.configs import segmenter_machined


def get_config() -> ml_collections.ConfigDict:
    config = segmenter_machined.get_config()
    config.init.checkpoint = segmenter_machined.SEGMENTER
    config.train.thin_weight = 4.0  # a thin pixel counts 1 + 4 times
    return config
