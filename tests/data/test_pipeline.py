"""The grain pipeline over a prepared split: shapes, image decode, seeded shuffling, sharding, padding, exact resume."""

import collections
import dataclasses
import json

import numpy as np
import pytest
from PIL import Image

from mvlad_jax.config import load_config
from mvlad_jax.data.pipeline import PreparedSource, iterator_state, make_dataset, restore_iterator
from mvlad_jax.data.prepare import prepare
from mvlad_jax.data.sequences import SequenceBuilder
from mvlad_jax.layout import SequenceLayout
from mvlad_jax.data.tokenizer import load_tokenizer
from tests.helpers.nuscenes import driving_scene, write_nuscenes

VERSION = "v1.0-pipe"


class NearestCentroid:
  """A tiny numpy waypoint codebook (module level, so it pickles into spawned grain workers)."""

  def __init__(self, num_codes):
    self.centroids = np.random.default_rng(1).uniform([-2, -10], [40, 10], (num_codes, 2))

  def __call__(self, waypoints):
    return np.argmin(((waypoints[..., None, :] - self.centroids) ** 2).sum(-1), axis=-1)  # [..., T]


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
  scenes = [driving_scene(f"scene-000{n}", 10, n * 10_000_000, 3.0 + n, 0.1 * (n - 1)) for n in range(1, 4)]
  root = write_nuscenes(tmp_path_factory.mktemp("nus"), VERSION, scenes, {"train": [s.name for s in scenes]},
                        image_size=(48, 32))
  samples = json.loads((root / VERSION / "sample.json").read_text())
  (root / "Nu_X_train.json").write_text(json.dumps(
      {s["token"]: {"narration": "the ego car drives straight", "reasoning": "the road ahead is clear"}
       for s in samples[:-3]}))
  (root / "NuScenes_train_questions.json").write_text(json.dumps({"questions": [
      {"question": "Are there any cars?", "answer": "yes", "sample_token": s["token"], "num_hop": 0,
       "template_type": "exist"} for s in samples[::2]]}))
  out = root / "prepared"
  prepare(root, VERSION, "train", out, nux_dir=root, qa_dir=root)
  return root, out


def _config(out, stage=1, workers=0, batch=4):
  config = load_config("configs/tiny.py")
  return dataclasses.replace(
      config, data=dataclasses.replace(config.data, prepared_dir=str(out), num_workers=workers),
      train=dataclasses.replace(config.train, stage=stage, global_batch_size=batch))


def _builder(tokenizer_dir, config):
  return SequenceBuilder(load_tokenizer(tokenizer_dir, config.model), SequenceLayout.from_config(config),
                         NearestCentroid(config.action.num_codes))


def _take(iterator, n):
  return [next(iterator) for _ in range(n)]


def _assert_same(batches_a, batches_b):
  for a, b in zip(batches_a, batches_b, strict=True):
    assert a.keys() == b.keys()
    for key in a:
      np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_batches_have_fixed_shapes_and_decoded_images(prepared, tiny_tokenizer_dir):
  root, out = prepared
  config = _config(out)
  batch = next(iter(make_dataset(config, "train", _builder(tiny_tokenizer_dir, config), train=True)))
  T = config.data.max_instruction_tokens + config.action.num_waypoints
  S = config.data.image_size
  assert batch["token_ids"].shape == (4, T) and batch["token_ids"].dtype == np.int32
  assert batch["images"].shape == (4, 6, S, S, 3) and batch["images"].dtype == np.uint8
  assert batch["future_waypoints"].shape == (4, 6, 2) and (batch["future_valid"] == 1).all()  # stage 1: full only
  assert (batch["task"] == 0).all() and not batch["reasoning_mask"].any()
  records = [json.loads(line) for line in (out / "train.jsonl").read_text().splitlines()]
  for n in range(4):
    record = records[int(batch["sample_index"][n])]
    np.testing.assert_allclose(batch["future_waypoints"][n], record["future_waypoints"], atol=1e-4)
    for c, channel in enumerate(config.vision.cameras):
      with Image.open(root / record["cameras"][channel]) as image:
        want = np.asarray(image.convert("RGB").resize((S, S), Image.Resampling.BICUBIC))
      np.testing.assert_array_equal(batch["images"][n, c], want)


def test_stage2_mixes_nux_drive_and_qa_samples(prepared, tiny_tokenizer_dir):
  _, out = prepared
  config = _config(out, stage=2)
  source = PreparedSource(out, "train", stage=2)
  # 30 keyframes, 12 with a full future; 3 lack Nu-X (all of them in the last scene's tail, so partial anyway).
  assert source.excluded["partial_future"] == 18 and source.excluded["no_nux_text"] == 0
  assert sorted(np.unique(source.items[:, 0], return_counts=True)[1].tolist()) == [6, 12]  # 6 QA on full keyframes
  builder = _builder(tiny_tokenizer_dir, config)
  batches = _take(iter(make_dataset(config, "train", builder, train=True, batch_size=6)), 3)
  tasks = np.concatenate([b["task"] for b in batches])
  assert set(tasks.tolist()) == {0, 1}
  for b in batches:
    for n in np.flatnonzero(b["task"] == 1):
      assert builder.decode_reasoning(b["token_ids"][n]) == "yes" and b["qa_index"][n] >= 0


