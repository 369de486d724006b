"""Stage 6 (tried in session 26): the shipped default's net (stage 5, general_resegmented.py)
fine-tuned on caches where 30% of the training objects are a shaded grey in every view, behind the
shipped grey segmenter (segmenter_grey.py, at 1 symmetry for the caches).

The real meshes of experiments/generalisation.py render grey (mean channel spread 2 of 255 where the
procedural test objects have 34-104; experiments/RESULTS.md "Session 20") and the dev-mesh rows are
the ones that miss: the net must read shape, not paint. Changes to general_resegmented.py:
- ``init.checkpoint``: the shipped default (its net);
- ``segmenter.path``: segmenter_grey.py's export, the segmenter the default ships with;
- ``data.grey_object_prob``: 0.3 (``latent_cache.object_colours``: drawn per object from its name,
  so its query and reference caches agree).

    python -m effgrot_jax.train --config configs/general_grey.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/general_grey

(the datasets and the clutter pool as in general.py and general_clutter.py. Measured in session 26 on 2 cores:
the four new caches 54 minutes, 2.2-2.9 s per object and cache; the 3,000 steps 15 min 23 s. On the tabletop
rows of experiments/generalisation.py it moved the dev meshes +0.2 to +0.9 points Acc@15, within a 15-object row's
noise, and cost the procedural photo row 1.0 / 0.8 / 0.3: not shipped; experiments/RESULTS.md, "Session 26".)

Stage 7 (session 28) is this config with data_gen version 3's machined objects as a third folder:

    python -m data_gen render --out ~/.cache/effgrot_jax/data/v3_train300 --procedural-version 3 --procedural 300 \
        --views 100 --size 64 --seed 40 --sphere-fraction 0.4 --workers 2
    python -m effgrot_jax.train --config configs/general_grey.py \
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300,~/.cache/effgrot_jax/data/v3_train300 \
        --workdir ~/.cache/effgrot_jax/runs/general_machined

(version 3's two caches 30 minutes, the 3,000 steps 24 minutes, beside a segmenter training). Dev meshes +1.8 / +1.7 /
+0.7 on black and +2.3 / +2.0 / +0.8 on photos, better on 10-11 of 15 objects at K = 16 and 32, still short of the
targets; experiments/RESULTS.md, "Session 28".
"""

import ml_collections

from effgrot_jax.configs import general_resegmented, general_sphere, segmenter_grey


def get_config() -> ml_collections.ConfigDict:
    config = general_resegmented.get_config()
    config.init.checkpoint = general_sphere.STAGE_5_MODEL
    config.segmenter.path = segmenter_grey.SEGMENTER
    config.data.grey_object_prob = 0.3
    return config
