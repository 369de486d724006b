"""Stage 3 (pretrained/general_v3, the default's net in sessions 4-8): general_stem.py's model
(stage 2, pretrained/general_v2) fine-tuned on more varied backgrounds. Session 8 shipped it with a
segmenter (configs/segmenter.py) in front of its encoder, as general_v3 holds it; without it:
``python -m effgrot_jax.predictor attach-segmenter src/effgrot_jax/pretrained/general_v3 none OUT``.
Stage 4 (general_segmented.py) is this net fine-tuned behind that segmenter, and stage 5
(general_resegmented.py, the default now) stage 4 fine-tuned behind a longer-trained one.

Stage 2 on the procedural test set (experiments/RESULTS.md, "Session 4"): Acc@15 at 64 references
is 96.6 on black, 66.5 on the training photos with jittered queries, 54.0 on unseen test photos:
every background costs, and unseen ones cost more. One change to the
backgrounds of both caches (queries and references), the rest as general_stem.py:
- ``clutter``: 30% of backgrounds are one of the others with 1-3 views of other procedural
  objects pasted over it (``clutter_views``: a small data_gen set of its own, never a test object),
  as a detector's box holds neighbouring objects;
- ``photo_colour_prob``: half of the photo crops get their colour channels permuted (a quarter of
  those turned grey), new colourings of the 13 training photos.

    python -m data_gen render --out ~/.cache/effgrot_jax/data/clutter_pool --procedural 80 --views 12 --size 64 \\
        --seed 777 --sphere-fraction 0.5 --split-fractions 1 0 0 --workers 2
    python -m effgrot_jax.train --config configs/general_clutter.py \\
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \\
        --workdir ~/.cache/effgrot_jax/runs/general_clutter

(the datasets as in general.py; both caches are new, one encoder pass per view and variant: 660
objects x 100 views x 3 variants. Measured on 2 cores: the query cache (2 variants) 45 minutes,
4.0-4.4 s per object; the reference cache (1 variant) 22 minutes, 2.0-2.3 s per object; the
clutter pool renders in 20 s. The 6,000 steps then took 39 minutes, 2.6 steps/s on average.)
"""

from pathlib import Path

import ml_collections

from effgrot_jax import photos
from effgrot_jax.configs import general_stem

STAGE_2_MODEL = str(Path(__file__).resolve().parent.parent / "pretrained" / "general_v2")
STAGE_3_MODEL = str(Path(__file__).resolve().parent.parent / "pretrained" / "general_v3")  # this config's model
CLUTTER_VIEWS = str(photos.cache_root() / "data" / "clutter_pool")


def get_config() -> ml_collections.ConfigDict:
    config = general_stem.get_config()
    config.init.checkpoint = STAGE_2_MODEL
    config.train.num_steps = 6000
    config.optimizer.update(lr=1e-4, warmup_steps=200, end_lr=1e-5)
    config.data.background_mix.update(
        black=0.1, plain=0.05, builtin=0.15, photo=0.4, clutter=0.3, clutter_views=CLUTTER_VIEWS, photo_colour_prob=0.5
    )
    return config
