"""The paper's training recipe (Eff-GRot, WACV 2026, section 4.1).

ViT-S (d=384, 12 blocks, 6 heads), 10 objects a batch with 64 references and 30 queries each,
AdamW at a constant 1e-5, 64x64 crops, 2,000 steps, TAESD latents, background augmentation.
The paper starts from DINOv2 weights: set ``--config.init.dinov2_path=...`` when you have them.

    python -m effgrot_jax.train --config configs/paper.py --config.data.path data/renders --workdir runs/paper
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.seed = 0

    config.model = ml_collections.ConfigDict(
        dict(
            embed_dim=384,
            depth=12,
            num_heads=6,
            mlp_ratio=4.0,
            layerscale_init=1.0,
            attention="query_isolation",
            dtype="float32",
            stem_width=0,  # hidden width of the latent stem (model.LatentStem); 0: none
            retrieval_dim=0,  # width of the retrieval head (model docstring); 0: none
        )
    )
    # Optional DINOv2 checkpoint loaded into the freshly initialised transformer.
    # Optional: a model this project trained (workdir, checkpoint or inference export) to start from
    # (fine-tuning: its params and latent statistics, a fresh optimiser).
    config.init = ml_collections.ConfigDict(
        dict(
            dinov2_path=ml_collections.FieldReference(None, field_type=str),
            checkpoint=ml_collections.FieldReference(None, field_type=str),
        )
    )

    config.train = ml_collections.ConfigDict(
        dict(
            num_steps=2000,
            batch_objects=10,
            num_queries=30,
            num_refs=(64,),
            rotation_augmentation=True,
            # A net with a retrieval head adds `weight` x the cross-entropy of its scores against
            # softmax(-angle / target_deg) over the references (objective.retrieval_loss).
            retrieval=ml_collections.ConfigDict(dict(weight=0.1, target_deg=5.0)),
        )
    )
    config.optimizer = ml_collections.ConfigDict(
        dict(lr=1e-5, warmup_steps=0, end_lr=1e-5, weight_decay=0.01, grad_clip=1.0)
    )
    config.encoder = ml_collections.ConfigDict(
        dict(
            name="taesd",
            path=ml_collections.FieldReference(None, field_type=str),
            # Tests and benchmarks: a randomly initialised encoder of this architecture (no weights file).
            random_init=False,
        )
    )
    # A foreground segmenter in front of the encoder (a folder with segmenter.json: train_segmenter's
    # WORKDIR/segmenter, or a predictor folder that has one): the caches, the validation and the
    # exported predictor all see its output. "" trains on the crops as they are.
    config.segmenter = ml_collections.ConfigDict(dict(path=""))
    config.data = ml_collections.ConfigDict(
        dict(
            path=ml_collections.FieldReference(None, field_type=str),
            crop_size=64,
            backgrounds="builtin",  # 'none' | 'builtin' | 'mix' (background_mix) | a folder of background images
            background_variants=4,  # cached latents per view, each on a different background
            # With backgrounds='mix': relative weights of black, one plain colour, built-in procedural
            # and photo backgrounds (random crops of the images in `photos`, colours remixed with
            # `photo_colour_prob`), and clutter (other objects' views from the data_gen folder
            # `clutter_views` pasted over one of the others). See augment.BackgroundMix.
            background_mix=ml_collections.ConfigDict(
                dict(
                    black=0.15,
                    plain=0.1,
                    builtin=0.2,
                    photo=0.55,
                    photos=ml_collections.FieldReference(None, field_type=str),
                    clutter=0.0,
                    clutter_views=ml_collections.FieldReference(None, field_type=str),
                    photo_colour_prob=0.0,
                )
            ),
            # Detector-like crops (augment.Corruption): box shift/scale as a fraction of the crop,
            # photometric jitter, occluder probability; applied to every cached variant. All off: renders as they are.
            corruption=ml_collections.ConfigDict(
                dict(shift=0.0, scale=0.0, photometric=False, occluder_prob=0.0, clean_prob=0.0)
            ),
            # References as a user onboards them: with separate_references, every training
            # object's references come from a cache of their own (`reference_variants` variants per
            # view, made with `reference_corruption`, e.g. backgrounds but the ground-truth box), the
            # queries from the cache above.
            separate_references=False,
            reference_variants=1,
            reference_corruption=ml_collections.ConfigDict(
                dict(shift=0.0, scale=0.0, photometric=False, occluder_prob=0.0, clean_prob=0.0)
            ),
            # Share of the objects turned a shaded grey in all their cached views (latent_cache.object_colours).
            grey_object_prob=0.0,
            on_the_fly_encoding=False,  # encode every batch with fresh backgrounds instead of the cache
            encode_batch_size=64,
        )
    )
    config.checkpoint = ml_collections.ConfigDict(dict(every_steps=500, keep=3))
    # detector_views: validate on held-out objects shown like issue 8's photo rows (photos behind
    # every view, jittered query boxes; train.detector_val_set) instead of on the training caches.
    config.eval = ml_collections.ConfigDict(
        dict(every_steps=500, refs=(16, 32, 64), max_objects=20, detector_views=False, photos="", query_jitter=0.1)
    )
    config.log = ml_collections.ConfigDict(dict(every_steps=10))
    return config
