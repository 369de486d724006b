"""The trained-model bundle: a net, its variables, its encoder and crop size; images and rotations
in, rotations out. Every caller (evaluation, training validation, demo, experiments, benchmark,
CLIs) goes through it.

    predictor = load(path)                              # shipped folder, training workdir or checkpoint folder
    latents = predictor.encode(images)                  # (N, H, W, 3) uint8 or float in [0, 1] -> (N, h, w, C)
    obj = predictor.onboard(ref_images, ref_rotations)  # (K, H, W, 3), (K, 3, 3) -> Onboarded
    R = predictor.predict(obj, query_images)            # (Q, 3, 3) numpy
    R, attention = predictor.predict(obj, query_images, return_attention=True)   # attention (Q, K)
    R, scores = predictor.predict(obj, query_images, return_scores=True)   # (Q, K): a retrieval head's, else latent scores
    R_best = predictor.retrieve(obj, scores)            # the top-scored reference's rotation (Q, 3, 3)
    predictor.estimate                                  # how predict combines regression and retrieval (estimates.py)
    predictor.inplane_aug                               # when onboard adds in-plane rolled references (inplane.py)
    predictor.adapt_steps                               # onboard fine-tunes the net on the references (adapt.py)
    predictor.query_mask_choices                        # more foreground powers predict encodes each query at, keeping
                                                        # the prediction whose attention spread is smallest
    obj = predictor.onboard(ref_images, ref_rotations, masks=ref_masks)  # masks (K, H, W): with segmenter_adapt_steps,
                                                        # the segmenter is fine-tuned on them (and on extra views
                                                        # with extra_masks) first (adapt.adapt_segmenter);
                                                        # with adapt_query_views, the net adapts on query-like
                                                        # copies (adapt.query_views)
    obj = predictor.onboard(ref_images, ref_rotations, extra_images=views, extra_rotations=R, extra_masks=masks)
                                                        # the net adapts on more labelled views (N, H, W, 3) besides
                                                        # the references, e.g. renders of a mesh (adapt.ExtraViews)
    obj = predictor.onboard_frames(frames, boxes, K, R)  # full frames (K, H, W, 3), boxes (K, 4) [x, y, w, h], K (3, 3)
    R = predictor.predict_frames(obj, frames, boxes, K)  # rotations in the full frames' cameras
    predictor.save(directory, obj)                      # obj optional; load_onboarded(directory) reads both back
    predictor.latent_shape, predictor.embed_dim, predictor.crop_size, predictor.encoder_fingerprint

Images are object-centred crops of any size; they are resized to ``crop_size`` x ``crop_size``
with ``cv2.INTER_AREA``. Onboarding and prediction from latents (``onboard_latents``,
``predict_latents``) skip the encoder. Full frames with boxes and intrinsics go through crop
cameras (``crop_camera.cut_views``: perspective crops, labels ``R_ray^T R`` in, predictions
``R_ray R`` out), so objects away from the image centre are read as centred training views are.

On-disk format (``FORMAT`` version ``FORMAT_VERSION``), one folder for a shipped model and for an
onboarded object: ``variables.safetensors`` (params and latent_stats, flattened with ``/``),
``references.safetensors`` (only with an onboarded object: its cached tokens/keys/values, latents and
reference rotations, an adapted object's net parameters under ``params/`` and its adapted segmenter under
``segmenter/``), ``segmenter.safetensors`` and ``segmenter.json`` (only with a segmenter) and
``predictor.json`` (format, version, net fields, crop size, encoder name, fingerprint and
``random_init``, training config and step when known, number of references, ``estimate``,
``segmenter``, ``inplane_aug``, ``flag_threshold``, ``adapt_steps``, ``adapt_learning_rate``,
``segmenter_adapt_steps``, ``adapt_query_views``, ``query_mask_choices``; with an onboarded object whose estimate onboarding chose,
``onboarded_estimate``), each written atomically, ``predictor.json`` last.

    python -m effgrot_jax.predictor export RUN OUT    # a training run's latest checkpoint -> OUT
    python -m effgrot_jax.predictor attach-segmenter MODEL SEGMENTER OUT [--symmetries 8 --query-symmetries 1]
    python -m effgrot_jax.predictor configure MODEL OUT --estimate E --inplane-aug P --flag-threshold T --adapt-steps N --adapt-learning-rate R \
        --segmenter-adapt-steps N --adapt-query-views V --query-mask-choices 3
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from flax import traverse_util
from safetensors.numpy import load_file

from effgrot_jax import (
    adapt,
    baselines,
    checkpoint,
    confidence,
    crop_camera,
    encoders,
    estimates,
    inplane,
    model,
    rotations,
    symmetry,
    validation,
)
from effgrot_jax import segmenter as seg_lib
from effgrot_jax.batching import map_in_chunks
from effgrot_jax.files import write_bytes_atomic, write_safetensors_atomic

FORMAT = "effgrot-predictor"
FORMAT_VERSION = 2
METADATA, VARIABLES, REFERENCES = "predictor.json", "variables.safetensors", "references.safetensors"
ADAPTED = "params"  # prefix of an adapted object's net parameters in REFERENCES
ADAPTED_SEGMENTER = "segmenter"  # prefix of an adapted object's segmenter variables in REFERENCES
BATCH_SIZE = 64  # images encoded (and queries predicted) per call: bounds activation memory


def _as_uint8(images) -> np.ndarray:
    """Images float in [0, 1] -> uint8, rounded."""
    return np.round(np.asarray(images) * 255.0).astype(np.uint8)


class Onboarded(NamedTuple):
    """One object's onboarded references: ``references`` the net's cached pytree, ``rotations`` (K, 3, 3),
    ``latents`` (K, h, w, C) their encoder latents (the latent scores of a net without a retrieval head,
    estimates.py; None in objects saved before they were kept); ``params``: the net's parameters
    adapted to this object (adapt.py), which ``predict`` uses instead of the model's; None: not adapted;
    ``segmenter``: the variables of the model's segmenter adapted to this object (adapt.adapt_segmenter),
    which its references were encoded through and its queries are; None: the model's segmenter;
    ``estimate``: how ``predict`` combines regression and retrieval for this object where onboarding
    chose otherwise than the predictor on its extra views (``"regression"``, estimates.chosen_on_labelled);
    None: the predictor's :attr:`Predictor.estimate`."""

    references: model.References
    rotations: np.ndarray
    latents: jax.Array | None = None
    params: dict | None = None
    segmenter: dict | None = None
    estimate: str | None = None

    @property
    def num_references(self) -> int:
        return int(self.rotations.shape[0])


_combine = jax.jit(estimates.combine, static_argnums=0)
_foreground = jax.jit(seg_lib.foreground, static_argnums=(0, 3))
_segmented = jax.jit(
    lambda variables, images, settings: seg_lib.prepare(settings._replace(variables=variables), images),
    static_argnums=2,
)


