"""Stage 1 of the shipped model (pretrained/general_v1): cpu.py fine-tuned for real use (backgrounds,
detector boxes, any viewpoint); stage 2 is general_stem.py, stage 3 general_clutter.py.

Starts from the black-background cpu.py model (``config.init.checkpoint``) and trains on
procedural objects (data_gen version 2 shapes and materials, part of them seen from the whole
sphere with camera roll) whose every cached view variant is re-cropped with a jittered box
(+-10% shift and scale), put on a random background (black, a plain colour, built-in procedural
or a crop of a training photo), maybe partly occluded, and photometrically jittered.

    python -m data_gen render --out ~/.cache/effgrot_jax/data/v2_train360 --procedural 360 --views 100 --size 64 \
        --seed 20 --sphere-fraction 0.4 --workers 2
    python -m data_gen render --out ~/.cache/effgrot_jax/data/v1_train300 --procedural-version 1 --procedural 300 \
        --views 100 --size 64 --seed 0 --workers 2
    python -m effgrot_jax.train --config configs/general.py \
        --config.data.path ~/.cache/effgrot_jax/data/v2_train360,~/.cache/effgrot_jax/data/v1_train300 \
        --workdir ~/.cache/effgrot_jax/runs/general

Encoding dominates the cost on a CPU: every cached variant of every view is one encoder pass
(about 10 ms per 64x64 crop on 2 idle cores), so 660 objects x 100 views x 2 variants is about
132,000 passes; rerunning the command reuses the cache and resumes training.
"""

from pathlib import Path

import ml_collections

from effgrot_jax.configs import cpu

BLACK_BACKGROUND_MODEL = str(Path(__file__).resolve().parent.parent / "pretrained" / "cpu")


def get_config() -> ml_collections.ConfigDict:
    config = cpu.get_config()
    config.init.checkpoint = BLACK_BACKGROUND_MODEL
    config.train.num_steps = 12000
    config.optimizer.update(lr=2e-4, warmup_steps=300, end_lr=1e-5)
    config.data.update(backgrounds="mix", background_variants=2)
    config.data.background_mix.update(black=0.15, plain=0.1, builtin=0.2, photo=0.55)
    config.data.corruption.update(shift=0.1, scale=0.1, photometric=True, occluder_prob=0.2, clean_prob=0.1)
    config.checkpoint.update(every_steps=500, keep=3)
    config.eval.update(every_steps=1000, max_objects=10)
    return config
