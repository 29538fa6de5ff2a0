"""The grain input pipeline: prepared split -> per-process batches of fixed-shape numpy arrays.

  MapDataset.source(PreparedSource).shuffle(seed).repeat()[process_index::process_count]
    .map(SampleTransform).batch(global_batch // process_count, drop_remainder=True)   (training)
  MapDataset.source(PreparedSource)[process_index::process_count] padded to whole batches, .map(...).batch(...)  (eval)
then .to_iter_dataset() and, with data.num_workers > 0, .mp_prefetch(workers). Image decode + resize happen in the
transform, so in the workers; action codes are computed once for the whole split in the main process
(PreparedSource.encode_actions), so workers never run the codebook's JAX code. The iterator's state (``iterator_state`` / ``restore_iterator``) is JSON bytes: saved
with the model checkpoint, it resumes with exactly the next batches.

Which samples (PreparedSource, counted in ``excluded``):
- stage 1: drive samples (task 0) of keyframes with all future steps valid (data.require_full_future);
- stage 2: drive samples of those keyframes that have Nu-X text, plus (data.use_qa) one QA sample (task 1) per
  matched question whose keyframe qualifies (at most data.max_qa_per_keyframe per keyframe in training, if > 0);
- in training, data.oversample_hard more drive samples of each of the quarter of those keyframes that constant
  velocity plans worst (``hard_keyframes``; counted as ``hard_repeats``).
With require_full_future=False (evaluation) every keyframe is kept; invalid future steps hold the mask token.
Batch fields: sequences.py's token_ids and masks, task, images uint8 [cameras, S, S, 3] (data.use_images),
future_waypoints, future_valid, past_waypoints, past_valid, ego_speed, ego_state [speed, accel, yaw rate], command,
sample_index (row of SPLIT.jsonl), qa_index (-1 for drive samples), is_padding (eval padding rows), and with
with_boxes gt_boxes [1 + future_steps, max_boxes, 5], gt_box_valid.
"""

from __future__ import annotations

import collections
import json
from pathlib import Path
from typing import Any, Optional

import numpy as np

from mvlad_jax.data import nux, qa
from mvlad_jax.data.images import load_image
from mvlad_jax.data.sequences import TASK_DRIVE, TASK_QA, CodebookEncoder, SequenceBuilder, instruction_text
from mvlad_jax.data.store import Store
from mvlad_jax.data.tokenizer import load_tokenizer
from mvlad_jax.errors import ConfigError, DataError
from mvlad_jax.layout import SequenceLayout


