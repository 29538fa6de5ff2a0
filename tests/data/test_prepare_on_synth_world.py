"""`mvlad data prepare` reads the synthetic nuScenes-format world unchanged, and the pipeline batches it."""

import dataclasses
import json

import numpy as np
import pytest

from mvlad_jax import cli
from mvlad_jax.config import load_config
from mvlad_jax.data import synth
from mvlad_jax.data.pipeline import make_dataset
from mvlad_jax.data.sequences import SequenceBuilder
from mvlad_jax.layout import SequenceLayout
from mvlad_jax.data.tokenizer import load_tokenizer
from tests.helpers.nuscenes import raw_lidar_poses


@pytest.fixture(scope="module")
def world(tmp_path_factory):
  root = synth.synthesize(tmp_path_factory.mktemp("synth") / "world", 3, seed=3, num_keyframes=10, val_fraction=0.34)
  out = root / "prepared"
  for split in ("train", "val"):
    assert cli.main(["data", "prepare", "--nuscenes-root", str(root), "--version", "v1.0-synth", "--split", split,
                     "--out", str(out), "--nux-dir", str(root), "--qa-dir", str(root)]) == 0
  return root, out


def test_synth_world_prepares_with_all_text_joined(world):
  root, out = world
  summaries = {s: json.loads((out / f"{s}.summary.json").read_text()) for s in ("train", "val")}
  records = {s: [json.loads(line) for line in (out / f"{s}.jsonl").read_text().splitlines()] for s in summaries}
  assert sum(s["keyframes"] for s in summaries.values()) == 30 and not any(s["skips"] for s in summaries.values())
  assert not {r["scene_name"] for r in records["train"]} & {r["scene_name"] for r in records["val"]}
  for summary in summaries.values():
    assert summary["nux"]["keyframes_without_nux"] == 0 and summary["nux"]["unmatched_entries"] == 0
    assert summary["qa"]["matched"] > 0 and summary["qa"]["unmatched_questions"] == 0
    assert summary["qa"]["out_of_vocabulary_answers"] == 0
  raw = raw_lidar_poses(root, "v1.0-synth")
  for record in records["train"] + records["val"]:
    poses = raw[record["scene_name"]]
    i = record["index_in_scene"]
    _, t0, r0 = poses[i]
    want = [(r0.T @ (p[1] - t0))[:2] for p in poses[i + 1:i + 7]]
    np.testing.assert_allclose(np.array(record["future_waypoints"])[:len(want)], np.array(want).reshape(-1, 2),
                               atol=1e-4)


@pytest.fixture(scope="module")
def world_tokenizer(world, tmp_path_factory):
  from mvlad_jax.data.pipeline import corpus_from_prepared
  from mvlad_jax.data.tokenizer import train_tokenizer

  return load_tokenizer(train_tokenizer(corpus_from_prepared(world[1], "train"), 512,
                                        tmp_path_factory.mktemp("tok") / "tok"), load_config("configs/tiny.py").model)


def test_synth_world_batches_in_stage2(world, world_tokenizer):
  _, out = world
  config = load_config("configs/tiny.py:stage2")
  config = dataclasses.replace(config, data=dataclasses.replace(config.data, prepared_dir=str(out)))
  builder = SequenceBuilder(world_tokenizer, SequenceLayout.from_config(config),
                            lambda waypoints: np.zeros(waypoints.shape[:-1], int))
  batch = next(iter(make_dataset(config, "train", builder, train=True, batch_size=8)))
  assert batch["images"].shape == (8, 6, 64, 64, 3) and batch["images"].std() > 5  # rendered, not blank
  assert batch["reasoning_mask"].any(axis=1).all()
  drive = np.flatnonzero(batch["task"] == 0)
  for n in drive:
    assert builder.decode_reasoning(batch["token_ids"][n]).startswith("Narration:")


def test_tokenizer_trained_on_the_world_fits_the_tiny_slots(world, world_tokenizer):
  from mvlad_jax.data.pipeline import PreparedSource, corpus_from_prepared

  _, out = world
  config = load_config("configs/tiny.py:stage2")
  source = PreparedSource(out, "train", stage=2, require_full_future=False)
  assert len(corpus_from_prepared(out, "train")) == 2 * len(source.store) + 2 * len(source.qa_store)
  builder = SequenceBuilder(world_tokenizer, SequenceLayout.from_config(config), lambda w: np.zeros(w.shape[:-1], int))
  for index in range(len(source)):
    raw = source[index]
    if raw["task"] == 1:
      builder.build_qa(raw, raw["question"], raw["answer"])
    else:
      builder.build_drive(raw)
  assert not builder.truncations


@pytest.mark.parametrize("cap", [1, 2])
def test_questions_per_keyframe_cap(world, cap):
  import collections

  from mvlad_jax.data.pipeline import PreparedSource

  _, out = world
  records = [json.loads(line) for line in (out / "train.jsonl").read_text().splitlines()]
  questions = [json.loads(line) for line in (out / "train.qa.jsonl").read_text().splitlines()]
  per_keyframe = collections.Counter(q["keyframe_row"] for q in questions if min(records[q["keyframe_row"]]
                                                                                  ["future_valid"]))
  assert max(per_keyframe.values()) > cap  # the world asks several questions per keyframe
  source = PreparedSource(out, "train", stage=2, max_qa_per_keyframe=cap)
  qa_items = source.items[source.items[:, 0] == 1, 1]
  assert len(qa_items) == sum(min(n, cap) for n in per_keyframe.values())
  kept = collections.Counter(questions[q]["keyframe_row"] for q in qa_items)
  assert kept == collections.Counter({k: min(n, cap) for k, n in per_keyframe.items()})
  first = {}
  for index, q in enumerate(questions):
    first.setdefault(q["keyframe_row"], []).append(index)
  assert all(set(qa_items[[questions[q]["keyframe_row"] == k for q in qa_items]]) == set(first[k][:cap])
             for k in kept)
