"""Stage 6 (tried in session 26): the shipped default's net of the time (stage 5, general_resegmented.py,
pretrained/general_v5) fine-tuned on caches where 30% of the training objects are a shaded grey in every view, behind the
shipped grey segmenter (segmenter_grey.py, at 1 symmetry for the caches).

The real meshes of experiments/generalisation.py render grey (mean channel spread 2 of 255 where the
procedural test objects have 34-104; experiments/RESULTS.md "Session 20") and the dev-mesh rows are
the ones that miss: the net must read shape, not paint. Changes to general_resegmented.py:
- ``init.checkpoint``: stage 5 (pretrained/general_v5, its net);
- ``segmenter.path``: segmenter_grey.py's export, the default's segmenter in sessions 23-29;
- ``data.grey_object_prob``: 0.3 (``latent_cache.object_colours``: drawn per object from its name,
  so its query and reference caches agree).

    python -m effgrot_jax.train --config configs/general_grey.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/general_grey

(the datasets and the clutter pool as in general.py and general_clutter.py. Measured in session 26 on 2 cores:
the four new caches 54 minutes, 2.2-2.9 s per object and cache; the 3,000 steps 15 min 23 s. On the tabletop
rows of experiments/generalisation.py it moved the dev meshes +0.2 to +0.9 points Acc@15, within a 15-object row's
noise, and cost the procedural photo row 1.0 / 0.8 / 0.3: not shipped; experiments/RESULTS.md, "Session 26".)

Stage 7 (session 28, the default in sessions 30-34) is this config with data_gen version 3's machined objects as a
third folder: configs/general_machined.py, with its commands and numbers.
"""

import ml_collections

from effgrot_jax.configs import general_resegmented, segmenter_grey


def get_config() -> ml_collections.ConfigDict:
    config = general_resegmented.get_config()
    config.init.checkpoint = general_resegmented.STAGE_5_MODEL
    config.segmenter.path = segmenter_grey.SEGMENTER
    config.data.grey_object_prob = 0.3
    return config