class PreparedSource:
  """Random access over the samples of a prepared split (a grain RandomAccessDataSource)."""

  def __init__(self, prepared_dir: str | Path, split: str, *, stage: int, require_full_future: bool = True,
               use_qa: bool = True, max_qa_per_keyframe: int = 0, oversample_hard: int = 0):
    self.prepared_dir, self.split, self.stage = Path(prepared_dir), split, stage
    self.require_full_future, self.use_qa, self.max_qa_per_keyframe = require_full_future, use_qa, max_qa_per_keyframe
    self.oversample_hard = oversample_hard
    self.store = Store(self.prepared_dir / f"{split}.store")
    qa_path = self.prepared_dir / f"{split}.qa.store"
    self.qa_store = Store(qa_path) if stage == 2 and use_qa and qa_path.is_dir() else None
    self.excluded: collections.Counter = collections.Counter()
    full = self.store.column("future_valid").min(axis=1) > 0  # bool [keyframes]
    keep = full if require_full_future else np.ones(len(self.store), bool)
    self.excluded["partial_future"] = int((~keep).sum())
    drive = keep.copy()
    if stage == 2:
      has_nux = self.store.column("has_nux")
      self.excluded["no_nux_text"] = int((keep & ~has_nux).sum())
      drive &= has_nux
    items = [np.stack([np.full(int(drive.sum()), TASK_DRIVE), np.flatnonzero(drive)], axis=1)]
    self.hard_repeats = 0
    if oversample_hard > 0 and drive.any():
      hard = np.repeat(hard_keyframes(self.store, np.flatnonzero(drive)), oversample_hard)
      items.append(np.stack([np.full(len(hard), TASK_DRIVE), hard], axis=1))
      self.hard_repeats = len(hard)
    if self.qa_store is not None and len(self.qa_store):
      keyframe_rows = np.asarray(self.qa_store.column("keyframe_row"))
      qa_keep = keep[keyframe_rows]
      self.excluded["qa_partial_future"] = int((~qa_keep).sum())
      if max_qa_per_keyframe > 0:  # the first questions of each keyframe, in file order
        order = np.argsort(keyframe_rows, kind="stable")
        starts = np.searchsorted(keyframe_rows[order], keyframe_rows[order], side="left")
        rank = np.empty(len(order), np.int64)
        rank[order] = np.arange(len(order)) - starts
        self.excluded["qa_over_cap"] = int((qa_keep & (rank >= max_qa_per_keyframe)).sum())
        qa_keep &= rank < max_qa_per_keyframe
      items.append(np.stack([np.full(int(qa_keep.sum()), TASK_QA), np.flatnonzero(qa_keep)], axis=1))
    self.items = np.concatenate(items).astype(np.int64)  # [samples, (task, row)]
    self.action_codes: Optional[np.ndarray] = None  # int [keyframes, N_a], set by encode_actions
    if not len(self.items):
      raise DataError(f"{self.prepared_dir}/{split}: no sample qualifies for stage {stage} ({dict(self.excluded)})")

  def encode_actions(self, encoder) -> None:
    """Encodes every keyframe's future once, here in the main process (the codebook's encoder may run JAX, which
    data workers must not touch: on an accelerator host they would claim the device)."""
    self.action_codes = np.asarray(encoder(np.asarray(self.store.column("future_waypoints"), np.float32)))

  def __len__(self) -> int:
    return len(self.items)

  def __getitem__(self, index: int) -> dict[str, Any]:
    task, row = (int(v) for v in self.items[index])
    if task == TASK_QA:
      question = self.qa_store[row]
      sample = self.store[int(question["keyframe_row"])]
      sample.update(task=TASK_QA, qa_index=row, question=question["question"], answer=question["answer"],
                    sample_index=int(question["keyframe_row"]))
    else:
      sample = self.store[row]
      sample.update(task=TASK_DRIVE, qa_index=-1, sample_index=row)
    if self.action_codes is not None:
      sample["action_codes"] = self.action_codes[sample["sample_index"]]
    return sample

  def __repr__(self) -> str:  # grain checks it on restore: stable across runs for the same data
    hard = f"oversample_hard={self.oversample_hard}, " if self.oversample_hard else ""
    return (f"PreparedSource(dir={str(self.prepared_dir)!r}, split={self.split!r}, stage={self.stage}, "
            f"require_full_future={self.require_full_future}, use_qa={self.use_qa}, "
            f"max_qa_per_keyframe={self.max_qa_per_keyframe}, {hard}samples={len(self.items)})")


HARD_SHARE = 0.25  # data.oversample_hard repeats this share of the drive keyframes


def hard_keyframes(store: Store, rows: np.ndarray) -> np.ndarray:
  """The rows (of ``rows``) whose future constant velocity misses most at the last step: the HARD_SHARE of them with
  the largest |future[-1] - T * v|, v the last 0.5 s past step (ego frame: the current position is the origin, the
  last past waypoint one step behind), T the future steps. Starts, stops, turns and the reactions to lights and
  pedestrians: the frames behaviour cloning under-weights (beyond the paper; data.oversample_hard)."""
  past = np.asarray(store.column("past_waypoints"), np.float64)[rows]  # [n, P, 2], oldest first
  future = np.asarray(store.column("future_waypoints"), np.float64)[rows]  # [n, T, 2]
  miss = np.linalg.norm(future[:, -1] + future.shape[1] * past[:, -1], axis=-1)
  count = int(np.ceil(HARD_SHARE * len(rows)))
  return np.sort(rows[np.argsort(-miss, kind="stable")[:count]])