def _estimated(net, variables, onboarded, latents, return_attention, return_scores, estimate):
    """model.predict (which checks concrete latents) with the rotations combined by ``estimate``, by the
    retrieval head's scores or, for a net without one, the latent scores (``baselines.latent_scores``),
    which ``return_scores`` returns too."""
    wants_scores = return_scores or estimates.uses_scores(estimate)
    head = bool(net.retrieval_dim)
    out = model.predict(net, variables, onboarded.references, latents, return_attention, wants_scores and head)
    regressed, *extras = out if isinstance(out, tuple) else (out,)  # extras: [attention,] [head's scores]
    scores = None
    if head and wants_scores:
        scores = extras.pop()
    elif wants_scores:
        stats = variables["latent_stats"]
        scores = baselines.latent_scores(onboarded.latents, latents, stats["mean"], stats["std"])
    if estimate != "regression":
        regressed = _combine(estimate, regressed, scores, jnp.asarray(onboarded.rotations, jnp.float32))
    extras += [scores] if return_scores else []
    return (regressed, *extras) if extras else regressed


@functools.partial(jax.jit, static_argnums=(0, 1, 6, 7, 8))
def _predict_images(net, encoder_apply, encoder_params, variables, onboarded, images, *flags):
    return _estimated(net, variables, onboarded, encoder_apply(encoder_params, images), *flags)


