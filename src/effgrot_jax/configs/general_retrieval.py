"""A stage 4 candidate, measured and not shipped: stage 3 (general_clutter.py, pretrained/general_v3)
with a retrieval head.

Measured (experiments/RESULTS.md, "Session 7"): retrieval where the references are dense
(``estimates`` "dense_retrieval") gains 13.2 points Acc@15 at K = 64 on the dev meshes on black and
6.6 on photos, but loses 4.2-4.6 on the procedural tabletop rows, so no estimate of this model holds
every row and stage 3 stays the default. The regression alone is stage 3's within 2 points on every
row but one (+4.3 on the dev meshes on black at K = 64).

Sessions 5 and 6 found that more steps and more photos do not move the photo rows, and that the
model does not use dense references: on the dev meshes its median error at K = 64 is 19 deg while
the nearest reference is within 15 deg of every query, and plain latent retrieval beats it there.
So this stage changes what the model is taught, not the data: a retrieval head
(``model.retrieval_dim``; model.py) scores every reference for each query, trained with a
cross-entropy towards the references nearest in rotation (``train.retrieval``), beside the 6D
loss. Queries and references come from different backgrounds, crops and corruptions (the caches
of general_clutter.py, reused as they are), so the scores have to match the object, not the
background. The rest (data, mix, schedule) is general_clutter.py's, 5,000 steps: 36 minutes on 2
cores, with no encoder pass (the caches exist). A first run at ``weight = 0.1``, stopped at step
2,000, gave the head 31.0 against 34.2 at 1.0 on the validation at K = 64.

    python -m effgrot_jax.train --config configs/general_retrieval.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/general_retrieval
"""

import ml_collections

from effgrot_jax.configs import general_clutter


def get_config() -> ml_collections.ConfigDict:
    config = general_clutter.get_config()
    config.init.checkpoint = general_clutter.STAGE_3_MODEL
    config.model.retrieval_dim = 128
    config.train.num_steps = 5000
    config.train.retrieval.update(weight=1.0, target_deg=5.0)
    config.eval.update(detector_views=True, photos="val", every_steps=1000)
    return config