class _ShardPadSource:
  """One process's strided shard of a source, padded with is_padding rows to whole batches. Every process gets the
  same number of batches (the largest shard's), so multi-host evaluation steps stay in lockstep."""

  def __init__(self, source: PreparedSource, process_index: int, process_count: int, multiple: int):
    self.source = source
    self.indices = np.arange(process_index, len(source), process_count)
    largest_shard = -(-len(source) // process_count)
    self.length = -(-largest_shard // multiple) * multiple
    self.process_index, self.process_count = process_index, process_count

  def __len__(self) -> int:
    return self.length

  def __getitem__(self, index: int) -> dict[str, Any]:
    real = index < len(self.indices)
    # Padding repeats the shard's last sample (or the source's first, for a shard with none).
    sample = self.source[int(self.indices[index] if real else self.indices[-1] if len(self.indices) else 0)]
    sample["is_padding"] = not real
    return sample

  def __repr__(self) -> str:
    return f"_ShardPadSource({self.source!r}, {self.process_index}/{self.process_count}, length={self.length})"


class SampleTransform:
  """Raw store row -> fixed-shape numpy sample (grain map transform; runs in the data workers)."""

  def __init__(self, builder: SequenceBuilder, nuscenes_root: str | Path, cameras: tuple[str, ...],
               image_size: int, use_images: bool, with_boxes: bool = False, skip_bad_images: bool = False,
               image_cache_bytes: int = 0):
    self.builder, self.nuscenes_root = builder, Path(nuscenes_root)
    self.cameras, self.image_size, self.use_images, self.with_boxes = tuple(cameras), image_size, use_images, with_boxes
    # Evaluation only: a sample with an unreadable image becomes a padding row flagged skipped_bad_image (counted).
    self.skip_bad_images = skip_bad_images
    # Decoded images kept for the next epoch, up to this many bytes (the vision warm-up's many epochs of a small
    # world); the same arrays as decoding again. 0 = none. grain's read threads may decode one image twice before
    # either caches it (harmless; the byte count then errs high).
    self.image_cache_bytes, self._images, self._cached_bytes = image_cache_bytes, {}, 0

  def _image(self, relative: str) -> np.ndarray:
    """The image at a camera path from the store, refused (DataError) when the path would leave the nuScenes root."""
    image = self._images.get(relative)
    if image is None:
      if Path(relative).is_absolute() or ".." in Path(relative).parts:
        raise DataError(f"image path {relative!r} in the prepared store leaves the nuScenes root {self.nuscenes_root}")
      image = load_image(self.nuscenes_root / relative, self.image_size)
      if self._cached_bytes + image.nbytes <= self.image_cache_bytes:
        image.setflags(write=False)
        self._images[relative] = image
        self._cached_bytes += image.nbytes
    return image

  def map(self, raw: dict[str, Any]) -> dict[str, np.ndarray]:
    sample = (self.builder.build_qa(raw, raw["question"], raw["answer"]) if raw["task"] == TASK_QA
              else self.builder.build_drive(raw))
    skipped = False
    if self.use_images:
      try:
        sample["images"] = np.stack([self._image(raw[f"camera_{c}"]) for c in self.cameras])  # uint8 [cams, S, S, 3]
      except DataError:
        if not self.skip_bad_images:
          raise
        skipped = not raw.get("is_padding", False)
        sample["images"] = np.zeros((len(self.cameras), self.image_size, self.image_size, 3), np.uint8)
    state = np.asarray(raw["ego_state"], np.float32)
    sample.update(
        future_waypoints=np.asarray(raw["future_waypoints"], np.float32),
        future_valid=np.asarray(raw["future_valid"], np.int32),
        past_waypoints=np.asarray(raw["past_waypoints"], np.float32),
        past_valid=np.asarray(raw["past_valid"], np.int32), ego_speed=state[0], ego_state=state,
        command=np.int32(raw["command"]), sample_index=np.int32(raw["sample_index"]),
        **{key: np.asarray(raw[key]) for key in ("route_points", "route_valid") if key in raw},
        qa_index=np.int32(raw["qa_index"]), is_padding=np.bool_(raw.get("is_padding", False) or skipped),
        skipped_bad_image=np.bool_(skipped))
    if self.with_boxes:
      sample["gt_boxes"] = np.asarray(raw["boxes"], np.float32)
      sample["gt_box_valid"] = np.asarray(raw["box_valid"], bool)
    return sample


def builder_from_config(config) -> SequenceBuilder:
  """The SequenceBuilder of a config: its tokenizer folder and its action codebook."""
  from mvlad_jax.actions.codebook import load_codebook

  if not config.data.tokenizer_dir:
    raise ConfigError("data.tokenizer_dir is not set (a local Hugging Face tokenizer folder)")
  if not config.action.codebook_path:
    raise ConfigError("action.codebook_path is not set (CODEBOOK.npz from `mvlad codebook build`)")
  codebook = load_codebook(config.action.codebook_path)
  if len(codebook.centroids) != config.action.num_codes:
    raise DataError(f"{config.action.codebook_path}: {len(codebook.centroids)} codes, but config "
                    f"action.num_codes is {config.action.num_codes}")
  return SequenceBuilder(load_tokenizer(config.data.tokenizer_dir, config.model), SequenceLayout.from_config(config),
                         CodebookEncoder(codebook))


def source_from_config(config, split: str, *, train: bool) -> PreparedSource:
  """The samples of ``split`` that ``config`` reads in training (``train``) or in evaluation, where every keyframe is
  kept once: the one mapping of the data keys to a PreparedSource (make_dataset; train.loop.train_source counts it)."""
  data = config.data
  return PreparedSource(data.prepared_dir, split, stage=config.train.stage,
                        require_full_future=data.require_full_future if train else False, use_qa=data.use_qa,
                        max_qa_per_keyframe=data.max_qa_per_keyframe if train else 0,
                        oversample_hard=data.oversample_hard if train else 0)


def make_dataset(config, split: str, builder: SequenceBuilder, *, train: bool, process_index: Optional[int] = None,
                 process_count: Optional[int] = None, with_boxes: bool = False, batch_size: Optional[int] = None,
                 skip_bad_images: bool = False, image_cache_bytes: int = 0):
  """The grain IterDataset of per-process batches (see the module docstring)."""
  import grain
  import jax

  process_index = jax.process_index() if process_index is None else process_index
  process_count = jax.process_count() if process_count is None else process_count
  global_batch = batch_size or (config.train.global_batch_size if train else config.decode.batch_size)
  if global_batch % process_count:
    raise ConfigError(f"batch size {global_batch} is not divisible by the {process_count} processes")
  per_process = global_batch // process_count
  data = config.data
  source = source_from_config(config, split, train=train)
  source.encode_actions(builder.encode_actions)
  transform = SampleTransform(builder, source.store.info["nuscenes_root"], tuple(config.vision.cameras),
                              data.image_size, data.use_images and config.vision.enabled, with_boxes,
                              skip_bad_images=skip_bad_images and not train, image_cache_bytes=image_cache_bytes)
  info = source.store.info
  for key, want in (("past_steps", data.past_steps), ("future_steps", config.action.num_waypoints)):
    if info.get(key) != want:
      raise DataError(f"{data.prepared_dir}/{split}.store was prepared with {key}={info.get(key)}, but the config "
                      f"needs {want} (re-run `mvlad data prepare --config ...`)")
  missing = [c for c in transform.cameras if f"camera_{c}" not in source.store.text_names]
  if missing:
    raise DataError(f"{data.prepared_dir}/{split}.store lacks cameras {missing} that config.vision.cameras names")
  if train:
    dataset = grain.MapDataset.source(source).shuffle(seed=data.shuffle_seed).repeat(None)
    dataset = dataset[process_index::process_count]
  else:
    dataset = grain.MapDataset.source(_ShardPadSource(source, process_index, process_count, per_process))
  dataset = dataset.map(transform.map).batch(per_process, drop_remainder=train)
  iterable = dataset.to_iter_dataset(grain.ReadOptions(num_threads=2, prefetch_buffer_size=max(1, data.prefetch)))
  if data.num_workers > 0:
    from absl import flags
    if not flags.FLAGS.is_parsed():  # grain's worker start-up reads absl flags; a CLI run never parsed them
      flags.FLAGS.mark_as_parsed()
    iterable = iterable.mp_prefetch(grain.MultiprocessingOptions(num_workers=data.num_workers))
  return iterable


def iterator_state(iterator) -> bytes:
  """The iterator's position as JSON bytes, to save next to the model checkpoint."""
  return json.dumps(iterator.get_state(), sort_keys=True).encode("utf-8")


def restore_iterator(iterator, state: bytes) -> None:
  """Moves a fresh iterator of the same pipeline to a saved position (the next batches are the same)."""
  try:
    iterator.set_state(json.loads(state.decode("utf-8")))
  except (json.JSONDecodeError, UnicodeDecodeError) as e:
    raise DataError(f"data iterator state is not valid JSON ({e})") from None


def corpus_from_prepared(prepared_dir: str | Path, split: str) -> list[str]:
  """Every text a prepared split puts into sequences (instructions, Nu-X targets, questions, answers): the corpus to
  train an in-process tokenizer on (tokenizer.train_tokenizer) for a dataset without LLaDA's tokenizer."""
  store = Store(Path(prepared_dir) / f"{split}.store")
  state, command = store.column("ego_state"), store.column("command")
  past, past_valid, has_nux = store.column("past_waypoints"), store.column("past_valid"), store.column("has_nux")
  texts = []
  for row in range(len(store)):
    texts.append(instruction_text(int(command[row]), *map(float, state[row]), past[row], past_valid[row]))
    if has_nux[row]:
      texts.append(nux.target_text(store.text("narration", row), store.text("reasoning", row)))
  qa_path = Path(prepared_dir) / f"{split}.qa.store"
  if qa_path.is_dir():
    questions = Store(qa_path)
    for row in range(len(questions)):
      texts.append(qa.question_text(questions.text("question", row)))
      texts.append(qa.normalize_answer(questions.text("answer", row)))
  return texts