class Predictor:
    """A trained net with its encoder. ``config`` and ``step``: the training run's, when known.
    ``estimate``: how :meth:`predict` turns a retrieval head's scores and the regression into one
    rotation (:mod:`effgrot_jax.estimates`; a net without the head scores references by their latents).
    ``segmenter``: if given, every crop (references and queries) has its background removed by it
    before the encoder sees it (:mod:`effgrot_jax.segmenter`). ``inplane_aug``: the policy by which
    :meth:`onboard` adds in-plane rolled copies of the references (:data:`inplane.POLICIES`).
    ``flag_threshold``: above it, ``confidence.FLAG_SCORE`` marks a prediction not to be trusted (``predict``'s
    flag); chosen per model by experiments/trust_scores.py, the default is the one chosen for ``pretrained/cpu``.
    ``adapt_steps``: above zero, :meth:`onboard` fine-tunes the net that many steps on the object's
    references (:mod:`effgrot_jax.adapt`) and the onboarded object carries its own parameters;
    ``adapt_learning_rate``: the rate of those steps; both are read from :attr:`adapt_config` (adapt.AdaptConfig).
    ``segmenter_adapt_steps``: above zero, :meth:`onboard` given the references' masks first fine-tunes the
    segmenter that many steps on them and on any extra views with masks (adapt.adapt_segmenter,
    :attr:`segmenter_adapt_config`).
    ``query_mask_choices``: foreground powers (``segmenter.Segmenter.mask_power``) at which :meth:`predict`
    also encodes each query, besides the segmenter's own; of the predictions it keeps, per query, the one
    whose attention spread (``confidence.FLAG_SCORE``) is smallest, the segmenter's own on a tie. Each
    choice costs a query another pass through segmenter, encoder and net."""

    def __init__(
        self,
        net: model.EffGRot,
        variables: dict,
        encoder,
        crop_size: int = 64,
        config: ml_collections.ConfigDict | None = None,
        step: int | None = None,
        estimate: str = "regression",
        segmenter: seg_lib.Segmenter | None = None,
        inplane_aug: str = "never",
        flag_threshold: float = confidence.FLAG_THRESHOLD,
        adapt_steps: int = 0,
        adapt_learning_rate: float = adapt.AdaptConfig().learning_rate,
        segmenter_adapt_steps: int = 0,
        adapt_query_views: int = 0,
        query_mask_choices: tuple[float, ...] = (),
    ):
        estimates.check_estimate(estimate)
        query_mask_choices = tuple(seg_lib.check_mask_power(p, "query_mask_choices") for p in query_mask_choices)
        if query_mask_choices and segmenter is None:
            raise ValueError(
                "`query_mask_choices` are powers of a segmenter's foreground, and this model has none "
                "(with_query_mask_choices(()), or `configure --query-mask-choices` with no value)"
            )
        adapt_config = adapt.AdaptConfig(steps=adapt_steps, learning_rate=adapt_learning_rate)
        adapt.check_config(adapt_config)
        segmenter_adapt_config = adapt.SegmenterAdaptConfig(steps=segmenter_adapt_steps)
        adapt.check_segmenter_config(segmenter_adapt_config)
        if segmenter_adapt_steps and segmenter is None:
            raise ValueError(
                "`segmenter_adapt_steps` > 0 adapts a segmenter, and this model has none "
                "(with_segmenter_adapt_steps(0), or `configure --segmenter-adapt-steps 0`)"
            )
        if int(adapt_query_views) != adapt_query_views or adapt_query_views < 0:
            raise ValueError(f"`adapt_query_views` must be an integer >= 0, got {adapt_query_views}")
        inplane.check_policy(inplane_aug)
        if not (np.isfinite(flag_threshold) and flag_threshold > 0):
            raise ValueError(f"`flag_threshold` must be a positive number of degrees, got {flag_threshold}")
        if crop_size <= 0 or crop_size % encoders.DOWNSAMPLING:
            raise ValueError(f"`crop_size` must be a positive multiple of {encoders.DOWNSAMPLING}, got {crop_size}")
        channels, in_features = model.latent_channels(variables), model.latent_features(variables)
        side = crop_size // encoders.DOWNSAMPLING
        if encoder.latent_channels != channels or side * side * channels != in_features:
            raise ValueError(
                f"`encoder` {encoder.name!r} gives {encoder.latent_channels}-channel latents of "
                f"{side}x{side} at crop_size {crop_size}, but the net was built for "
                f"{channels} channels and h*w*C = {in_features}: use the encoder and crop size it was trained with"
            )
        self.net, self.variables, self.encoder, self.crop_size = net, variables, encoder, crop_size
        self.config, self.step, self.estimate, self.segmenter = config, step, estimate, segmenter
        self.inplane_aug, self.flag_threshold = inplane_aug, float(flag_threshold)
        self.adapt_config = adapt_config._replace(steps=int(adapt_steps), learning_rate=float(adapt_learning_rate))
        self.segmenter_adapt_config = segmenter_adapt_config._replace(steps=int(segmenter_adapt_steps))
        self.adapt_query_views = int(adapt_query_views)
        self._image_encoder = encoder if segmenter is None else seg_lib.in_front_of(encoder, segmenter)
        self._encode = encoders.make_batched_encode(self._image_encoder, BATCH_SIZE)
        self._query_encoder, self._encode_queries = self._image_encoder, self._encode
        if segmenter is not None and seg_lib.queries_apart(segmenter):
            self._query_encoder = seg_lib.in_front_of(encoder, seg_lib.for_queries(segmenter))
            self._encode_queries = encoders.make_batched_encode(self._query_encoder, BATCH_SIZE)
        self.query_mask_choices = query_mask_choices
        self._choice_encoders = tuple(
            seg_lib.in_front_of(encoder, seg_lib.for_queries(segmenter)._replace(mask_power=power))
            for power in query_mask_choices
        )

    def _replace(self, **changes) -> Predictor:
        fields = dict(
            net=self.net,
            variables=self.variables,
            encoder=self.encoder,
            crop_size=self.crop_size,
            config=self.config,
            step=self.step,
            estimate=self.estimate,
            segmenter=self.segmenter,
            inplane_aug=self.inplane_aug,
            flag_threshold=self.flag_threshold,
            adapt_steps=self.adapt_steps,
            adapt_learning_rate=self.adapt_learning_rate,
            segmenter_adapt_steps=self.segmenter_adapt_steps,
            adapt_query_views=self.adapt_query_views,
            query_mask_choices=self.query_mask_choices,
        )
        return Predictor(**{**fields, **changes})

    def with_estimate(self, estimate: str) -> Predictor:
        """The same model, combining its outputs by ``estimate`` (estimates.ESTIMATES)."""
        return self._replace(estimate=estimate)

    def with_inplane_aug(self, policy: str) -> Predictor:
        """The same model, onboarding by the in-plane augmentation ``policy`` (inplane.POLICIES)."""
        return self._replace(inplane_aug=policy)

    def with_flag_threshold(self, threshold: float) -> Predictor:
        """The same model, flagging predictions whose ``confidence.FLAG_SCORE`` exceeds ``threshold``."""
        return self._replace(flag_threshold=threshold)

    def with_adapt_steps(self, steps: int, learning_rate: float | None = None) -> Predictor:
        """The same model, fine-tuning its net ``steps`` steps on each object it onboards (0: never),
        at ``learning_rate`` (None: this model's)."""
        rate = self.adapt_learning_rate if learning_rate is None else learning_rate
        return self._replace(adapt_steps=steps, adapt_learning_rate=rate)

    def with_segmenter_adapt_steps(self, steps: int) -> Predictor:
        """The same model, fine-tuning its segmenter ``steps`` steps on each object onboarded with masks (0: never)."""
        return self._replace(segmenter_adapt_steps=steps)

    def with_adapt_query_views(self, copies: int) -> Predictor:
        """The same model, adapting its net on each object onboarded with masks by predicting every held-out
        reference half the time from one of ``copies`` query-like copies of it, else from itself (adapt.query_views;
        0: always from itself)."""
        if copies and not self.adapt_steps:
            raise ValueError(
                "`adapt_query_views` shapes the net's adaptation, and this model adapts 0 steps: with_adapt_steps(N) first"
            )
        return self._replace(adapt_query_views=copies)

    def with_query_mask_choices(self, powers) -> Predictor:
        """The same model, also encoding each query at these foreground powers and keeping the prediction
        with the smallest attention spread (``()``: the segmenter's own power only)."""
        return self._replace(query_mask_choices=tuple(powers))

    @property
    def uses_masks(self) -> bool:
        """Whether :meth:`onboard` does more with the references' masks than without them."""
        return bool(self.segmenter_adapt_steps or (self.adapt_steps and self.adapt_query_views))

    @property
    def adapt_steps(self) -> int:
        return self.adapt_config.steps

    @property
    def segmenter_adapt_steps(self) -> int:
        return self.segmenter_adapt_config.steps

    @property
    def adapt_learning_rate(self) -> float:
        return self.adapt_config.learning_rate

    def adapted_variables(self, onboarded: Onboarded) -> dict:
        """The variables that predict with ``onboarded``: the model's, with its adapted parameters if any."""
        return self.variables if onboarded.params is None else {**self.variables, "params": onboarded.params}

    def inplane_policy(self, policy: str | None = None) -> str:
        """``policy``, or this model's :attr:`inplane_aug` where it is None."""
        return self.inplane_aug if policy is None else policy

    def rolls_references(self, ref_rotations, policy: str | None = None) -> bool:
        """Whether references with rotations (K, 3, 3) get in-plane rolled copies under ``policy``
        (None: this model's :attr:`inplane_aug`)."""
        return inplane.wants_rolls(self.inplane_policy(policy), ref_rotations)

    def reference_views(self, images, ref_rotations, inplane_aug: str | None = None):
        """The references :meth:`onboard` makes of views (K, S, S, 3), (K, 3, 3) under the in-plane policy
        ``inplane_aug`` (None: this model's): as given, or with their rolled copies (K' = 5K, angle-major),
        images in their own dtype. Onboard the result with ``inplane_aug="never"`` to keep one crop per reference."""
        return inplane.apply_policy(self.inplane_policy(inplane_aug), images, ref_rotations)

    def with_segmenter(self, segmenter: seg_lib.Segmenter | None) -> Predictor:
        """The same model with ``segmenter`` removing backgrounds before encoding (None: without one)."""
        return self._replace(segmenter=segmenter)

    def foreground(self, images) -> np.ndarray:
        """The segmenter's foreground probabilities (N, S, S) of images (N, H, W, 3) at the crop size."""
        if self.segmenter is None:
            raise ValueError("Predictor.foreground: this model has no segmenter (see with_segmenter)")
        widths = tuple(self.segmenter.widths)
        return map_in_chunks(
            lambda x: _foreground(widths, self.segmenter.variables, x, self.segmenter.symmetries),
            self._prepare(images, "images"),
            BATCH_SIZE,
        )

    def encoder_input(self, images, queries: bool = False) -> np.ndarray:
        """What the encoder sees of images (N, H, W, 3) as references (as queries with ``queries``):
        float32 (N, S, S, 3) in [0, 1] at the crop size, with the background removed (and the object
        centred) when there is a segmenter."""
        images = self._prepare(images, "images")
        if self.segmenter is None:
            return images
        seg = seg_lib.for_queries(self.segmenter) if queries else self.segmenter
        return map_in_chunks(lambda x: _segmented(seg.variables, x, seg_lib.settings_of(seg)), images, BATCH_SIZE)

    # ------------------------------------------------------------------ what the model expects

    @property
    def latent_shape(self) -> tuple[int, int, int]:
        """(h, w, C) of the latents the net takes."""
        side = self.crop_size // encoders.DOWNSAMPLING
        return side, side, self.encoder.latent_channels

    @property
    def embed_dim(self) -> int:
        return self.net.embed_dim

    @property
    def latent_stats(self) -> dict:
        """Per-channel ``{'mean', 'std'}`` (C,) the net standardises latents with."""
        return self.variables["latent_stats"]

    @property
    def encoder_name(self) -> str:
        return self.encoder.name

    @property
    def encoder_fingerprint(self) -> str:
        return self.encoder.fingerprint

    @property
    def image_encoder(self) -> encoders.Encoder:
        """What turns crops into latents: the encoder, with the segmenter in front when there is one."""
        return self._image_encoder

    @property
    def query_encoder(self) -> encoders.Encoder:
        """What turns query crops into latents: :attr:`image_encoder`, or where the segmenter has its own
        ``query_symmetries`` or ``query_mask_power``, the encoder behind the segmenter at those
        (``segmenter.for_queries``)."""
        return self._query_encoder

    @property
    def encodes_queries_apart(self) -> bool:
        """Whether queries go through another encoder than references (:attr:`query_encoder`)."""
        return self._query_encoder is not self._image_encoder

    # ------------------------------------------------------------------ images -> latents -> rotations

    def _prepare(self, images, name: str) -> np.ndarray:
        """Validated float32 (B, crop, crop, 3) in [0, 1]."""
        return encoders.resize_square(validation.check_images(images, name), self.crop_size)

    def encode(self, images) -> np.ndarray:
        """Latents (N, h, w, C) float32 of reference images (N, H, W, 3), uint8 or float in [0, 1]."""
        return self._encode(self._prepare(images, "images"))

    def encode_queries(self, images, onboarded: Onboarded | None = None) -> np.ndarray:
        """:meth:`encode` for query images, through :attr:`query_encoder` (what :meth:`predict` encodes with),
        with ``onboarded``'s adapted segmenter where it has one: pass the object whose latents these are
        for :meth:`predict_latents`, or an adapted object's queries go through the model's segmenter."""
        images = self._prepare(images, "images")
        if onboarded is None or onboarded.segmenter is None:
            return self._encode_queries(images)
        return encoders.make_batched_encode(self._query_encoder_for(onboarded), BATCH_SIZE)(images)

    def _query_encoder_for(self, onboarded: Onboarded) -> encoders.Encoder:
        """:attr:`query_encoder`, behind ``onboarded``'s adapted segmenter where it has one (checked to fit)."""
        self._check_segmenter_fits(onboarded)
        return self._adapted_encoder(self._query_encoder, onboarded)

    def _adapted_encoder(self, encoder: encoders.Encoder, onboarded: Onboarded) -> encoders.Encoder:
        """``encoder`` (one of this model's behind its segmenter) behind ``onboarded``'s adapted segmenter where it has one."""
        if onboarded.segmenter is None:
            return encoder
        return self._with_segmenter_variables(encoder, onboarded.segmenter)

    def _with_segmenter_variables(self, encoder: encoders.Encoder, variables: dict) -> encoders.Encoder:
        """``encoder`` (one of this model's, with its segmenter in front) with other segmenter variables:
        the same jitted function, so nothing compiles again. It keeps ``encoder``'s fingerprint, so it
        must never key a latent cache."""
        return encoder._replace(params=(variables, self.encoder.params))

    def _check_segmenter_fits(self, onboarded: Onboarded) -> None:
        """Raises ValueError where ``onboarded`` carries an adapted segmenter this model cannot run."""
        if onboarded.segmenter is None:
            return
        shapes = lambda tree: jax.tree.map(np.shape, tree)  # noqa: E731
        if self.segmenter is None or shapes(onboarded.segmenter) != shapes(self.segmenter.variables):
            raise ValueError(
                "this object was onboarded with an adapted segmenter, and this model has no segmenter of its "
                "shape: predict with the model it was onboarded with, or onboard it again"
            )

    def onboard_latents(
        self, latents, ref_rotations, symmetries=None, query_latents=None, extra: adapt.ExtraViews | None = None
    ) -> Onboarded:
        """References from latents (K, h, w, C) and rotations (K, 3, 3); with :attr:`adapt_steps`, the
        net is first fine-tuned on them (adapt.py), predicting held-out references half the time from one of
        their query-like copies ``query_latents`` (V, K, h, w, C) where given, else from themselves, or where
        ``extra`` (adapt.ExtraViews) is given, predicting those views from every reference instead. Where
        this predictor's estimate can differ from the regression for these references
        (estimates.differs_from_regression), every 8th viewpoint of the extra views is held out of that
        (adapt.split_extra) and the object's estimate is chosen on them (:attr:`Onboarded.estimate`,
        estimates.chosen_on_labelled).
        ``symmetries`` (S, 3, 3), the object's symmetry rotations (``effgrot_jax.symmetry``) where known:
        the references (and extra views) are labelled with their equivalents nearest the identity
        (:func:`symmetry.canonical_rotations`), and predictions are then one of the equivalent rotations."""
        ref_rotations = rotations.check_rotations(ref_rotations, "rotations")
        if ref_rotations.ndim != 3:
            raise ValueError(f"`rotations` must have shape (K, 3, 3), got {ref_rotations.shape}")
        validation.check_same_count(latents, ref_rotations, "images", "rotations")
        if extra is not None:
            self._check_adapts_on_extra()
        if symmetries is not None:
            ref_rotations = symmetry.canonical_rotations(ref_rotations, symmetries)
            if extra is not None:
                extra = extra._replace(rotations=symmetry.canonical_rotations(extra.rotations, symmetries))
        checked_on = None
        if extra is not None and estimates.differs_from_regression(self.estimate, ref_rotations):
            extra, checked_on = adapt.split_extra(extra)  # checked_on None: a single viewpoint, nothing to spare
        params = None
        if self.adapt_steps:
            config = self.adapt_config
            params, _ = adapt.adapt_params(
                self.net, self.variables, latents, ref_rotations, config, query_latents, extra
            )
        onboarded = Onboarded(None, ref_rotations, jnp.asarray(latents, jnp.float32), params)
        references = model.onboard(self.net, self.adapted_variables(onboarded), latents, ref_rotations)
        onboarded = onboarded._replace(references=references)
        if checked_on is not None:
            onboarded = onboarded._replace(estimate=self._estimate_on(onboarded, checked_on, symmetries))
        return onboarded

    def _estimate_on(self, onboarded: Onboarded, held: adapt.ExtraViews, symmetries) -> str | None:
        """``"regression"`` where that is right on more of the extra views held out of adaptation than
        this predictor's estimate is, else None (this predictor's, which ``with_estimate`` still changes)."""
        regressing = onboarded._replace(estimate="regression")
        regressed, scores = self.predict_latents(regressing, held.latents, return_scores=True)
        chosen = estimates.chosen_on_labelled(
            self.estimate, regressed, scores, onboarded.rotations, held.rotations, symmetries
        )
        return None if chosen == self.estimate else chosen

    def estimate_for(self, onboarded: Onboarded) -> str:
        """The estimate ``predict`` uses for ``onboarded``: its own where onboarding chose one, else :attr:`estimate`."""
        return onboarded.estimate or self.estimate

    def onboard(
        self,
        images,
        ref_rotations,
        inplane_aug: str | None = None,
        symmetries=None,
        masks=None,
        extra_images=None,
        extra_rotations=None,
        extra_masks=None,
    ) -> Onboarded:
        """References from images (K, H, W, 3) and their rotations (K, 3, 3); ``symmetries``: see
        :meth:`onboard_latents`. ``masks`` (K, H, W), the object's pixels in each image: where given and
        :attr:`segmenter_adapt_steps` is above zero, the segmenter is first fine-tuned on them
        (adapt.adapt_segmenter, on the K views as given, and on the extra views with ``extra_masks``; without
        ``masks`` it is not adapted); the references (rolled copies included) and later queries go through it. Where
        given and :attr:`adapt_query_views` and :attr:`adapt_steps` are above zero, net adaptation predicts held-out
        references half the time from one of that many query-like copies of each (adapt.query_views, encoded as
        queries are).

        ``extra_images`` (N, H, W, 3) with ``extra_rotations`` (N, 3, 3): more labelled views of the object
        (renders of its mesh besides the references), never references: each step predicts some of them
        from every reference instead of holding references out (adapt.ExtraViews). With ``extra_masks``
        (N, H, W) each is shown as itself and as a query-like copy (adapt.query_views, one copy each; with
        :attr:`query_mask_choices` the copies go through the queries' powers in turn, as :meth:`predict`'s
        encodings of a query will). Where
        the references are dense enough, some choose the object's estimate instead (:meth:`onboard_latents`).

        ``inplane_aug``: the policy (``inplane.POLICIES``; None: this model's :attr:`inplane_aug`)
        by which every reference is also rolled in-plane by each of ``inplane.INPLANE_ANGLES_DEG``
        (image and rotation together, paper 4.1): 5x the references, for queries seen with camera
        roll (each query then costs more).
        """
        image_shape = np.shape(images)
        images = self._prepare(images, "images")
        validation.check_same_count(images, np.asarray(ref_rotations), "images", "rotations")
        ref_rotations = rotations.check_rotations(ref_rotations, "rotations")
        if symmetries is not None:
            rotations.check_rotations(symmetries, "symmetries")
        if masks is not None and np.shape(masks) != image_shape[:3]:
            raise ValueError(f"`masks` must be (K, H, W) = {image_shape[:3]}, as the images, got {np.shape(masks)}")
        if extra_images is not None:
            extra_images, extra_rotations, extra_masks = self._checked_extra(extra_images, extra_rotations, extra_masks)
        elif extra_rotations is not None or extra_masks is not None:
            raise ValueError("`extra_rotations` and `extra_masks` come with `extra_images`")
        views, view_rotations = self.reference_views(images, ref_rotations, inplane_aug)
        with_masks = masks is not None and self.uses_masks
        adapted = None
        if with_masks:
            masks = self._resized_masks(masks)
            seg_images, seg_masks = images, masks[..., 0] > 0.5
            if extra_masks is not None:  # renders of the mesh: more of the object's look to adapt on
                seg_images = np.concatenate([seg_images, extra_images])
                seg_masks = np.concatenate([seg_masks, extra_masks])
            adapted = self._adapted_segmenter(seg_images, seg_masks)
        encode, *encode_queries = self._batched_encodes(adapted)
        query_latents, extra = None, None
        if extra_images is not None:
            extra = self._extra_views(extra_images, extra_rotations, extra_masks, encode, encode_queries)
        elif with_masks and self.adapt_steps and self.adapt_query_views:
            view_masks, _ = self.reference_views(masks, ref_rotations, inplane_aug)  # rolled as the views are
            copies = adapt.query_views(
                _as_uint8(views), view_masks[..., 0] > 0.5, self.adapt_query_views, self.adapt_config.seed
            )
            query_latents = encode_queries[0](copies.reshape(-1, *copies.shape[2:]).astype(np.float32) / 255.0)
            query_latents = query_latents.reshape(*copies.shape[:2], *query_latents.shape[1:])
        onboarded = self.onboard_latents(encode(views), view_rotations, symmetries, query_latents, extra)
        return onboarded._replace(segmenter=adapted)

    def _checked_extra(self, images, extra_rotations, masks) -> tuple:
        """Extra views prepared (N, S, S, 3) float, their rotations (N, 3, 3) and masks (N, S, S) bool or None."""
        self._check_adapts_on_extra()
        if self.adapt_query_views:
            raise ValueError(
                "extra views replace held-out references, which query-like copies are made of: give extra views or "
                "adapt_query_views, not both (with_adapt_query_views(0))"
            )
        if extra_rotations is None:
            raise ValueError("`extra_images` need their `extra_rotations` (N, 3, 3)")
        image_shape = np.shape(images)
        images = self._prepare(images, "extra_images")
        extra_rotations = rotations.check_rotations(extra_rotations, "extra_rotations")
        validation.check_same_count(images, extra_rotations, "extra_images", "extra_rotations")
        if masks is not None:
            if np.shape(masks) != image_shape[:3]:
                raise ValueError(
                    f"`extra_masks` must be (N, H, W) = {image_shape[:3]}, as the extra images, got {np.shape(masks)}"
                )
            masks = self._resized_masks(masks)[..., 0] > 0.5
        return images, extra_rotations, masks

    def encode_extra_views(self, extra_images, extra_rotations, extra_masks=None) -> adapt.ExtraViews:
        """Extra views (``onboard``'s ``extra_images``, ``extra_rotations``, ``extra_masks``) encoded once,
        for :meth:`onboard_latents`'s ``extra``: to onboard one object from several reference sets without
        encoding its extra views for each. A model that adapts its segmenter to the references encodes them
        behind it, so it takes them through :meth:`onboard` only."""
        if self.segmenter_adapt_steps:
            raise ValueError(
                "this model encodes extra views behind the segmenter adapted to the references: give them to "
                "onboard(..., extra_images=...)"
            )
        checked = self._checked_extra(extra_images, extra_rotations, extra_masks)
        encode, *encode_queries = self._batched_encodes(None)
        return self._extra_views(*checked, encode, encode_queries)

    def _batched_encodes(self, segmenter_variables: dict | None) -> list:
        """Batched encode functions: the references', then the queries' at the segmenter's own power and at
        each of :attr:`query_mask_choices`; behind ``segmenter_variables`` where given (an adapted segmenter)."""
        used = (self._image_encoder, self._query_encoder, *self._choice_encoders)
        if segmenter_variables is not None:
            used = tuple(self._with_segmenter_variables(encoder, segmenter_variables) for encoder in used)
        return [encoders.make_batched_encode(encoder, BATCH_SIZE) for encoder in used]

    def _resized_masks(self, masks) -> np.ndarray:
        """Masks (N, H, W) as float images (N, S, S, 3) at the crop size, resized as the images are."""
        return encoders.resize_square(np.repeat(np.asarray(masks, np.float32)[..., None], 3, -1), self.crop_size)

    def _check_adapts_on_extra(self) -> None:
        if not self.adapt_steps:
            raise ValueError("extra views are for adaptation, and this model adapts 0 steps (with_adapt_steps(N))")

    def _extra_views(self, images, extra_rotations, masks, encode, encode_queries) -> adapt.ExtraViews:
        """Prepared extra views as adapt.ExtraViews: encoded as references are, and with masks also once
        each as a query-like copy, copy i through ``encode_queries[i % len(encode_queries)]`` (the queries'
        encodings: the segmenter's own power, then each of :attr:`query_mask_choices`)."""
        latents, labels = encode(images), np.asarray(extra_rotations, np.float32)
        if masks is not None:
            copies = (
                adapt.query_views(_as_uint8(images), masks, 1, self.adapt_config.seed)[0].astype(np.float32) / 255.0
            )
            copy_latents = np.empty_like(latents)
            for first, encode_copies in enumerate(encode_queries[: len(copies)]):
                copy_latents[first :: len(encode_queries)] = encode_copies(copies[first :: len(encode_queries)])
            latents = np.concatenate([latents, copy_latents])
            labels = np.concatenate([labels, labels])
        return adapt.ExtraViews(latents, labels)

    def _adapted_segmenter(self, images, masks) -> dict | None:
        """The segmenter's variables fine-tuned on prepared images (N, S, S, 3) and masks (N, S, S) bool at
        the crop size (on the views as given, not their rolled copies), or None without segmenter adaptation."""
        if not self.segmenter_adapt_steps:
            return None
        config = self.segmenter_adapt_config
        return adapt.adapt_segmenter(self.segmenter, _as_uint8(images), masks, config)[0].variables

    def _check_onboarded(self, onboarded, return_scores: bool) -> None:
        if not isinstance(onboarded, Onboarded):
            raise ValueError(
                "Predictor.predict: no references; call `onboard(images, rotations)` first and pass "
                f"its result, got {type(onboarded).__name__}"
            )
        self._check_segmenter_fits(onboarded)
        scored = return_scores or estimates.uses_scores(self.estimate_for(onboarded))
        if scored and not self.net.retrieval_dim and onboarded.latents is None:
            why = "scores" if return_scores else f"the scores of estimate {self.estimate_for(onboarded)!r}"
            raise ValueError(
                f"Predictor.predict: {why} rank the references by their latents, and these "
                "references were saved without them; onboard them again"
            )

    def _pads_queries(self) -> bool:
        # Under query isolation a query ignores the others, so padding a chunk changes nothing.
        return self.net.attention == "query_isolation"

    def predict_latents(
        self, onboarded: Onboarded, latents, return_attention: bool = False, return_scores: bool = False
    ):
        """Rotations (Q, 3, 3) float32 numpy of query latents (Q, h, w, C) [, attention (Q, K)] [, scores (Q, K)]."""
        self._check_onboarded(onboarded, return_scores)
        flags = (return_attention, return_scores, self.estimate_for(onboarded))
        variables = self.adapted_variables(onboarded)
        return map_in_chunks(
            lambda chunk: _estimated(self.net, variables, onboarded, chunk, *flags),
            latents,
            BATCH_SIZE,
            pad=self._pads_queries(),
        )

    def predict(self, onboarded: Onboarded, images, return_attention: bool = False, return_scores: bool = False):
        """Rotations (Q, 3, 3) float32 numpy of query images (Q, H, W, 3); with ``return_attention``
        also the last layer's attention over the references (Q, K), rows summing to 1; with
        ``return_scores`` also the references' scores (Q, K): a retrieval head's, or for a net without
        one the latent scores (``baselines.latent_scores``, higher is nearer). With
        :attr:`query_mask_choices`, each output is that of the query's kept encoding.
        Encoding and prediction run as one jitted call per chunk of ``BATCH_SIZE`` images."""
        self._check_onboarded(onboarded, return_scores)
        images = self._prepare(images, "images")
        query_encoder = self._query_encoder_for(onboarded)
        if not self.query_mask_choices:
            return self._predict_through(query_encoder, onboarded, images, return_attention, return_scores)
        query_encoders = [query_encoder] + [self._adapted_encoder(e, onboarded) for e in self._choice_encoders]
        outputs = [self._predict_through(e, onboarded, images, True, return_scores) for e in query_encoders]
        spreads = np.stack([confidence.attention_spread_deg(out[0], out[1], onboarded.rotations) for out in outputs])
        kept = np.argmin(spreads, axis=0)  # the first (the segmenter's own power) on a tie
        chosen = tuple(np.stack(parts)[kept, np.arange(len(kept))] for parts in zip(*outputs, strict=True))
        if not return_attention:
            chosen = chosen[:1] + chosen[2:]
        return chosen if len(chosen) > 1 else chosen[0]

    def _predict_through(self, query_encoder, onboarded: Onboarded, images, return_attention, return_scores):
        """:meth:`predict` of prepared images through one query encoder."""
        predict = functools.partial(
            _predict_images,
            self.net,
            query_encoder.apply,
            query_encoder.params,
            self.adapted_variables(onboarded),
            onboarded._replace(estimate=None),  # jit takes no str leaves: it is the static flag below
        )
        return map_in_chunks(
            lambda chunk: predict(chunk, return_attention, return_scores, self.estimate_for(onboarded)),
            images,
            BATCH_SIZE,
            pad=self._pads_queries(),
        )

    @staticmethod
    def retrieve(onboarded: Onboarded, scores) -> np.ndarray:
        """The rotation (Q, 3, 3) of each query's top-scored reference, from retrieval scores (Q, K)."""
        scores = np.asarray(scores)
        if scores.ndim != 2 or scores.shape[1] != onboarded.num_references:
            raise ValueError(f"`scores` must be (Q, {onboarded.num_references}), got {scores.shape}")
        return np.asarray(onboarded.rotations, np.float32)[np.argmax(scores, axis=-1)]

    def onboard_frames(self, frames, boxes_xywh, K, frame_rotations, margin: float = 0.1) -> Onboarded:
        """:meth:`onboard` from full frames (K, H, W, 3), object boxes (K, 4) ``[x, y, w, h]``,
        intrinsics (3, 3) or (K, 3, 3) and the frames' object-to-camera rotations (K, 3, 3)."""
        frame_rotations = rotations.check_rotations(frame_rotations, "frame_rotations")
        crops, R_ray = crop_camera.cut_views(frames, boxes_xywh, K, self.crop_size, margin)
        return self.onboard(crops, np.swapaxes(R_ray, 1, 2) @ frame_rotations)

    def predict_frames(self, onboarded: Onboarded, frames, boxes_xywh, K, margin: float = 0.1) -> np.ndarray:
        """Rotations (Q, 3, 3) float32 in the full frames' cameras of the objects in ``boxes_xywh``."""
        crops, R_ray = crop_camera.cut_views(frames, boxes_xywh, K, self.crop_size, margin)
        return (R_ray @ self.predict(onboarded, crops)).astype(np.float32)

    # ------------------------------------------------------------------ on disk

    def save(self, directory, onboarded: Onboarded | None = None) -> Path:
        """Writes the predictor (and ``onboarded``'s references) to ``directory``; see the module docstring."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        write_safetensors_atomic(directory / VARIABLES, traverse_util.flatten_dict(self.variables, sep="/"))
        if onboarded is not None:
            refs = onboarded.references
            arrays = {
                "tokens": refs.tokens,
                "keys": refs.keys,
                "values": refs.values,
                "retrieval": refs.retrieval,
                "rotations": onboarded.rotations,
                "latents": onboarded.latents,
            }
            if onboarded.params is not None:
                arrays.update(traverse_util.flatten_dict({ADAPTED: onboarded.params}, sep="/"))
            if onboarded.segmenter is not None:
                arrays.update(traverse_util.flatten_dict({ADAPTED_SEGMENTER: onboarded.segmenter}, sep="/"))
            write_safetensors_atomic(directory / REFERENCES, {k: v for k, v in arrays.items() if v is not None})
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "net": model.net_fields(self.net),
            "crop_size": self.crop_size,
            "encoder": {
                "name": self.encoder.name,
                "fingerprint": self.encoder.fingerprint,
                "random_init": self.encoder.fingerprint.startswith(f"{self.encoder.name}-random-"),
            },
            "config": None if self.config is None else json.loads(self.config.to_json()),
            "step": self.step,
            "num_references": None if onboarded is None else onboarded.num_references,
            "estimate": self.estimate,
            **({"onboarded_estimate": onboarded.estimate} if onboarded is not None and onboarded.estimate else {}),
            "segmenter": self.segmenter is not None,
            "inplane_aug": self.inplane_aug,
            "flag_threshold": self.flag_threshold,
            "adapt_steps": self.adapt_steps,
            "adapt_learning_rate": self.adapt_learning_rate,
            "segmenter_adapt_steps": self.segmenter_adapt_steps,
            "adapt_query_views": self.adapt_query_views,
            "query_mask_choices": list(self.query_mask_choices),
        }
        if self.segmenter is not None:
            seg_lib.save(directory, self.segmenter)
        write_bytes_atomic(directory / METADATA, json.dumps(meta, indent=2).encode())
        return directory

    @classmethod
    def load(cls, path, encoder=None) -> Predictor:
        """Same as the module's :func:`load`."""
        return load(path, encoder)