def test_seeded_shuffle_and_disjoint_process_shards(prepared, tiny_tokenizer_dir):
  _, out = prepared
  config = _config(out, batch=4)
  builder = _builder(tiny_tokenizer_dir, config)
  order = lambda c, **kw: np.concatenate([b["sample_index"] for b in _take(iter(
      make_dataset(c, "train", builder, train=True, **kw)), 3)])
  first = order(config)
  np.testing.assert_array_equal(first, order(config))
  reseeded = dataclasses.replace(config, data=dataclasses.replace(config.data, shuffle_seed=7))
  assert not np.array_equal(first, order(reseeded))
  items = PreparedSource(out, "train", stage=1).items
  assert sorted(first.tolist()) == sorted(items[items[:, 0] == 0, 1].tolist())  # 12 samples = one epoch
  shard0 = order(config, process_index=0, process_count=2)[:6]
  shard1 = order(config, process_index=1, process_count=2)[:6]
  assert len(shard0) == 6 and not set(shard0) & set(shard1)  # one epoch of 12 samples split in two


def test_eval_covers_every_keyframe_once_with_padding(prepared, tiny_tokenizer_dir):
  _, out = prepared
  config = _config(out)
  batches = list(make_dataset(config, "train", _builder(tiny_tokenizer_dir, config), train=False, batch_size=8,
                              with_boxes=True))
  assert len(batches) == 4 and all(b["token_ids"].shape[0] == 8 for b in batches)  # 30 keyframes -> 32 rows
  real = np.concatenate([b["sample_index"][~b["is_padding"]] for b in batches])
  assert sorted(real.tolist()) == list(range(30))
  assert sum(int(b["is_padding"].sum()) for b in batches) == 2
  assert batches[0]["gt_boxes"].shape == (8, 7, 64, 5)
  # 7 processes: shards of 5 and 4 keyframes, 4 rows per process batch; all take 2 batches (multi-host lockstep).
  shards = [list(make_dataset(config, "train", _builder(tiny_tokenizer_dir, config), train=False, batch_size=28,
                              process_index=p, process_count=7)) for p in range(7)]
  assert [len(s) for s in shards] == [2] * 7
  real = np.concatenate([b["sample_index"][~b["is_padding"]] for s in shards for b in s])
  assert sorted(real.tolist()) == list(range(30))


@pytest.mark.parametrize("workers", [0, pytest.param(2, marks=[pytest.mark.multiprocess, pytest.mark.slow])])
def test_resume_yields_the_same_next_batches(prepared, tiny_tokenizer_dir, workers):
  _, out = prepared
  config = _config(out, workers=workers, batch=3)
  builder = _builder(tiny_tokenizer_dir, config)
  iterator = iter(make_dataset(config, "train", builder, train=True))
  _take(iterator, 5)  # past the first epoch (12 samples) so the per-epoch reshuffle is exercised too
  state = iterator_state(iterator)
  expected = _take(iterator, 3)
  resumed = iter(make_dataset(config, "train", builder, train=True))
  restore_iterator(resumed, state)
  _assert_same(expected, _take(resumed, 3))
  for it in (iterator, resumed):
    if hasattr(it, "close"):
      it.close()


def test_config_that_does_not_match_the_prepared_split_is_an_error(prepared, tiny_tokenizer_dir):
  from mvlad_jax.errors import DataError

  _, out = prepared
  config = _config(out)
  config = dataclasses.replace(config, data=dataclasses.replace(config.data, past_steps=6))
  with pytest.raises(DataError, match="prepared with past_steps=4, but the config needs 6"):
    make_dataset(config, "train", _builder(tiny_tokenizer_dir, config), train=True)


def test_oversample_hard_repeats_the_keyframes_constant_velocity_misses_most(prepared, tiny_tokenizer_dir):
  from mvlad_jax.data.store import Store
  from mvlad_jax.evaluate.baselines import constant_velocity
  from mvlad_jax.train.loop import sample_mix
  _, out = prepared
  plain = PreparedSource(out, "train", stage=1)
  source = PreparedSource(out, "train", stage=1, oversample_hard=2)
  rows = plain.items[:, 1]  # the 12 full-future keyframes
  # The reference: the evaluation's constant-velocity baseline from the store's own columns, worst quarter at 3 s.
  store = Store(out / "train.store")
  past = np.asarray(store.column("past_waypoints"), np.float64)[rows]
  future = np.asarray(store.column("future_waypoints"), np.float64)[rows]
  predicted = constant_velocity(np.concatenate([past, np.zeros_like(past[:, :1])], axis=1), future.shape[1])
  miss = np.linalg.norm(predicted[:, -1] - future[:, -1], axis=-1)
  order = np.argsort(-miss)
  worst = set(rows[order[:3]].tolist())
  assert miss[order[2]] > miss[order[3]] + 1e-6  # no tie at the quarter's edge, so the worst quarter is well defined
  counts = collections.Counter(source.items[:, 1].tolist())
  assert {row for row, n in counts.items() if n == 3} == worst and sum(counts.values()) == 12 + 3 * 2
  assert all(counts[row] == 1 for row in rows if row not in worst)
  assert sample_mix(source)["drive"] == 12 and sample_mix(source)["hard_repeats"] == 6
  assert "oversample_hard=2" in repr(source) and "oversample_hard" not in repr(plain)
  # Training reads them; evaluation never does.
  config = _config(out, batch=6)
  config = dataclasses.replace(config, data=dataclasses.replace(config.data, oversample_hard=2))
  builder = _builder(tiny_tokenizer_dir, config)
  epoch = np.concatenate([b["sample_index"] for b in _take(iter(make_dataset(config, "train", builder,
                                                                             train=True)), 3)])
  assert collections.Counter(epoch.tolist()) == counts
  evaluated = np.concatenate([b["sample_index"][~b["is_padding"]] for b in make_dataset(
      config, "train", builder, train=False)])
  assert sorted(evaluated.tolist()) == sorted(set(evaluated.tolist()))
