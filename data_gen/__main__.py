"""Command line: ``python -m data_gen render --out DIR (--procedural N | --meshes DIR) ...``, and
``render-bop`` (data_gen/bop.py) and ``symmetries`` (data_gen/symmetries.py).

See data_gen/README.md for the output format and the defaults.
"""

from __future__ import annotations

import argparse
import sys

from data_gen import bop, symmetries
from data_gen.job import PROCEDURAL_VERSIONS, Settings, run


def parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m data_gen", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    p = commands.add_parser("render", help="render a multi-view dataset (resumes an interrupted run)")
    d = Settings()
    p.add_argument("--out", required=True, help="output folder (rerun the same command into it to resume)")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--procedural", type=int, metavar="N", help="N built-in random objects")
    source.add_argument("--meshes", metavar="DIR", help="folder of mesh files (ShapeNet and GSO layouts understood)")
    p.add_argument(
        "--procedural-version",
        type=int,
        choices=PROCEDURAL_VERSIONS,
        default=d.procedural_version,
        help="procedural generator: 1 = textured primitives (the first training sets), "
        "2 = household-object-like parts and materials (default), 3 = machined assemblies of boxes, plates, rods and discs",
    )
    p.add_argument(
        "--texture-photos",
        metavar="DIR",
        help="photos for the photographic textures of versions 2 and 3 (default: scikit-image's train photos)",
    )
    p.add_argument(
        "--sphere-fraction",
        type=float,
        default=d.sphere_fraction,
        metavar="F",
        help="share of objects (chosen by seed) viewed over the whole sphere with --sphere-roll "
        "instead of --elevation/--roll (default %(default)s)",
    )
    p.add_argument(
        "--sphere-roll",
        type=float,
        default=d.sphere_roll,
        metavar="DEG",
        help="roll of the whole-sphere objects, uniform in +-DEG (default %(default)s)",
    )
    p.add_argument("--views", type=int, default=d.views, help="views per object (default %(default)s)")
    p.add_argument("--size", type=int, default=d.size, help="crop size in pixels (default %(default)s)")
    p.add_argument("--render-size", type=int, default=d.render_size, help="full render size; default 2 x --size")
    p.add_argument("--seed", type=int, default=0, help="everything (objects, cameras, lights, splits) follows it")
    p.add_argument(
        "--view-seed",
        type=int,
        default=None,
        help="other views of the same objects: their cameras, lights and backgrounds follow it instead of --seed",
    )
    p.add_argument(
        "--elevation",
        type=float,
        nargs=2,
        default=d.elevation,
        metavar=("MIN", "MAX"),
        help="camera elevation range in degrees, uniform on the sphere's area (default -10 80: "
        "tabletop; -90 90: whole sphere)",
    )
    p.add_argument("--roll", type=float, default=d.roll, help="in-plane roll, uniform in +-ROLL degrees (default 0)")
    p.add_argument("--distance", type=float, default=d.distance, help="camera distance in object radii (default 3)")
    p.add_argument(
        "--distance-jitter",
        type=float,
        default=d.distance_jitter,
        help="relative distance jitter, uniform in +-J (default %(default)s)",
    )
    p.add_argument(
        "--margin",
        type=float,
        default=d.margin,
        help="crop margin on each side, as a fraction of the tight box (default %(default)s)",
    )
    p.add_argument(
        "--up-axis",
        choices=("x", "y", "z"),
        default=d.up_axis,
        help="object axis that elevation is measured from (default z; ShapeNet/glTF: y)",
    )
    p.add_argument(
        "--split-fractions",
        type=float,
        nargs=3,
        default=d.split_fractions,
        metavar=("TRAIN", "VAL", "TEST"),
        help="object split fractions (default 0.9 0.05 0.05)",
    )
    p.add_argument(
        "--backgrounds", metavar="DIR", help="also write views_bg/ composited on random crops of these images"
    )
    p.add_argument(
        "--builtin-backgrounds",
        action="store_true",
        help="also write views_bg/ composited on built-in procedural backgrounds",
    )
    p.add_argument("--workers", type=int, default=1, help="render processes (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    bop.add_parser(commands)
    symmetries.add_parser(commands)
    return parser


def settings_from_args(args: argparse.Namespace) -> Settings:
    return Settings(
        size=args.size,
        views=args.views,
        render_size=args.render_size,
        elevation=tuple(args.elevation),
        roll=args.roll,
        distance=args.distance,
        distance_jitter=args.distance_jitter,
        margin=args.margin,
        up_axis=args.up_axis,
        procedural=args.procedural or 0,
        procedural_version=args.procedural_version,
        texture_photos=args.texture_photos,
        sphere_fraction=args.sphere_fraction,
        sphere_roll=args.sphere_roll,
        meshes=args.meshes,
        backgrounds=args.backgrounds,
        builtin_backgrounds=args.builtin_backgrounds,
        split_fractions=tuple(args.split_fractions),
        view_seed=args.view_seed,
    )


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        if args.command == "render-bop":
            return bop.main(args)
        if args.command == "symmetries":
            return symmetries.main(args)
        settings = settings_from_args(args)
        manifest = run(settings, args.seed, args.out, workers=args.workers, progress=not args.no_progress)
    except (ValueError, RuntimeError) as error:  # bad options, or no GL platform
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: rerun the same command to resume", file=sys.stderr)
        return 130
    print(f"{len(manifest['objects'])} objects rendered, {len(manifest['failed'])} failed -> {args.out}")
    return 0 if manifest["objects"] else 1


if __name__ == "__main__":
    sys.exit(main())