# The shipped models: ``general`` (the default since session 35: trained for backgrounds, detector boxes
# and any viewpoint; configs/general_machined_more.py's net behind configs/segmenter_machined.py's segmenter
# at 8 symmetries), from ``general_v7`` (the default in sessions 30-34: configs/general_machined.py's net
# behind the same segmenter), from ``general_v5`` (the default in sessions 10-29: configs/general_resegmented.py's net,
# behind configs/segmenter_grey.py's segmenter at 8 symmetries since session 23), from
# ``general_v4`` (configs/general_segmented.py, behind configs/segmenter.py's segmenter), from
# ``general_v3``, which is configs/general_clutter.py with that segmenter attached, from
# ``general_v2`` (configs/general_stem.py), from ``general_v1`` (configs/general.py)) and ``cpu``
# (black backgrounds only, configs/cpu.py; the start of general_v1's training).
PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
DEFAULT_MODEL = PRETRAINED_DIR / "general"


def _read_metadata(directory: Path) -> dict:
    meta_path = directory / METADATA
    if not meta_path.is_file():
        raise ValueError(f"Predictor.load: `directory` {str(directory)!r} has no {METADATA}")
    meta = json.loads(meta_path.read_text())
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"Predictor.load: {meta_path} is not {FORMAT} version {FORMAT_VERSION}")
    return meta


