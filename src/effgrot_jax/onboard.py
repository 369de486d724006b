"""Onboard your own object: references from a mesh or from posed photos, written as one folder.

    python -m effgrot_jax.onboard --mesh mug.obj --out mug [--refs 64] [--up-axis z] [--elevation -10 80]
    python -m effgrot_jax.onboard --photos scene_or_model_or_table --out mug [--format bop|colmap|table]
        [--obj-id N] [--images DIR] [--masks DIR] [--table-convention opencv] [--refs 64]
    ... [--inplane-aug never|always|auto]   # default: the model's policy (--model's predictor.json)
    ... [--model DIR] [--adapt-steps 200]   # the trained model (default: the shipped one, pretrained/general) and
                                            # its fine-tune on these references (adapt.py; default: the model's)
    ... [--segmenter-adapt-steps 100]       # mesh: also fine-tune the segmenter on the renders (references and
                                            # --adapt-renders) and masks over training photos (adapt.adapt_segmenter;
                                            # default 100 where the net adapts and the model has a segmenter)
    ... [--adapt-query-views 4]             # mesh: adapt the net on 4 query-like copies of each reference, cut out
                                            # by its mask onto training photos (adapt.query_views; default: the model's)
    ... [--adapt-renders 256]               # mesh: adapt the net on 256 more renders besides the references
                                            # (each split of a step predicts 16 of them from all the references;
                                            # default 256 where the net adapts, 0: none)
    ... [--symmetries info.json | --find-symmetries]   # a symmetric object: its symmetries, given or found (mesh)

A mesh is rendered with data_gen's renderer (centred and scaled to the unit sphere, seen from
``--refs`` viewpoints chosen by farthest-point sampling among 50 candidates per reference, drawn
uniformly over the sphere's area between the ``--elevation`` limits about ``--up-axis``). Photos
come in any format ``effgrot_jax.datasets.posed`` reads; their crops are cut around the box, the
mask or the whole image (see there). With more photos than ``--refs``, FPS picks the references.

The folder (``--out``) is the model's bundle (``effgrot_jax.predictor``: variables, the
references' cached keys/values and rotations, the encoder fingerprint) plus ``object.json``
(format, how the object was onboarded, the convention of the stored rotations: always
``opencv``, the estimate its predictions use) and ``reference_crops/NNNN.png`` (what the references look like, for ``--show``). Where
the in-plane policy (``effgrot_jax.inplane``) rolls the references, the rolled copies are
references and crops too. Mesh references are rendered upright, so ``auto`` leaves them as they
are; ``--inplane-aug always`` is for queries that will be seen with camera roll. With
``--adapt-steps N`` the net is fine-tuned N steps on the references (``effgrot_jax.adapt``) and the
folder keeps the adapted parameters with the references; with ``--segmenter-adapt-steps N`` (a mesh's
references, whose masks the renderer gives; by default :data:`DEFAULT_SEGMENTER_ADAPT_STEPS` where the net
adapts, the model has a segmenter and does not set its own steps) the segmenter is fine-tuned N steps on them
and on the ``--adapt-renders`` renders first and the folder keeps it too, and where it adapts, predictions also
encode each query at the foreground powers ``--query-mask-choices`` (by default :data:`DEFAULT_QUERY_MASK_CHOICES`
where the model sets none; ``Predictor.query_mask_choices``); with ``--adapt-query-views V`` (a mesh's
references too) the net's adaptation predicts each held-out reference half the time from itself and half
the time from one of V copies of it put on training photos as a detector would crop it; with
``--adapt-renders N`` (a mesh; by default :data:`DEFAULT_ADAPT_RENDERS` where the net adapts without
query-like copies) it renders N more views at random viewpoints in the same range, and each split of an
adaptation step predicts 16 of them (drawn from the renders as rendered and as copies on training photos)
from every reference instead of holding references out; where the references are dense enough for the model's
estimate to differ from the regression (64 on the tabletop band), every 8th of those viewpoints is held out of
adaptation and the object answers by the regression where that is right on more of them
(``Predictor.onboard_latents``). A symmetric object (a brick, a can) looks the same in poses ``R`` and ``R @ S``: ``--symmetries FILE`` (one entry of BOP's models_info.json,
``symmetries_discrete`` / ``symmetries_continuous`` in the object's frame) or, for a mesh,
``--find-symmetries`` (``data_gen.symmetries``: the turns whose renders look the same) labels the
references by their equivalents nearest the identity (``Predictor.onboard``), and predictions are
then one of the equivalent rotations; object.json keeps the symmetries.
Read it back with :func:`load_object`; ``effgrot_jax.predict`` takes it as ``--object``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from effgrot_jax import conventions, inplane, predictor, rotations, symmetry, validation
from effgrot_jax.datasets import posed
from effgrot_jax.files import write_bytes_atomic, write_text_atomic

OBJECT_FORMAT, OBJECT_FORMAT_VERSION = "effgrot-object", 1
OBJECT_JSON, CROPS = "object.json", "reference_crops"
CANDIDATES_PER_REFERENCE = 50
DEFAULT_MODEL = predictor.DEFAULT_MODEL
DEFAULT_ADAPT_RENDERS = 256  # RESULTS.md "Session 42": +28 Acc@15 at K = 16 on the real meshes, about 36 s more
# RESULTS.md "Session 46": ahead or level on every mesh-user row of the real meshes at every K (+1.3 to +3.7
# Acc@15 at K = 64 on photo queries), about 75 s more onboarding at K = 64
DEFAULT_SEGMENTER_ADAPT_STEPS = 100
# RESULTS.md "Session 52": each photo query also through foreground ** 3, the least spread prediction kept
DEFAULT_QUERY_MASK_CHOICES = (3.0,)


class OnboardedObject(NamedTuple):
    predictor: predictor.Predictor
    onboarded: predictor.Onboarded
    crops: np.ndarray  # (K, S, S, 3) uint8 reference crops
    info: dict  # object.json


def _mesh_settings(mesh, crop_size: int, views: int, up_axis: str, elevation):
    from data_gen.job import Settings

    settings = Settings(
        size=crop_size, views=views, elevation=tuple(elevation), up_axis=up_axis, meshes=str(Path(mesh).parent)
    )
    settings.validate()
    return settings


def _render_mesh(mesh, R, t, crop_size: int, rng, settings) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Crops (N, S, S, 3) uint8 on black, rotations (N, 3, 3) float32 and masks (N, S, S) bool of views (R, t)."""
    from data_gen import api, meshes, render

    geometry, _, _ = meshes.load_mesh(mesh)
    render.choose_gl_platform()
    crops = api.render_crops(geometry, R, t, crop_size, rng, settings)
    return np.ascontiguousarray(crops[..., :3]), R.astype(np.float32), crops[..., 3] > 127


