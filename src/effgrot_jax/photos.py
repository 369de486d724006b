"""Real photographs available offline: the ones scikit-image's wheel ships, split once into train and test.

Training (backgrounds, photographic textures) uses only the ``train`` photos; evaluation on "photo
backgrounds" uses only the ``test`` photos, so a test background is never one seen in training.
Both splits are written as plain folders of PNGs, so they plug in wherever a folder of photos
does (``--backgrounds DIR``, ``config.data.backgrounds``); SUN397 or any other folder works the same.

    python -m effgrot_jax.photos            # writes ~/.cache/effgrot_jax/photos/{train,test}/ and prints the paths
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import cv2

# Stereo pairs (motorcycle_left/right) stay in one split; both splits mix colour and grey photos.
SPLITS = {
    "train": (
        "astronaut.png",
        "rocket.jpg",
        "hubble_deep_field.jpg",
        "retina.jpg",
        "ihc.png",
        "color.png",
        "brick.png",
        "grass.png",
        "camera.png",
        "coins.png",
        "clock_motion.png",
        "page.png",
        "cell.png",
    ),
    "test": (
        "chelsea.png",
        "coffee.png",
        "motorcycle_left.png",
        "motorcycle_right.png",
        "gravel.png",
        "moon.png",
        "text.png",
    ),
}


def default_root() -> Path:
    return Path(os.environ.get("EFFGROT_CACHE_DIR", Path.home() / ".cache" / "effgrot_jax")) / "photos"


def skimage_photo_dir(split: str, root: str | Path | None = None) -> Path:
    """A folder with the ``split`` ('train' | 'test') photos as RGB PNGs, written on first use; returns it."""
    if split not in SPLITS:
        raise ValueError(f"photo split must be one of {sorted(SPLITS)}, got {split!r}")
    try:
        import skimage
    except ImportError as error:
        raise ValueError("the built-in photos come from scikit-image: pip install scikit-image") from error
    source = Path(skimage.__file__).parent / "data"
    folder = Path(root or default_root()) / split
    folder.mkdir(parents=True, exist_ok=True)
    for name in SPLITS[split]:
        target = folder / (Path(name).stem + ".png")
        if target.exists():
            continue
        image = cv2.imread(str(source / name), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"scikit-image photo {source / name} is missing or unreadable")
        tmp = target.with_name(f".{target.name}.tmp{os.getpid()}.png")
        cv2.imwrite(str(tmp), image)
        os.replace(tmp, target)
    return folder


def main() -> None:
    for split in SPLITS:
        print(f"{split}: {skimage_photo_dir(split)}")


if __name__ == "__main__":
    sys.exit(main())