def _encoder_for(config, name: str, random_init: bool):
    """The encoder a model was trained with: the config's (its path where it still exists, else found as
    ``encoders.resolve_weights`` does), or by name."""
    if config is not None:
        return encoders.from_config(config.encoder, stale_path_ok=True)
    return encoders.random_encoder(name, 0) if random_init else encoders.load_encoder(name)


def _check_fingerprint(encoder, expected: str, source) -> None:
    if encoder.fingerprint != expected:
        raise ValueError(
            f"Predictor.load: encoder mismatch: `encoder` has fingerprint {encoder.fingerprint!r}, but {source} was trained "
            f"(and its references encoded) with {expected!r}"
        )


def configured_segmenter(config) -> seg_lib.Segmenter | None:
    """The segmenter a training config puts in front of its encoder (``config.segmenter.path``), or None."""
    path = config.get("segmenter", {}).get("path") if config is not None else None
    if not path:
        return None
    if not seg_lib.exists(Path(path).expanduser()):
        raise ValueError(
            f"`config.segmenter.path` {path!r} has no {seg_lib.METADATA} (train_segmenter's WORKDIR/segmenter)"
        )
    return seg_lib.load(Path(path).expanduser())


def load(path=None, encoder=None) -> Predictor:
    """The predictor of a folder written by :meth:`Predictor.save` (a shipped model), a training
    workdir (its latest checkpoint) or a checkpoint folder; None: the shipped default model
    (:data:`DEFAULT_MODEL`). ``encoder``: the encoder to use (it must have the trained fingerprint);
    default: the one the model was trained with."""
    return load_onboarded(path, encoder)[0]


