"""Camera image preprocessing (mvlad_jax.data.images) against transformers' SigLIP image processor, JPEG draft
decoding, load errors and the camera-order helpers."""

import jax.numpy as jnp
import numpy as np
import pytest

from mvlad_jax.data import images as image_lib
from mvlad_jax.errors import DataError


@pytest.mark.parametrize("mode,shape", [("RGB", (37, 61, 3)), ("L", (50, 40)), ("RGBA", (48, 48, 4))])
def test_preprocessing_matches_siglip_image_processor(tmp_path, mode, shape):
  from PIL import Image
  from transformers.models.siglip.image_processing_pil_siglip import SiglipImageProcessorPil

  pixels = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
  path = tmp_path / "camera.png"
  Image.fromarray(pixels, mode).save(path)
  loaded = image_lib.load_image(path, 48)
  assert loaded.shape == (48, 48, 3) and loaded.dtype == np.uint8
  processor = SiglipImageProcessorPil(size={"height": 48, "width": 48})
  with Image.open(path) as image:
    want = processor(images=image.convert("RGB"), return_tensors="np")["pixel_values"][0].transpose(1, 2, 0)
  got = image_lib.to_model_range(loaded)
  assert got.dtype == np.float32
  np.testing.assert_allclose(got, want, atol=1e-6)
  np.testing.assert_allclose(np.asarray(image_lib.to_model_range(jnp.asarray(loaded))), want, atol=1e-6)


def test_jpeg_draft_decoding_stays_close_to_full_decoding(tmp_path):
  from PIL import Image

  y, x = np.mgrid[0:450, 0:800]
  noise = np.random.default_rng(0).normal(0, 8, (450, 800, 3))
  frame = np.stack([x / 800 * 255, y / 450 * 255, (x + y) % 256], -1) + noise
  Image.fromarray(np.clip(frame, 0, 255).astype(np.uint8)).save(tmp_path / "cam.jpg", quality=90)
  full = image_lib.load_image(tmp_path / "cam.jpg", 96)
  fast = image_lib.load_image(tmp_path / "cam.jpg", 96, draft=True)
  assert fast.shape == full.shape == (96, 96, 3)
  difference = np.abs(full.astype(np.int32) - fast.astype(np.int32))
  assert 0 < difference.mean() < 3.0  # a different (DCT-domain) downscale, same picture


def test_load_image_errors(tmp_path):
  with pytest.raises(DataError, match="not found"):
    image_lib.load_image(tmp_path / "missing.jpg", 32)
  (tmp_path / "bad.jpg").write_bytes(b"not a jpeg")
  with pytest.raises(DataError, match="bad.jpg"):
    image_lib.load_image(tmp_path / "bad.jpg", 32)


def test_camera_order_helpers():
  cams = image_lib.NUSCENES_CAMERAS
  rng = np.random.default_rng(0)
  per_camera = {c: rng.integers(0, 256, (20, 30, 3), dtype=np.uint8) for c in reversed(cams)}
  stacked = image_lib.stack_cameras(per_camera, cams, 16)
  assert stacked.shape == (6, 16, 16, 3)
  np.testing.assert_array_equal(stacked[3], image_lib.resize_image(per_camera["CAM_BACK"], 16))
  del per_camera["CAM_BACK_LEFT"]
  with pytest.raises(DataError, match="missing camera CAM_BACK_LEFT"):
    image_lib.stack_cameras(per_camera, cams, 16)
  with pytest.raises(DataError, match="unexpected camera CAM_BACK"):
    image_lib.stack_cameras({"CAM_FRONT": per_camera["CAM_FRONT"], "CAM_BACK": per_camera["CAM_BACK"]},
                            ("CAM_FRONT",), 16)
  with pytest.raises(DataError, match="RGB uint8"):
    image_lib.stack_cameras({"CAM_FRONT": np.zeros((4, 4), np.uint8)}, ("CAM_FRONT",), 4)