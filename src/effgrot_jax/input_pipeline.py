"""Training batches: B objects x (K references + Q queries), views drawn without replacement per object.

The sampler is stateless: batch ``i`` is a pure function of ``(seed, i)`` (numpy's
``default_rng([seed, i])``). That makes it deterministic, trivially resumable (the data position
is the step number saved in the checkpoint) and identical on every host, without the per-record
state machinery of grain, whose record/index model does not fit a batch whose K changes from
step to step and whose records are view subsets of objects.

A batch is a dict of numpy arrays:
    ref_latents (B, K, h, w, C) float16, ref_rotations (B, K, 3, 3) float32,
    query_latents (B, Q, h, w, C) float16, query_rotations (B, Q, 3, 3) float32.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from effgrot_jax import latent_cache


class BatchIndices(NamedTuple):
    """objects (B,); views (B, K + Q), references first; variants (B, K + Q); num_refs K."""

    objects: np.ndarray
    views: np.ndarray
    variants: np.ndarray
    num_refs: int


def check_sampling(
    views_per_object: Sequence[int], names: Sequence[str], batch_objects: int, num_refs: Sequence[int], num_queries: int
) -> None:
    """Raises ValueError unless every batch can be drawn: enough objects, enough views per object."""
    if len(views_per_object) == 0:
        raise ValueError("the training split has no objects")
    if not num_refs or min(num_refs) < 1:
        raise ValueError(f"`config.train.num_refs` must be a non-empty list of positive counts, got {num_refs}")
    if batch_objects < 1 or num_queries < 1:
        raise ValueError(
            f"`config.train.batch_objects` and `num_queries` must be >= 1, got {batch_objects}, {num_queries}"
        )
    if len(views_per_object) < batch_objects:
        raise ValueError(
            f"`config.train.batch_objects`={batch_objects} but the training split has only "
            f"{len(views_per_object)} objects"
        )
    needed = max(num_refs) + num_queries
    short = [(name, v) for name, v in zip(names, views_per_object) if v < needed]
    if short:
        raise ValueError(
            f"{len(short)} training objects have fewer views than K + Q = {max(num_refs)} + {num_queries} "
            f"= {needed}, e.g. {short[0][0]!r} with {short[0][1]}"
        )


def sample_indices(
    seed: int,
    step: int,
    views_per_object: Sequence[int],
    batch_objects: int,
    num_refs: Sequence[int],
    num_queries: int,
    num_variants: int = 1,
    num_reference_variants: int | None = None,
) -> BatchIndices:
    """The indices of batch ``step``: a pure function of its arguments.

    ``num_reference_variants``: the references' variants count when they come from a cache of
    their own (None: the same ``num_variants`` as the queries).
    """
    rng = np.random.default_rng([seed, step])
    k = int(num_refs[rng.integers(len(num_refs))])
    objects = rng.choice(len(views_per_object), batch_objects, replace=False)
    views = np.stack([rng.permutation(views_per_object[o])[: k + num_queries] for o in objects])
    variants = rng.integers(num_variants, size=views.shape)
    if num_reference_variants is not None:
        variants[:, :k] = rng.integers(num_reference_variants, size=(batch_objects, k))
    return BatchIndices(objects, views, variants, k)


def split_refs_queries(latents: np.ndarray, rots: np.ndarray, num_refs: int) -> dict[str, np.ndarray]:
    """(B, K + Q, ...) latents and rotations -> the batch dict."""
    return {
        "ref_latents": latents[:, :num_refs],
        "ref_rotations": rots[:, :num_refs],
        "query_latents": latents[:, num_refs:],
        "query_rotations": rots[:, num_refs:],
    }


class LatentBatches:
    """Batches from cached latents in RAM: ``batches(step) -> dict`` (see the module docstring).

    ``reference_data``: the same objects and views cached another way (say, with the ground-truth
    box while ``data`` has jittered ones), to draw the references from; None: ``data`` serves both.
    """

    def __init__(
        self,
        data: latent_cache.CachedLatents,
        seed: int,
        batch_objects: int,
        num_refs: Sequence[int],
        num_queries: int,
        reference_data: latent_cache.CachedLatents | None = None,
    ):
        self.data, self.seed = data, seed
        self.views_per_object = [len(r) for r in data.rotations]
        self.batch_objects, self.num_refs, self.num_queries = batch_objects, tuple(num_refs), num_queries
        check_sampling(self.views_per_object, data.names, batch_objects, self.num_refs, num_queries)
        if reference_data is not None and (
            reference_data.names != data.names or [len(r) for r in reference_data.rotations] != self.views_per_object
        ):
            raise ValueError("LatentBatches: `reference_data` must hold the same objects and views as `data`")
        self.reference_data = reference_data

    def indices(self, step: int) -> BatchIndices:
        return sample_indices(
            self.seed,
            step,
            self.views_per_object,
            self.batch_objects,
            self.num_refs,
            self.num_queries,
            self.data.latents[0].shape[1],
            None if self.reference_data is None else self.reference_data.latents[0].shape[1],
        )

    def __call__(self, step: int) -> dict[str, np.ndarray]:
        idx = self.indices(step)
        k = idx.num_refs
        ref_source = self.data if self.reference_data is None else self.reference_data
        pick = lambda source, o, v, j: source.latents[o][v, j]  # noqa: E731
        latents = np.stack(
            [
                np.concatenate([pick(ref_source, o, v[:k], j[:k]), pick(self.data, o, v[k:], j[k:])])
                for o, v, j in zip(idx.objects, idx.views, idx.variants)
            ]
        )
        rots = np.stack([self.data.rotations[o][v] for o, v in zip(idx.objects, idx.views)])
        return split_refs_queries(latents, rots, k)


class OnTheFlyBatches:
    """Batches encoded every step from the stored images, each view on a fresh background.

    Holds every training object's images in RAM (400 objects x 100 views of 64x64 RGB: ~0.5 GB).
    ``objects``: list of ObjectViews; ``encode``: float images (N, c, c, 3) -> latents (N, h, w, C).
    """

    def __init__(
        self,
        objects: Sequence,
        encode,
        seed: int,
        batch_objects: int,
        num_refs: Sequence[int],
        num_queries: int,
        crop_size: int,
        backgrounds: str,
    ):
        self.objects, self.encode, self.seed, self.crop_size = list(objects), encode, seed, crop_size
        self.source = latent_cache.background_source(backgrounds)
        self.views_per_object = [len(o.rotations) for o in self.objects]
        self.batch_objects, self.num_refs, self.num_queries = batch_objects, tuple(num_refs), num_queries
        check_sampling(self.views_per_object, [o.name for o in self.objects], batch_objects, self.num_refs, num_queries)

    def __call__(self, step: int) -> dict[str, np.ndarray]:
        idx = sample_indices(
            self.seed, step, self.views_per_object, self.batch_objects, self.num_refs, self.num_queries
        )
        rng = np.random.default_rng([self.seed, step, 1])  # the backgrounds' stream, apart from the indices'
        images = np.concatenate(
            [
                latent_cache.prepare_views(
                    self.objects[o].images[v],
                    None if self.objects[o].masks is None else self.objects[o].masks[v],
                    self.crop_size,
                    self.source,
                    1,
                    rng,
                )[:, 0]
                for o, v in zip(idx.objects, idx.views)
            ]
        )
        latents = self.encode(images).astype(np.float16)
        latents = latents.reshape(idx.views.shape + latents.shape[1:])
        rots = np.stack([np.asarray(self.objects[o].rotations, np.float32)[v] for o, v in zip(idx.objects, idx.views)])
        return split_refs_queries(latents, rots, idx.num_refs)