def load_onboarded(path=None, encoder=None) -> tuple[Predictor, Onboarded | None]:
    """:func:`load`, and the onboarded object saved with it (None if the folder holds none)."""
    path = Path(DEFAULT_MODEL if path is None else path)
    if not path.exists():
        raise ValueError(f"Predictor.load: `path` {str(path)!r} does not exist (no {METADATA}, no checkpoints)")
    if not (path / METADATA).is_file():
        meta, variables = checkpoint.read(path)
        config = meta["config"]
        encoder = encoder or _encoder_for(config, meta["encoder_name"], bool(config.encoder.random_init))
        _check_fingerprint(encoder, meta["encoder_fingerprint"], path)
        seg = configured_segmenter(config)
        if seg is not None:
            _check_fingerprint(
                seg_lib.in_front_of(encoder, seg), meta["image_encoder_fingerprint"], f"{path} with its segmenter"
            )
        net = model.net_from_config(config.model)
        return Predictor(net, variables, encoder, int(config.data.crop_size), config, meta["step"], segmenter=seg), None
    meta = _read_metadata(path)
    config = None if meta["config"] is None else checkpoint.config_from_json(meta["config"])
    encoder = encoder or _encoder_for(config, meta["encoder"]["name"], meta["encoder"]["random_init"])
    _check_fingerprint(encoder, meta["encoder"]["fingerprint"], path)
    as_jax = lambda arrays: {k: jnp.asarray(v) for k, v in arrays.items()}  # noqa: E731
    variables = traverse_util.unflatten_dict(as_jax(load_file(str(path / VARIABLES))), sep="/")
    net = model.EffGRot(**meta["net"])
    estimate = meta.get("estimate", "regression")  # written since the retrieval head; before it, regression
    seg = seg_lib.load(path) if meta.get("segmenter") else None  # written since the segmenter; before it, none
    policy = meta.get("inplane_aug", "never")  # written since session 11; before it, never
    flag = meta.get("flag_threshold", confidence.FLAG_THRESHOLD)  # written since session 13; before it, the constant
    steps = meta.get("adapt_steps", 0)  # written since session 15; before it, no adaptation
    rate = meta.get("adapt_learning_rate", adapt.AdaptConfig().learning_rate)  # written since session 17
    seg_steps = meta.get("segmenter_adapt_steps", 0)  # written since session 37
    query_views = meta.get("adapt_query_views", 0)  # written since session 39
    mask_choices = tuple(meta.get("query_mask_choices", ()))  # written since session 52
    predictor = Predictor(
        net,
        variables,
        encoder,
        meta["crop_size"],
        config,
        meta["step"],
        estimate,
        seg,
        policy,
        flag,
        steps,
        rate,
        seg_steps,
        query_views,
        mask_choices,
    )
    if meta["num_references"] is None:
        return predictor, None
    arrays = as_jax(load_file(str(path / REFERENCES)))
    references = model.References(
        tokens=arrays["tokens"], keys=arrays.get("keys"), values=arrays.get("values"), retrieval=arrays.get("retrieval")
    )
    latents = arrays.get("latents")  # written since session 11
    params, segmenter = (_prefixed(arrays, prefix) for prefix in (ADAPTED, ADAPTED_SEGMENTER))
    object_estimate = meta.get("onboarded_estimate")  # written since session 43 where onboarding chose one
    return predictor, Onboarded(
        references, np.asarray(arrays["rotations"]), latents, params, segmenter, object_estimate
    )


