"""Camera images for the data path: decode + resize (numpy / PIL, for data workers), scaling to the model's range,
and the fixed nuScenes camera order.

Preprocessing equals SigLIP's image processor: RGB, bicubic resize to ``size`` x ``size``, then
(x / 255 - 0.5) / 0.5, i.e. mean = std = 0.5, into [-1, 1]. Resizing happens in the data workers (uint8 stays
compact in batches); the scaling happens on the device (``to_model_range`` works on numpy and jax arrays).

Camera order (``VisionConfig.cameras``) is a subsequence of NUSCENES_CAMERAS, in that order; a batch's camera axis
follows it, and the per-camera embedding rows are indexed by it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from mvlad_jax.errors import ConfigError, DataError

# The fixed order of the six nuScenes cameras: front, then clockwise-ish pairs as in the nuScenes sample layout.
NUSCENES_CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


def load_image(path: str | Path, size: int, draft: bool = False) -> np.ndarray:
  """Reads an image file as RGB and resizes it (bicubic, as SigLIP's processor) -> uint8 [size, size, 3].

  ``draft``: let the JPEG decoder scale by 1/2, 1/4 or 1/8 in the DCT domain first (the largest reduction that keeps
  both sides >= size), then resize as usual. Several times faster for camera frames much larger than ``size``, but no
  longer bit-equal to SigLIP's processor (which decodes at full size); train and evaluate with the same setting.
  """
  from PIL import Image, UnidentifiedImageError

  path = Path(path)
  try:
    with Image.open(path) as image:
      if draft and image.format == "JPEG":
        image.draft("RGB", (size, size))
      image = image.convert("RGB")
      if image.size != (size, size):
        image = image.resize((size, size), resample=Image.Resampling.BICUBIC)
      return np.asarray(image, dtype=np.uint8)
  except FileNotFoundError:
    raise DataError(f"image not found: {path}") from None
  except (UnidentifiedImageError, OSError) as e:
    raise DataError(f"cannot decode image {path}: {e}") from None


def resize_image(image: np.ndarray, size: int) -> np.ndarray:
  """Resizes an RGB uint8 array [h, w, 3] to [size, size, 3] (bicubic); an image already that size is returned as is."""
  from PIL import Image

  image = np.asarray(image)
  if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
    raise DataError(f"expected an RGB uint8 image [height, width, 3], got {image.dtype} {image.shape}")
  if image.shape[:2] == (size, size):
    return image
  return np.asarray(Image.fromarray(image).resize((size, size), resample=Image.Resampling.BICUBIC), dtype=np.uint8)


def to_model_range(images):
  """uint8 images (numpy or jax, any shape) -> float32 in [-1, 1]: (x / 255 - 0.5) / 0.5 (SigLIP mean = std = 0.5)."""
  if isinstance(images, np.ndarray):
    xp = np
  else:
    import jax.numpy as xp
  scaled = images.astype(xp.float32) * xp.float32(1.0 / 255.0)
  return (scaled - xp.float32(0.5)) / xp.float32(0.5)


def validate_camera_config(cameras: Sequence[str]) -> None:
  """Raises ConfigError unless ``cameras`` is a non-empty, duplicate-free subsequence of NUSCENES_CAMERAS."""
  if not cameras:
    raise ConfigError("vision.cameras is empty; give 1 to 6 of " + ", ".join(NUSCENES_CAMERAS))
  for name in cameras:
    if name not in NUSCENES_CAMERAS:
      raise ConfigError(f"vision.cameras: unknown camera {name!r} (known: {', '.join(NUSCENES_CAMERAS)})")
  if len(set(cameras)) != len(cameras):
    raise ConfigError(f"vision.cameras lists a camera twice: {', '.join(cameras)}")
  ranks = [NUSCENES_CAMERAS.index(name) for name in cameras]
  if ranks != sorted(ranks):
    raise ConfigError(f"vision.cameras {', '.join(cameras)} is out of the fixed order {', '.join(NUSCENES_CAMERAS)}")


def stack_cameras(images: Mapping[str, np.ndarray], cameras: Sequence[str], size: int,
                  where: str = "sample") -> np.ndarray:
  """Per-camera uint8 images {name: [h, w, 3]} -> uint8 [len(cameras), size, size, 3] in ``cameras`` order.

  A missing camera is a DataError naming it; extra cameras are errors too (they would be silently dropped).
  """
  for name in cameras:
    if name not in images:
      raise DataError(f"{where}: missing camera {name} (expected {', '.join(cameras)})")
  extra = [n for n in images if n not in cameras]
  if extra:
    raise DataError(f"{where}: unexpected camera {extra[0]} (expected {', '.join(cameras)})")
  stacked = np.empty((len(cameras), size, size, 3), np.uint8)
  for i, name in enumerate(cameras):
    try:
      stacked[i] = resize_image(images[name], size)
    except DataError as e:
      raise DataError(f"{where}: camera {name}: {e}") from None
  return stacked

