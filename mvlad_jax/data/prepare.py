"""`mvlad data prepare`: nuScenes keyframes (+ Nu-X, nuScenes-QA joined by sample token) -> a prepared split.

Output in DIR (each file written atomically):
  SPLIT.jsonl         one JSON object per keyframe (nuscenes.extract's record, plus has_nux / narration / reasoning)
  SPLIT.store/        keyframe columns for training (store.py): future_waypoints, future_valid, past_waypoints,
                      past_valid, ego_state [speed, acceleration, yaw rate], command, timestamp, boxes, box_valid,
                      box_class, has_nux; texts sample_token, scene_name, camera_<CHANNEL> (path relative to the
                      nuScenes root, which info.nuscenes_root records), narration, reasoning
  SPLIT.qa.jsonl, SPLIT.qa.store/   when QA is given: one row per matched question (keyframe_row into SPLIT.store)
  SPLIT.summary.json  counts: keyframes, skips by reason, notes, incomplete ego states by kind (ego_incomplete),
                      Nu-X / QA matched and unmatched
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from mvlad_jax.data import nuscenes as nus
from mvlad_jax.data import nux, qa
from mvlad_jax.data.boxes import BoxOptions
from mvlad_jax.data.store import Store, write_store
from mvlad_jax.errors import DataError
from mvlad_jax.fileio import atomic_write_json, atomic_write_text


def _jsonl(rows: list[dict]) -> str:
  return "".join(json.dumps(row, separators=(",", ":")) + "\n" for row in rows)


def ego_incomplete(records: list[dict], past_steps: int) -> dict[str, int]:
  """Keyframes whose ego state the model sees only in part, by kind (a keyframe may count under several):
  no_can_bus (speed / acceleration / yaw rate from ego-pose differences, not the CAN bus), no_ego_state (neither:
  the state is unknown), no_acceleration (unknown: fewer than 3 usable poses), short_past (fewer than ``past_steps``
  valid past poses: the scene started less than past_steps keyframes ago). The ego encoder's validity mask marks the
  unknown values (NaN in the store) and the missing past poses (data/sequences.py)."""
  return {"no_can_bus": sum(r["ego_state_source"] != "can_bus" for r in records),
          "no_ego_state": sum(r["ego_state_source"] == "unavailable" for r in records),
          "no_acceleration": sum(r["ego_acceleration"] is None for r in records),
          "short_past": sum(sum(r["past_valid"]) < past_steps for r in records)}


def extract_options(config, check_images: bool = True) -> nus.ExtractOptions:
  """What a config asks of the extraction: its data section's past / future steps and boxes, its vision cameras."""
  return nus.ExtractOptions(past_steps=config.data.past_steps, future_steps=config.data.future_steps,
                            cameras=tuple(config.vision.cameras), boxes=BoxOptions(max_boxes=config.data.max_boxes),
                            check_images=check_images)