def _prefixed(arrays: dict, prefix: str) -> dict | None:
    """The pytree saved under ``prefix/`` in a flattened dict, or None where there is none."""
    found = {k: v for k, v in arrays.items() if k.startswith(prefix + "/")}
    return traverse_util.unflatten_dict(found, sep="/")[prefix] if found else None


def average(first: Predictor, second: Predictor, weight: float) -> Predictor:
    """``(1 - weight) * first + weight * second``, parameter by parameter (a weight-space average of
    two fine-tunes of one model); both must share net, encoder and latent statistics. Keeps
    ``second``'s config, step, estimate, segmenter, in-plane policy and flag threshold."""
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"`weight` must be in [0, 1], got {weight}")
    if first.net != second.net or first.crop_size != second.crop_size:
        raise ValueError(
            f"cannot average nets {first.net} and {second.net} (crop sizes {first.crop_size}, {second.crop_size})"
        )
    if first.encoder_fingerprint != second.encoder_fingerprint:
        raise ValueError(
            f"cannot average models of encoders {first.encoder_fingerprint} and {second.encoder_fingerprint}"
        )
    stats = [first.variables["latent_stats"], second.variables["latent_stats"]]
    if not all(np.array_equal(np.asarray(stats[0][k]), np.asarray(stats[1][k])) for k in stats[0]):
        raise ValueError("cannot average models trained with different latent statistics")
    params = jax.tree.map(
        lambda a, b: (1.0 - weight) * np.asarray(a) + weight * np.asarray(b),
        first.variables["params"],
        second.variables["params"],
    )
    variables = {**first.variables, "params": params}
    return second._replace(variables=variables)