def mesh_references(
    mesh, crop_size: int, refs: int = 64, up_axis: str = "z", elevation=(-10.0, 80.0), seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rendered reference crops (refs, S, S, 3) uint8 on black, their rotations (refs, 3, 3)
    float32 (object-to-OpenCV-camera, in the mesh file's axes) and masks (refs, S, S) bool of a mesh file."""
    from data_gen import cameras

    if refs < 2:
        raise ValueError(f"`--refs` must be at least 2, got {refs}")
    settings = _mesh_settings(mesh, crop_size, refs, up_axis, elevation)
    rng = np.random.default_rng(seed)
    R, t = cameras.sample_views(
        rng, refs * CANDIDATES_PER_REFERENCE, settings.elevation, 0.0, settings.distance, 0.0, up_axis
    )
    chosen = rotations.farthest_point_sampling(R, refs)
    return _render_mesh(mesh, R[chosen], t[chosen], crop_size, rng, settings)


def mesh_extra_views(
    mesh, crop_size: int, count: int, up_axis: str = "z", elevation=(-10.0, 80.0), seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`mesh_references`' outputs for ``count`` more renders at random viewpoints over the same
    elevations (a generator seeded by (``seed``, 1), apart from the references'), to adapt on
    (``Predictor.onboard``'s ``extra_images``)."""
    from data_gen import cameras

    if count < 1:
        raise ValueError(f"`--adapt-renders` must be at least 1, got {count}")
    settings = _mesh_settings(mesh, crop_size, count, up_axis, elevation)
    rng = np.random.default_rng([seed, 1])
    R, t = cameras.sample_views(rng, count, settings.elevation, 0.0, settings.distance, 0.0, up_axis)
    return _render_mesh(mesh, R, t, crop_size, rng, settings)


def photo_references(path, crop_size: int, refs: int | None = None, margin: float = 0.1, **read_options):
    """Reference crops (K, S, S, 3) uint8 and rotations (K, 3, 3) float32 of posed photos
    (``posed.read_posed_photos(path, **read_options)``); with more photos than ``refs``, FPS picks."""
    photos = posed.read_posed_photos(path, **read_options)
    if refs is not None and len(photos) > refs:
        photos = [photos[i] for i in rotations.farthest_point_sampling(np.stack([p.rotation for p in photos]), refs)]
    if len(photos) < 2:
        raise ValueError(f"posed photos {path}: {len(photos)} photo(s); at least 2 references are needed")
    views = posed.load_posed_views(photos, crop_size, margin)
    return views.images, views.rotations


def mesh_symmetries(mesh, crop_size: int, up_axis: str = "z", seed: int = 0) -> dict | None:
    """The mesh's symmetries as a models_info.json entry, found by rendering (``data_gen.symmetries``);
    None where it has none."""
    from data_gen import meshes, render
    from data_gen import symmetries as found
    from data_gen.job import Settings

    render.choose_gl_platform()
    geometry, _, _ = meshes.load_mesh(mesh)
    settings = Settings(size=crop_size, up_axis=up_axis, meshes=".")
    entry = found.find_symmetries(settings, geometry, found.DEFAULT_VIEWS, found.DEFAULT_TOLERANCE_DEG, seed)
    return {k: entry[k] for k in symmetry.KEYS} if symmetry.is_symmetric(entry) else None


def read_symmetries(path) -> dict:
    """A models_info.json entry (``symmetries_discrete`` / ``symmetries_continuous``) from a JSON file, checked."""
    if not Path(path).is_file():
        raise ValueError(f"`--symmetries` {path} does not exist")
    try:
        entry = json.loads(Path(path).read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"`--symmetries` {path} is not valid JSON: {error}") from None
    if not isinstance(entry, dict) or not symmetry.is_symmetric(entry):
        raise ValueError(f"`--symmetries` {path} lists neither symmetries_discrete nor symmetries_continuous")
    symmetry.symmetry_rotations(entry, name=str(path))  # raises on a malformed one
    return {k: entry[k] for k in symmetry.KEYS if k in entry}


def write_object(
    out,
    model: predictor.Predictor,
    crops: np.ndarray,
    ref_rotations: np.ndarray,
    source: dict,
    symmetries=None,
    masks: np.ndarray | None = None,
    extra: tuple | None = None,
) -> Path:
    """Onboards ``crops`` (K, S, S, 3) uint8 with ``ref_rotations`` (K, 3, 3) and writes the folder;
    where the model's in-plane policy rolls them, the rolled copies are references and crops too.
    ``symmetries``: a models_info.json entry of the object's symmetries, or None; ``masks`` (K, S, S)
    bool: the object's pixels, which a model with ``segmenter_adapt_steps`` adapts its segmenter on and one
    with ``adapt_query_views`` makes query-like copies with; ``extra``: None or (images, rotations, masks)
    of more views to adapt on, as :func:`mesh_extra_views` gives them (Predictor.onboard)."""
    out = Path(out)
    group = None if symmetries is None else symmetry.group_or_none(symmetries)
    extra_views = {} if extra is None else dict(zip(("extra_images", "extra_rotations", "extra_masks"), extra))
    onboarded = model.onboard(crops, ref_rotations, symmetries=group, masks=masks, **extra_views)
    crops = model.reference_views(crops, ref_rotations)[0]  # one crop per reference, rolled copies included
    model.save(out, onboarded)
    (out / CROPS).mkdir(exist_ok=True)
    for i, crop in enumerate(crops):
        write_bytes_atomic(out / CROPS / f"{i:04d}.png", cv2.imencode(".png", crop[..., ::-1])[1].tobytes())
    info = {
        "format": OBJECT_FORMAT,
        "format_version": OBJECT_FORMAT_VERSION,
        "convention": conventions.DEFAULT,
        "num_references": len(crops),
        "crop_size": model.crop_size,
        "source": source,
        "estimate": model.estimate_for(onboarded),  # chosen on the extra views where there are any
        **({"symmetries": symmetries} if symmetries is not None else {}),
    }
    write_text_atomic(out / OBJECT_JSON, json.dumps(info, indent=2))
    return out


def load_object(directory) -> OnboardedObject:
    """The predictor, onboarded references, reference crops and object.json of a folder from :func:`write_object`."""
    directory = Path(directory)
    info_path = directory / OBJECT_JSON
    if not info_path.is_file():
        raise ValueError(
            f"`--object` {directory} is not an onboarded object (no {OBJECT_JSON}); "
            "make one with python -m effgrot_jax.onboard"
        )
    info = json.loads(info_path.read_text())
    if info.get("format") != OBJECT_FORMAT or info.get("format_version") != OBJECT_FORMAT_VERSION:
        raise ValueError(f"{info_path} is not {OBJECT_FORMAT} version {OBJECT_FORMAT_VERSION}")
    model, onboarded = predictor.load_onboarded(directory)
    if onboarded is None:
        raise ValueError(f"`--object` {directory} holds a model but no references")
    crops = np.stack(
        [cv2.imread(str(directory / CROPS / f"{i:04d}.png"))[..., ::-1] for i in range(onboarded.num_references)]
    )
    return OnboardedObject(model, onboarded, crops, info)


def add_photo_arguments(group) -> None:
    """The options of ``--photos`` (shared with ``effgrot_jax.predict``); see :func:`photo_read_options`."""
    group.add_argument("--format", choices=posed.FORMATS, default=None, help="format of --photos (default: detected)")
    group.add_argument("--obj-id", type=int, default=None, help="BOP: the object id (default: the scene's only one)")
    group.add_argument("--images", default=None, help="COLMAP: the image folder (default: images/ near the model)")
    group.add_argument("--masks", default=None, help="folder of object masks named <image stem>.png")
    group.add_argument(
        "--table-convention",
        default=conventions.DEFAULT,
        choices=conventions.CONVENTIONS,
        help="convention of a .json/.csv table's rotations",
    )
    group.add_argument("--margin", type=float, default=0.1, help="crop margin around the box, a fraction of its size")


def photo_read_options(args: argparse.Namespace) -> dict:
    """Keyword options of ``posed.read_posed_photos`` from :func:`add_photo_arguments`' options."""
    return {
        "format": args.format,
        "obj_id": args.obj_id,
        "images": args.images,
        "masks": args.masks,
        "convention": args.table_convention,
    }


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m effgrot_jax.onboard", description=__doc__.split("\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--mesh", help="mesh file (.obj, .glb, .ply, ...) to render the references from")
    source.add_argument("--photos", help="BOP scene folder, COLMAP text model folder, or .json/.csv table of photos")
    parser.add_argument("--out", required=True, help="folder to write the onboarded object to")
    parser.add_argument("--model", default=str(DEFAULT_MODEL), help="trained model folder (default: the shipped one)")
    parser.add_argument("--refs", type=int, default=64, help="number of references (mesh: rendered; photos: at most)")
    inplane.add_policy_argument(parser)  # e.g. "always" for upright references and queries seen with camera roll
    symmetric = parser.add_mutually_exclusive_group()
    symmetric.add_argument("--symmetries", help="JSON file: the object's models_info.json entry (its symmetries)")
    symmetric.add_argument(
        "--find-symmetries", action="store_true", help="mesh: find its symmetries by rendering (data_gen.symmetries)"
    )
    parser.add_argument(
        "--adapt-steps",
        type=int,
        default=None,
        help="fine-tune the net this many steps on the references (adapt.py; 0: none; default: the model's)",
    )
    parser.add_argument(
        "--segmenter-adapt-steps",
        type=int,
        default=None,
        help="mesh: fine-tune the segmenter this many steps on the renders (references and --adapt-renders) and "
        f"their masks first (adapt.adapt_segmenter; 0: none; default: the model's, or {DEFAULT_SEGMENTER_ADAPT_STEPS} "
        "where it is 0, the net adapts and the model has a segmenter; photos: 0)",
    )
    predictor.add_query_mask_choices_argument(
        parser,
        f"default: the model's, or {' '.join(f'{p:g}' for p in DEFAULT_QUERY_MASK_CHOICES)} where the segmenter "
        "adapts on a mesh and the model sets none",
    )
    parser.add_argument(
        "--adapt-query-views",
        type=int,
        default=None,
        help="mesh: the net's adaptation predicts each held-out reference half the time from one of this many "
        "query-like copies (else from itself), cut out by its mask onto training photos (adapt.query_views; "
        "0: none; default: the model's)",
    )
    parser.add_argument(
        "--adapt-renders",
        type=int,
        default=None,
        help="mesh: render this many more views at random viewpoints, for the net's adaptation only: each split "
        "predicts 16 of them (as rendered or on a training photo) from every reference (adapt.ExtraViews; 0: none; "
        f"default: {DEFAULT_ADAPT_RENDERS} where the net adapts without query-like copies (`--adapt-query-views` or "
        "the model's), else 0)",
    )
    mesh = parser.add_argument_group("mesh")
    mesh.add_argument("--up-axis", default="z", choices=("x", "y", "z"), help="the mesh's up axis (ShapeNet, glTF: y)")
    mesh.add_argument(
        "--elevation",
        nargs=2,
        type=float,
        default=(-10.0, 80.0),
        metavar=("MIN", "MAX"),
        help="viewpoint elevations (degrees above the horizontal) the references cover",
    )
    mesh.add_argument("--seed", type=int, default=0, help="seed of the candidate viewpoints and the lighting")
    add_photo_arguments(parser.add_argument_group("photos"))
    return parser.parse_args(argv)


def run(args: argparse.Namespace) -> Path:
    if args.refs < 2:
        raise ValueError(f"`--refs` must be at least 2, got {args.refs}")
    if args.find_symmetries and args.mesh is None:
        raise ValueError("`--find-symmetries` renders the mesh: give `--mesh` (photos: `--symmetries FILE`)")
    for flag, value in (
        ("--segmenter-adapt-steps", args.segmenter_adapt_steps),
        ("--adapt-query-views", args.adapt_query_views),
    ):
        if value and args.mesh is None:
            raise ValueError(f"`{flag}` works from the references' masks, which a `--mesh` gives")
    if args.adapt_renders is not None and args.adapt_renders < 0:
        raise ValueError(f"`--adapt-renders` must be >= 0, got {args.adapt_renders}")
    if args.adapt_renders and args.mesh is None:
        raise ValueError("`--adapt-renders` renders more views of a `--mesh`; posed photos have no more")
    symmetries = None if args.symmetries is None else read_symmetries(args.symmetries)
    model = predictor.load(args.model)
    model = model if args.inplane_aug is None else model.with_inplane_aug(args.inplane_aug)
    model = model if args.adapt_steps is None else model.with_adapt_steps(args.adapt_steps)
    segmenter_steps = args.segmenter_adapt_steps
    if segmenter_steps is None and args.mesh is not None and model.adapt_steps and model.segmenter is not None:
        segmenter_steps = model.segmenter_adapt_steps or DEFAULT_SEGMENTER_ADAPT_STEPS
    if segmenter_steps is not None:
        model = model.with_segmenter_adapt_steps(segmenter_steps)
    choices = args.query_mask_choices
    if choices is None and args.mesh is not None and model.segmenter_adapt_steps and not model.query_mask_choices:
        choices = DEFAULT_QUERY_MASK_CHOICES
    if choices is not None:
        model = model.with_query_mask_choices(choices)
    if args.adapt_query_views is not None:
        model = model.with_adapt_query_views(args.adapt_query_views)
    renders = args.adapt_renders
    if renders is None:  # the default: renders where the net adapts on held-out views, as they help it most
        renders = (
            DEFAULT_ADAPT_RENDERS if args.mesh is not None and model.adapt_steps and not model.adapt_query_views else 0
        )
    if renders and not model.adapt_steps:
        raise ValueError("`--adapt-renders` are views to adapt on, and adaptation is off (`--adapt-steps 0`)")
    if renders and model.adapt_query_views:
        raise ValueError("`--adapt-renders` replaces the held-out references `--adapt-query-views` copies: give one")
    masks, extra = None, None
    if args.mesh is not None:
        if not Path(args.mesh).is_file():
            raise ValueError(f"`--mesh` {args.mesh} does not exist")
        crops, ref_rotations, masks = mesh_references(
            args.mesh, model.crop_size, args.refs, args.up_axis, args.elevation, args.seed
        )
        source = {
            "mesh": str(Path(args.mesh).resolve()),
            "refs": args.refs,
            "up_axis": args.up_axis,
            "elevation": list(args.elevation),
            "seed": args.seed,
            **({"adapt_renders": renders} if renders else {}),
        }
        if renders:
            extra = mesh_extra_views(args.mesh, model.crop_size, renders, args.up_axis, args.elevation, args.seed)
    else:
        options = photo_read_options(args)
        crops, ref_rotations = photo_references(args.photos, model.crop_size, args.refs, args.margin, **options)
        source = {
            "photos": str(Path(args.photos).resolve()),
            **options,
            "format": options["format"] or posed.detect_format(args.photos),
            "margin": args.margin,
        }
    if args.find_symmetries:
        symmetries = mesh_symmetries(args.mesh, model.crop_size, args.up_axis, args.seed)
        print(f"symmetries found: {symmetries or 'none'}", file=sys.stderr)
    out = write_object(args.out, model, crops, ref_rotations, source, symmetries, masks, extra)
    info = json.loads((out / OBJECT_JSON).read_text())
    print(
        f"onboarded {len(crops)} views as {info['num_references']} references (estimate: {info['estimate']}; "
        f"net adapted {model.adapt_steps} steps, segmenter {model.segmenter_adapt_steps}"
        + (f"; queries also at foreground power {list(model.query_mask_choices)}" if model.query_mask_choices else "")
        + f") -> {out}",
        file=sys.stderr,
    )
    return out


def main(argv=None) -> Path:
    return validation.run_command(run, parse_args, argv)


if __name__ == "__main__":
    main()
