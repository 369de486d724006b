"""A stage 4 candidate: stage 3 (general_clutter.py, pretrained/general) with a retrieval head.

Sessions 5 and 6 found that more steps and more photos do not move the photo rows, and that the
model does not use dense references: on the dev meshes its median error at K = 64 is 19 deg while
the nearest reference is within 15 deg of every query, and plain latent retrieval beats it there.
So this stage changes what the model is taught, not the data: a retrieval head
(``model.retrieval_dim``; model.py) scores every reference for each query, trained with a
cross-entropy towards the references nearest in rotation (``train.retrieval``), beside the 6D
loss. Queries and references come from different backgrounds, crops and corruptions (the caches
of general_clutter.py, reused as they are), so the scores have to match the object, not the
background. The rest (data, mix, schedule) is general_clutter.py's, 5,000 steps.

    python -m effgrot_jax.train --config configs/general_retrieval.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/general_retrieval
"""

import ml_collections

from effgrot_jax.configs import general_clutter, general_long


def get_config() -> ml_collections.ConfigDict:
    config = general_clutter.get_config()
    config.init.checkpoint = general_long.STAGE_3_MODEL
    config.model.retrieval_dim = 128
    config.train.num_steps = 5000
    config.train.retrieval.update(weight=1.0, target_deg=5.0)
    config.eval.update(detector_views=True, photos="val", every_steps=1000)
    return config