def add_query_mask_choices_argument(parser, default: str) -> None:
    """``--query-mask-choices POWER ...`` (None where not given; no value: none), for :meth:`Predictor.with_query_mask_choices`;
    ``default`` says what not giving it means."""
    parser.add_argument(
        "--query-mask-choices",
        type=float,
        nargs="*",
        default=None,
        metavar="POWER",
        help="predict also encodes each query at these foreground powers and keeps the prediction with the smallest "
        f"attention spread (Predictor.query_mask_choices; no value: none; {default})",
    )


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m effgrot_jax.predictor", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    export = sub.add_parser("export", help="write a training run's latest checkpoint as a shippable predictor folder")
    export.add_argument("run", help="training workdir or checkpoint folder")
    export.add_argument("out", help="output folder")
    export.add_argument(
        "--estimate", default="regression", choices=estimates.ESTIMATES, help="how predict combines its outputs"
    )
    export.add_argument(
        "--inplane-aug", default="never", choices=inplane.POLICIES, help="when onboard adds in-plane rolled references"
    )
    averaging = sub.add_parser("average", help="write the weight-space average (1 - w) * FIRST + w * SECOND")
    averaging.add_argument("first", help="predictor folder, workdir or checkpoint")
    averaging.add_argument("second", help="predictor folder, workdir or checkpoint (same net and encoder)")
    averaging.add_argument("out", help="output folder")
    averaging.add_argument("--weight", type=float, default=0.5, help="weight of SECOND (default 0.5)")
    attach = sub.add_parser("attach-segmenter", help="write MODEL with the segmenter of SEGMENTER (train_segmenter.py)")
    attach.add_argument("model", help="predictor folder, workdir or checkpoint")
    attach.add_argument("segmenter", help="folder with segmenter.json (a segmenter run's WORKDIR/segmenter), or 'none'")
    attach.add_argument("out", help="output folder")
    attach.add_argument(
        "--no-recentre", action="store_true", help="remove backgrounds but leave the crops where they are"
    )
    attach.add_argument(
        "--symmetries",
        type=int,
        default=1,
        choices=seg_lib.SYMMETRIES,
        help="average the foreground over this many flips and turns of each crop (that many times the segmenter's cost)",
    )
    attach.add_argument(
        "--query-symmetries",
        type=int,
        choices=seg_lib.SYMMETRIES,
        help="queries at this many symmetries instead (default: as --symmetries; references are encoded once)",
    )
    attach.add_argument(
        "--query-mask-power",
        type=float,
        help="multiply query crops by foreground ** this (default 1: the probability; 3 fades background faster)",
    )
    configure = sub.add_parser(
        "configure",
        help="write MODEL with another estimate, in-plane policy, flag threshold and/or adaptation "
        "(an onboarded object's folder keeps its references as they were onboarded)",
    )
    configure.add_argument("model", help="predictor folder, workdir or checkpoint")
    configure.add_argument("out", help="output folder (may be MODEL)")
    configure.add_argument("--estimate", choices=estimates.ESTIMATES, help="default: MODEL's")
    configure.add_argument("--inplane-aug", choices=inplane.POLICIES, help="default: MODEL's")
    configure.add_argument("--flag-threshold", type=float, help="predict's trust flag (experiments/trust_scores.py)")
    configure.add_argument(
        "--adapt-steps", type=int, help="onboard fine-tunes the net this many steps on the references (0: never)"
    )
    configure.add_argument("--adapt-learning-rate", type=float, help="the rate of those steps (default: MODEL's)")
    configure.add_argument(
        "--segmenter-adapt-steps",
        type=int,
        help="onboard with masks fine-tunes the segmenter this many steps on the references (0: never)",
    )
    configure.add_argument(
        "--adapt-query-views",
        type=int,
        help="onboard with masks adapts the net on this many query-like copies of each reference (0: none)",
    )
    add_query_mask_choices_argument(configure, "default: MODEL's")
    args = parser.parse_args(argv)
    if args.command == "export":
        predictor = load(args.run).with_estimate(args.estimate).with_inplane_aug(args.inplane_aug)
        print(f"exported step {predictor.step} of {args.run} -> {predictor.save(args.out)}")
    elif args.command == "attach-segmenter":
        if args.query_mask_power is not None:
            seg_lib.check_mask_power(args.query_mask_power, "--query-mask-power")
        settings = {
            "recentre": not args.no_recentre,
            "symmetries": args.symmetries,
            "query_symmetries": None if args.query_symmetries in (None, args.symmetries) else args.query_symmetries,
            "query_mask_power": None if args.query_mask_power in (None, 1.0) else args.query_mask_power,
        }
        seg = None if args.segmenter == "none" else seg_lib.load(args.segmenter)._replace(**settings)
        print(
            f"wrote {args.model} with segmenter {args.segmenter} -> {load(args.model).with_segmenter(seg).save(args.out)}"
        )
    elif args.command == "configure":
        configured, onboarded = load_onboarded(args.model)  # an onboarded object's folder keeps its object
        configured = configured.with_estimate(args.estimate or configured.estimate)
        configured = configured.with_inplane_aug(configured.inplane_policy(args.inplane_aug))
        flag = configured.flag_threshold if args.flag_threshold is None else args.flag_threshold
        configured = configured.with_flag_threshold(flag)
        configured = configured.with_adapt_steps(
            configured.adapt_steps if args.adapt_steps is None else args.adapt_steps, args.adapt_learning_rate
        )
        if args.segmenter_adapt_steps is not None:
            configured = configured.with_segmenter_adapt_steps(args.segmenter_adapt_steps)
        if args.adapt_query_views is not None:
            configured = configured.with_adapt_query_views(args.adapt_query_views)
        if args.query_mask_choices is not None:
            configured = configured.with_query_mask_choices(args.query_mask_choices)
        print(
            f"wrote {args.model} with estimate {configured.estimate}, in-plane policy {configured.inplane_aug},"
            f" flag threshold {configured.flag_threshold:g}, {configured.adapt_steps} adaptation steps"
            f" at rate {configured.adapt_learning_rate:g}"
            + (f" on {configured.adapt_query_views} query-like copies" if configured.adapt_query_views else "")
            + f", {configured.segmenter_adapt_steps} segmenter adaptation steps"
            + f" and query mask choices {list(configured.query_mask_choices)}"
            f" -> {configured.save(args.out, onboarded)}"
        )
    else:
        averaged = average(load(args.first), load(args.second), args.weight)
        print(f"wrote {args.weight} x {args.second} + {1 - args.weight} x {args.first} -> {averaged.save(args.out)}")


if __name__ == "__main__":
    main()
