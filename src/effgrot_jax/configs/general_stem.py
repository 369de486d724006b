"""Stage 2 of the shipped model (pretrained/general_v2; the default of session 3): general.py's model
(pretrained/general_v1) grown a latent stem, trained on references as a user onboards them. Stage 3
(general_clutter.py, the default now) starts from it.

Two changes to general.py, measured together (experiments/RESULTS.md, "Generalisation"):
- ``model.stem_width=32``: a small per-position MLP, with the crop's mean as context, scales and
  shifts every latent position before the linear token (model.LatentStem), so the token can tell
  object positions from background ones; it starts as the identity, so training starts exactly
  where general.py's model is.
- ``data.separate_references``: references come from their own cache, on the same background mix but
  with the ground-truth box and no occluder (as when a user onboards an object); queries keep
  general.py's jittered, occluded variants.

    python -m effgrot_jax.train --config configs/general_stem.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/general_stem

(the datasets and general.py's query caches as in general.py; the reference caches are built on
first use, one encoder pass per view: 660 objects x 100 views, 17 minutes on 2 quiet cores, 1.7 s
per object. The 8,000 steps then ran at 3.6-3.9 steps/s, about 37 minutes.)
"""

from pathlib import Path

import ml_collections

from effgrot_jax.configs import general

GENERAL_V1_MODEL = str(Path(__file__).resolve().parent.parent / "pretrained" / "general_v1")


def get_config() -> ml_collections.ConfigDict:
    config = general.get_config()
    config.init.checkpoint = GENERAL_V1_MODEL
    config.model.stem_width = 32
    config.train.num_steps = 8000
    config.optimizer.update(lr=1e-4, warmup_steps=300, end_lr=1e-5)
    config.data.update(separate_references=True, reference_variants=1)
    config.data.reference_corruption.update(shift=0.0, scale=0.0, photometric=True, occluder_prob=0.0, clean_prob=0.1)
    return config