def prepare(nuscenes_root: str | Path, version: str, split: str, out_dir: str | Path,
            options: nus.ExtractOptions = nus.ExtractOptions(), nux_dir: Optional[str | Path] = None,
            qa_dir: Optional[str | Path] = None, progress: bool = False) -> dict:
  """Prepares one split; returns the summary (also written to SPLIT.summary.json)."""
  root = Path(nuscenes_root).resolve()
  out_dir = Path(out_dir)
  nusc = nus.open_nuscenes(root, version)
  scene_names = nus.split_scene_names(nusc, split)
  extraction = nus.extract(nusc, scene_names, options, progress=progress)
  records = extraction.records
  if not records:
    raise DataError(f"split {split!r} of {root / version}: no usable keyframe (skips: {dict(extraction.skips)})")
  row_of_token = {r["sample_token"]: n for n, r in enumerate(records)}
  summary = {"nuscenes_root": str(root), "version": version, "split": split, "scenes": len(scene_names),
             "keyframes": len(records), "full_future": int(sum(min(r["future_valid"]) for r in records)),
             "skips": dict(extraction.skips), "notes": dict(extraction.notes),
             "ego_incomplete": ego_incomplete(records, options.past_steps)}

  path = nux.split_file(nux_dir, "Nu_X_{}.json", split) if nux_dir else None
  entries = nux.load_nux(path) if nux_dir else {}
  for record in records:
    record["has_nux"] = record["sample_token"] in entries
    if record["has_nux"]:
      record["narration"], record["reasoning"] = entries[record["sample_token"]]
  has_nux = np.array([r["has_nux"] for r in records], bool)
  matched = int(has_nux.sum())
  if entries and not matched:
    raise DataError(f"{path}: none of its {len(entries)} sample tokens is a keyframe of split {split!r} "
                    f"(is it the file of another split or dataset?)")
  if nux_dir:
    summary["nux"] = {"file": str(path), "entries": len(entries), "matched": matched,
                      "unmatched_entries": len(entries) - matched, "keyframes_without_nux": len(records) - matched}

  questions: list[qa.Question] = []
  if qa_dir:
    path = nux.split_file(qa_dir, "NuScenes_{}_questions.json", split)
    loaded = qa.load_questions(path)
    questions = [q for q in loaded if q.sample_token in row_of_token]
    if loaded and not questions:
      raise DataError(f"{path}: none of its {len(loaded)} questions is about a keyframe of split {split!r} "
                      f"(is it the file of another split or dataset?)")
    vocabulary = qa.load_answer_vocabulary(qa_dir)
    summary["qa"] = {"file": str(path), "questions": len(loaded), "matched": len(questions),
                     "unmatched_questions": len(loaded) - len(questions),
                     "out_of_vocabulary_answers": None if vocabulary is None else sum(
                         qa.normalize_answer(q.answer) not in set(vocabulary) for q in questions)}

  info = {"nuscenes_root": str(root), "version": version, "split": split, "cameras": list(options.cameras),
          "past_steps": options.past_steps, "future_steps": options.future_steps,
          "max_boxes": options.boxes.max_boxes, "bev_range": options.boxes.bev_range}
  texts = {key: [r.get(key, "") for r in records] for key in ("sample_token", "scene_name", "narration", "reasoning")}
  texts |= {f"camera_{channel}": [r["cameras"][channel] for r in records] for channel in options.cameras}
  write_store(out_dir / f"{split}.store", {**extraction.arrays, "has_nux": has_nux}, texts, info)
  atomic_write_text(out_dir / f"{split}.jsonl", _jsonl(records))
  if qa_dir:
    rows = [{"sample_token": q.sample_token, "keyframe_row": row_of_token[q.sample_token], "question": q.question,
             "answer": q.answer, "num_hop": q.num_hop, "template_type": q.template_type} for q in questions]
    write_store(out_dir / f"{split}.qa.store",
                {key: np.asarray([r[key] for r in rows], np.int32) for key in ("keyframe_row", "num_hop")},
                {key: [r[key] for r in rows] for key in ("question", "answer", "template_type")}, info)
    atomic_write_text(out_dir / f"{split}.qa.jsonl", _jsonl(rows))
  atomic_write_json(out_dir / f"{split}.summary.json", summary)
  return summary


def full_futures(prepared_dir: str | Path, split: str) -> np.ndarray:
  """The split's future trajectories with every step valid, float32 [M, T, 2] (what codebooks are fitted on)."""
  store = Store(Path(prepared_dir) / f"{split}.store")
  future, valid = store.column("future_waypoints"), store.column("future_valid")
  return np.asarray(future[valid.min(axis=1) > 0], np.float32)


def format_summary(summary: dict) -> str:
  """A few lines for the terminal: what was written and every counted skip."""
  lines = [f"{summary['split']}: {summary['keyframes']} keyframes from {summary['scenes']} scenes "
           f"({summary['full_future']} with all future steps valid)"]
  incomplete = {k: v for k, v in summary.get("ego_incomplete", {}).items() if v}
  for label, counts in (("skipped", summary["skips"]), ("notes", summary["notes"]),
                        ("incomplete ego state", incomplete)):
    if counts:
      lines.append(f"{label}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
  for key in ("nux", "qa"):
    if key in summary:
      lines.append(f"{key}: " + ", ".join(f"{k} {v}" for k, v in summary[key].items() if k != "file"))
  return "\n".join(lines)
