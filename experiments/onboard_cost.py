"""Onboarding cost: seconds to onboard K references, without and with test-time adaptation (adapt.py).

    python experiments/onboard_cost.py --checkpoint src/effgrot_jax/pretrained/general --refs 16,32,64 \
        [--segmenter-adapt-steps N] [--adapt-query-views V] [--extra-views N] [--layout "tabletop, upright"]

Two layouts of K references, each through ``Predictor.onboard`` as a user calls it (the model's
in-plane policy and segmenter included): a tabletop capture (upright cameras, elevations 0-60 deg),
and views over the whole sphere with camera roll up to +-30 deg, which the ``auto`` policy rolls
into 5K references. Images are random (the cost does not depend on them). Each time is the median of
``--repeats`` onboardings after one to compile. Queries cost the same either way (benchmark.py).
``--segmenter-adapt-steps N`` and/or ``--adapt-query-views V`` add a third column, in a section of its own: onboarding
with the references' masks (a centred disc each), the same adaptation after N steps of segmenter adaptation on them
(adapt.adapt_segmenter) and/or on V query-like copies of each (adapt.query_views). ``--extra-views N`` adds
another: the same adaptation on N more views with masks besides the references (``Predictor.onboard``'s
``extra_images``, as ``onboard --mesh --adapt-renders N`` gives them; rendering not included).
"""

from __future__ import annotations

import argparse
import functools
import os

import common
import numpy as np

from data_gen import api as data_gen_api
from effgrot_jax import benchmark, rotations

NAME = "onboard_cost"
LAYOUTS = {"tabletop, upright": ((0.0, 60.0), 0.0), "whole sphere, roll +-30": ((-90.0, 90.0), 30.0)}


def reference_rotations(k: int, elevation_deg: tuple[float, float], roll_deg: float, seed: int) -> np.ndarray:
    """(K, 3, 3) cameras at random azimuths and elevations in ``elevation_deg``, rolled up to +-``roll_deg``."""
    rng = np.random.default_rng(seed)
    R, _ = data_gen_api.look_at_views(rng.uniform(0, 360, k), rng.uniform(*elevation_deg, k))
    roll = np.deg2rad(rng.uniform(-roll_deg, roll_deg, k))
    return np.asarray(rotations.inplane_rotation(roll) @ R, np.float32)


def main(argv: list[str]) -> list[list]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="shipped model folder, training workdir or checkpoint")
    parser.add_argument("--refs", default="16,32,64", help="reference counts")
    parser.add_argument("--adapt-steps", type=int, default=None, help="adaptation steps (default: the model's)")
    parser.add_argument(
        "--segmenter-adapt-steps", type=int, default=0, help="also time onboarding with segmenter adaptation"
    )
    parser.add_argument(
        "--adapt-query-views", type=int, default=0, help="also time adaptation on this many query-like copies"
    )
    parser.add_argument(
        "--extra-views", type=int, default=0, help="also time adaptation on this many extra views with masks"
    )
    parser.add_argument("--layout", choices=sorted(LAYOUTS), default=None, help="one layout only (default: both)")
    parser.add_argument("--repeats", type=int, default=3, help="timed onboardings per setting (median)")
    common.add_output_args(parser)
    args = parser.parse_args(argv)
    refs = common.parse_counts(args.refs, "--refs")
    if args.repeats < 1:
        raise ValueError(f"`--repeats` must be >= 1, got {args.repeats}")
    if args.extra_views < 0:
        raise ValueError(f"`--extra-views` must be >= 0, got {args.extra_views}")
    predictor = common.load_checkpoint(args.checkpoint)
    steps = predictor.adapt_steps if args.adapt_steps is None else args.adapt_steps
    if steps < 1:
        raise ValueError(f"the model adapts 0 steps: give `--adapt-steps N` (N >= 1) to compare, got {steps}")
    plain, adapted = predictor.with_adapt_steps(0), predictor.with_adapt_steps(steps)
    segmenter_steps, copies = args.segmenter_adapt_steps, args.adapt_query_views
    both = adapted.with_segmenter_adapt_steps(segmenter_steps).with_adapt_query_views(copies)
    both = both if both.uses_masks else None
    both_on_extra = both is not None and args.extra_views and not copies  # extra views replace query-like copies
    size = predictor.crop_size
    yy, xx = np.mgrid[:size, :size] - (size - 1) / 2.0
    disc = np.hypot(yy, xx) < 0.35 * size
    rng = np.random.default_rng(0)
    rows = []
    for layout, (elevation_deg, roll_deg) in LAYOUTS.items():
        if args.layout not in (None, layout):
            continue
        for k in refs:
            ref_rotations = reference_rotations(k, elevation_deg, roll_deg, seed=k)
            images = rng.random((k, size, size, 3), np.float32)
            onboarded = len(plain.reference_views(images, ref_rotations)[1])
            ref_masks = np.repeat(disc[None], k, 0)
            calls = [functools.partial(p.onboard, images, ref_rotations) for p in (plain, adapted)]
            if both is not None:
                calls.append(functools.partial(both.onboard, images, ref_rotations, masks=ref_masks))
            if args.extra_views:
                n = args.extra_views
                extra = dict(
                    extra_images=rng.random((n, size, size, 3), np.float32),
                    extra_rotations=reference_rotations(n, elevation_deg, roll_deg, seed=k + 1),
                    extra_masks=np.repeat(disc[None], n, 0),
                )
                calls.append(functools.partial(adapted.onboard, images, ref_rotations, **extra))
                if both_on_extra:
                    calls.append(functools.partial(both.onboard, images, ref_rotations, masks=ref_masks, **extra))
            seconds = [np.median(ms) / 1e3 for ms in benchmark.interleaved_ms(calls, args.repeats, 1, 1)]
            rows.append([layout, k, onboarded, *(f"{s:.2f}" for s in seconds)])
            print(rows[-1], flush=True)
    header = ["references", "K", "onboarded (with rolled copies)", "s, no adaptation", f"s, {steps} adaptation steps"]
    with_masks = ""
    if segmenter_steps:
        with_masks += f" after {segmenter_steps} segmenter steps"
    if copies:
        with_masks += f" on {copies} query-like copies"
    if both is not None:
        header.append(f"s, {steps} adaptation steps{with_masks}")
    if args.extra_views:
        header.append(f"s, {steps} adaptation steps on {args.extra_views} extra views")
    if both_on_extra:
        header.append(f"s, {steps} adaptation steps on {args.extra_views} extra views{with_masks}")
    body = (
        f"Checkpoint `{args.checkpoint}` (in-plane policy {predictor.inplane_aug}), on {os.cpu_count()} CPU cores,"
        f" median of {args.repeats} onboardings after one to compile, random images.\n\n"
        + common.markdown_table(header, rows)
    )
    section, title = NAME, "Onboarding cost, without and with test-time adaptation"
    if segmenter_steps:
        section, title = (
            f"{section}_segmenter_adapt_{segmenter_steps}",
            title + f", and with {segmenter_steps} segmenter steps",
        )
    if copies:
        section, title = f"{section}_adapt_query_views_{copies}", title + f", and on {copies} query-like copies"
    if args.extra_views:
        views = args.extra_views
        section, title = f"{section}_extra_views_{views}", title + f", and on {views} extra views"
    if args.layout is not None:
        section, title = f"{section}_{args.layout.split(',')[0].replace(' ', '_')}", title + f", {args.layout} only"
    common.write_section(
        args.results,
        section,
        title,
        body,
        common.command_line(NAME, argv),
    )
    return rows


if __name__ == "__main__":
    common.run_main(main)
