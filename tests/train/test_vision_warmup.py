"""train.vision_warmup_steps (beyond the paper): the tower learns the future from the cameras before stage 1, and a
training run starts from exactly those weights."""

import json

import numpy as np
import pytest
from flax import nnx

from mvlad_jax.cli import main as mvlad
from mvlad_jax.config import load_config
from mvlad_jax.data.images import load_image
from mvlad_jax.data.synth import ensure_data
from mvlad_jax.errors import ConfigError
from mvlad_jax.models.mvlad import MVLAD
from mvlad_jax.tree_paths import flatten
from mvlad_jax.train.vision_warmup import ego_arrays, train_vision_warmup

WORLD = ("data.synth_scenes=4", "vision.cameras=CAM_FRONT", "data.ego_state=embed", "data.ego_slots=2",
         "train.trainable=action_rows,projector,camera_embed,backbone,ego_encoder")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
  overrides = (f"data.synth_cache_dir={tmp_path_factory.mktemp('mvlad_cache')}",) + WORLD
  return overrides, ensure_data(load_config("configs/tiny.py", overrides), quiet=True)


def test_the_regressor_learns_and_has_the_models_names(world):
  _, config = world
  weights, losses = train_vision_warmup(config, 40, batch_size=8, progress=False)
  assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:5]), (losses[:5], losses[-10:])
  abstract = nnx.eval_shape(lambda: MVLAD(config, rngs=nnx.Rngs(0)))
  names = {k: v.shape for k, v in flatten(nnx.to_pure_dict(nnx.state(abstract, nnx.Param))).items()
           if k.startswith("vision/")}
  assert {k: v.shape for k, v in weights.items()} == names


def test_its_ego_vector_is_the_ego_encoders_input(world):
  from mvlad_jax.data.pipeline import builder_from_config, make_dataset
  _, config = world
  batch = next(iter(make_dataset(config, "train", builder_from_config(config), train=True)))
  features, valid = ego_arrays(batch)
  np.testing.assert_array_equal(features, batch["ego_features"])
  np.testing.assert_array_equal(valid, batch["ego_valid"])


def test_a_training_run_starts_from_the_warmed_up_tower(world, tmp_path, capsys):
  overrides, config = world
  steps = ["--config.train.steps=2", "--config.train.checkpoint_every=2", "--config.train.tensorboard=false"]
  args = ["train", "--config", "configs/tiny.py", "--workdir", str(tmp_path / "run"), "--no-progress",
          *[f"--config.{o}" for o in overrides], *steps, "--config.train.vision_warmup_steps=6"]
  assert mvlad(args) == 0
  from mvlad_jax.evaluate.model_loading import load_on_mesh
  _, model = load_on_mesh(tmp_path / "run", config)
  trained = flatten(nnx.to_pure_dict(nnx.state(model.vision, nnx.Param)), "vision/")
  expected, _ = train_vision_warmup(config, 6, seed=config.train.seed, progress=False)
  for name in expected:
    if name.startswith("vision/tower/"):  # frozen (vision is not trainable here): exactly the warm-up's weights
      np.testing.assert_array_equal(np.asarray(trained[name]), expected[name], err_msg=name)
  fresh = flatten(nnx.to_pure_dict(nnx.state(MVLAD(config, rngs=nnx.Rngs(config.train.seed)).vision, nnx.Param)),
                  "vision/")
  assert not np.array_equal(np.asarray(fresh["vision/tower/patch_kernel"]),
                            expected["vision/tower/patch_kernel"])
  # A run started from that run's weights: the tower comes from its checkpoint, the warm-up does not run.
  capsys.readouterr()
  stage2 = ["train", "--config", "configs/tiny.py", "--workdir", str(tmp_path / "run2"), "--no-progress",
            *[f"--config.{o}" for o in overrides], *steps, "--config.train.vision_warmup_steps=6",
            f"--config.train.init_checkpoint={tmp_path / 'run'}"]
  assert mvlad(stage2) == 0
  assert "vision_warmup_steps=6 not run" in capsys.readouterr().out
  assert json.loads((tmp_path / "run2" / "config.json").read_text())["train"]["vision_warmup_steps"] == 6


def test_a_negative_step_count_is_a_config_error():
  with pytest.raises(ConfigError, match="train.vision_warmup_steps"):
    load_config("configs/tiny.py", ["train.vision_warmup_steps=-1"])


def test_the_demo_freezes_the_warmed_up_tower():
  config = load_config("configs/demo.py")
  assert config.train.vision_warmup_steps > 0 and "vision" not in config.train.trainable


def test_the_image_cache_gives_the_same_batches_within_its_budget(world, monkeypatch):
  """The warm-up keeps decoded images across epochs (pipeline.SampleTransform image_cache_bytes): the batches equal
  those of a pipeline that decodes every time, later epochs do not decode again, and the cache holds no more than
  its budget."""
  from mvlad_jax.data import pipeline
  from mvlad_jax.data.pipeline import PreparedSource, SampleTransform, builder_from_config, make_dataset
  _, config = world
  builder = builder_from_config(config)
  source = PreparedSource(config.data.prepared_dir, "train", stage=1)
  batches = 3 * len(source) // 8 + 1  # three epochs: the later ones read the cache
  plain = iter(make_dataset(config, "train", builder, train=True, batch_size=8))
  expected = [next(plain) for _ in range(batches)]
  decoded = []
  monkeypatch.setattr(pipeline, "load_image", lambda path, size: decoded.append(path) or load_image(path, size))
  cached = iter(make_dataset(config, "train", builder, train=True, batch_size=8, image_cache_bytes=1 << 30))
  for a in expected:
    b = next(cached)
    assert a.keys() == b.keys()
    for key in a:
      np.testing.assert_array_equal(a[key], b[key], err_msg=key)
  # Three epochs decode each image about once (without the cache: three times); grain's two read threads may both
  # decode an image that neither has cached yet.
  assert decoded and len(set(decoded)) <= len(source) * len(config.vision.cameras)
  assert len(decoded) < 1.5 * len(set(decoded)), (len(decoded), len(set(decoded)))
  monkeypatch.undo()
  source.encode_actions(builder.encode_actions)
  image_bytes = config.data.image_size ** 2 * 3
  transform = SampleTransform(builder, source.store.info["nuscenes_root"], tuple(config.vision.cameras),
                              config.data.image_size, True, image_cache_bytes=image_bytes)
  for row in range(3):
    transform.map(source[row])
  assert len(transform._images) == 1 and transform._cached_bytes == image_bytes
