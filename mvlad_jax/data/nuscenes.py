"""Keyframe extraction from a nuScenes-format dataset through the official nuscenes-devkit ``NuScenes`` class.

Conventions (../shared/reference/eval-conventions.md):
- The ego pose of a keyframe is the ego_pose of its LIDAR_TOP sample_data. Past and future points are the translations
  of the neighbouring keyframes' ego poses expressed in the current ego frame (full 3-D inverse rotation; x forward,
  y left, metres). Past points are oldest first and exclude the current position (the origin).
- Validity: a future (past) step is valid while the keyframe exists in the scene and its pose and every nearer one is
  finite; a scene shorter than the horizon gives zero-valid tail steps, never padded positions that look real.
- Command, VAD's rule (vad_nuscenes_converter): the last valid future point's lateral offset; in VAD's LiDAR axes
  (x right) >= 2 m is "right", <= -2 m "left", else "straight". In our ego axes (y left): y <= -2 right, y >= 2 left.
  No valid future step: "straight". Ids: 0 left, 1 right, 2 straight.
- Ego state (causal, never from the future unless the scene offers no past): CAN bus `pose` messages when ROOT/can_bus
  has the scene (last message at or before the keyframe: |vel_xy|, accel_x, rotation_rate_z); otherwise backward
  differences of the keyframe ego poses (speed from t-1 -> t, acceleration from the two last speeds, yaw rate from
  t-1 -> t). The first keyframes of a scene use forward differences; `ego_state_source` in the index says which.
  A value the poses cannot give is unknown, never a made-up 0 that reads as "standing still": NaN in the store's
  ego_state column (null in the index), so the ego encoder's validity mask, the instruction text ("unknown") and the
  constant-velocity extrapolations see it as missing: acceleration with fewer than 3 usable poses, all three with
  neither CAN bus nor a neighbouring pose (source "unavailable").
- Route (data/route.py; beyond nuScenes): where ROOT/VERSION/route.json has the scene, the points 5-40 m along its
  route from the keyframe's pose, in the ego frame (planar yaw); otherwise all invalid, counted as ``no_route``.
- Splits: official versions (v1.0-trainval/-test/-mini) use nuscenes.utils.splits (intersected with the scenes the
  version holds, so `--version v1.0-mini --split val` is mini_val). Any other version declares its splits in
  ROOT/VERSION/splits.json = {"train": [scene names], "val": [...], ...}.
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import math
from pathlib import Path
from typing import Optional

import numpy as np

from mvlad_jax.data.boxes import BoxOptions, boxes_in_ego_frame
from mvlad_jax.data.images import NUSCENES_CAMERAS
from mvlad_jax.data.route import no_route, read_routes, route_ahead
from mvlad_jax.errors import DataError
from mvlad_jax.fileio import read_json

OFFICIAL_VERSIONS = ("v1.0-trainval", "v1.0-test", "v1.0-mini")
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log", "scene",
          "sample", "sample_data", "sample_annotation", "map")
COMMANDS = ("left", "right", "straight")
COMMAND_THRESHOLD_M = 2.0


@dataclasses.dataclass(frozen=True)
class ExtractOptions:
  past_steps: int = 4
  future_steps: int = 6
  cameras: tuple[str, ...] = NUSCENES_CAMERAS
  boxes: BoxOptions = BoxOptions()
  check_images: bool = True


@dataclasses.dataclass
class Extraction:
  """Per-keyframe index records (JSON-ready), stacked numeric arrays, and the counted skips / notes."""

  records: list[dict]
  arrays: dict[str, np.ndarray]
  skips: collections.Counter
  notes: collections.Counter


# (table, field, table the field's token must name): what extraction follows.
REFERENCES = (("sample_data", "ego_pose_token", "ego_pose"), ("sample_data", "calibrated_sensor_token",
              "calibrated_sensor"), ("sample_data", "sample_token", "sample"), ("sample", "scene_token", "scene"),
              ("calibrated_sensor", "sensor_token", "sensor"), ("sample_annotation", "sample_token", "sample"),
              ("sample_annotation", "instance_token", "instance"), ("scene", "log_token", "log"))


def check_tables(nusc, table_root: Path) -> None:
  """A token naming no row (dangling) or a rotation that is not a unit quaternion: a DataError naming the table and
  the row. (A NaN pose is not an error: extraction skips and counts the keyframes it touches.)"""
  for table, field, target in REFERENCES:
    known = nusc._token2ind[target]
    for row in getattr(nusc, table):
      if row[field] not in known:
        raise DataError(f"{table_root / f'{table}.json'}: row {row['token']}: {field} {row[field]!r} names no "
                        f"{target} row (dangling token)")
  for row in nusc.sample_data:  # paths in a data file are followed only inside the data root
    name = str(row.get("filename", ""))
    if Path(name).is_absolute() or ".." in Path(name).parts:
      raise DataError(f"{table_root / 'sample_data.json'}: row {row['token']}: filename {name!r} leaves the "
                      "nuScenes root (absolute or with '..')")
  for table in ("calibrated_sensor", "ego_pose"):
    for row in getattr(nusc, table):
      q = np.asarray(row["rotation"], np.float64)
      if q.shape != (4,):
        raise DataError(f"{table_root / f'{table}.json'}: row {row['token']}: rotation is not 4 numbers")
      norm = float(np.linalg.norm(q))
      if np.isfinite(norm) and abs(norm - 1.0) > 1e-3:
        raise DataError(f"{table_root / f'{table}.json'}: row {row['token']}: rotation {q.tolist()} is not a unit "
                        f"quaternion (norm {norm:.4f})")


def open_nuscenes(root: str | Path, version: str):
  """The devkit's NuScenes over ROOT/VERSION; a missing or malformed table is a DataError naming its file."""
  from nuscenes.nuscenes import NuScenes

  table_root = Path(root) / version
  if not table_root.is_dir():
    raise DataError(f"nuScenes version folder not found: {table_root}")
  for table in TABLES:
    if not (table_root / f"{table}.json").is_file():
      raise DataError(f"nuScenes table missing: {table_root / f'{table}.json'}")

  class CheckedNuScenes(NuScenes):
    def __load_table__(self, table_name):  # the devkit would raise a bare JSONDecodeError without the file name
      path = table_root / f"{table_name}.json"
      table = read_json(path, "nuScenes table")
      if not isinstance(table, list):
        raise DataError(f"{path}: expected a JSON list of records, got {type(table).__name__}")
      return table

  try:
    nusc = CheckedNuScenes(version=version, dataroot=str(root), verbose=False)
    check_tables(nusc, table_root)
    return nusc
  except (KeyError, AssertionError, TypeError, IndexError) as e:
    raise DataError(f"{table_root}: inconsistent nuScenes tables ({type(e).__name__}: {e})") from None
  except Exception as e:  # the devkit raises bare Exception for e.g. a map table without log_tokens
    if isinstance(e, DataError):
      raise
    raise DataError(f"{table_root}: cannot load with nuscenes-devkit ({e})") from None


def split_scene_names(nusc, split: str) -> list[str]:
  """Scene names of ``split``: official splits for official versions, ROOT/VERSION/splits.json otherwise."""
  present = {scene["name"] for scene in nusc.scene}
  if nusc.version in OFFICIAL_VERSIONS:
    from nuscenes.utils.splits import create_splits_scenes
    splits = create_splits_scenes()
    source = "nuscenes.utils.splits"
  else:
    path = Path(nusc.dataroot) / nusc.version / "splits.json"
    source = str(path)
    splits = read_json(path, missing=f"version {nusc.version} is not official and declares no splits: {path} missing")
    if not isinstance(splits, dict) or not all(isinstance(v, list) for v in splits.values()):
      raise DataError(f"{path}: expected {{split name: [scene names]}}")
  if split not in splits:
    raise DataError(f"unknown split {split!r} (known in {source}: {', '.join(sorted(splits))})")
  names = list(splits[split])
  if nusc.version in OFFICIAL_VERSIONS:
    names = [n for n in names if n in present]
  else:
    missing = [n for n in names if n not in present]
    if missing:
      raise DataError(f"{source}: split {split!r} names scenes not in scene.json: {', '.join(missing[:5])}")
  if not names:
    raise DataError(f"split {split!r} has no scenes in {nusc.version}")
  return names


def _yaw(quaternion) -> float:
  return float(quaternion.yaw_pitch_roll[0])


def _keyframe_pose(nusc, sample: dict):
  """(translation float64 [3], pyquaternion.Quaternion) of the LIDAR_TOP ego pose, or None if missing / not finite."""
  from pyquaternion import Quaternion

  lidar_token = sample["data"].get("LIDAR_TOP")
  if lidar_token is None:
    return None
  pose = nusc.get("ego_pose", nusc.get("sample_data", lidar_token)["ego_pose_token"])
  translation = np.asarray(pose["translation"], np.float64)
  rotation = np.asarray(pose["rotation"], np.float64)
  # A rotation of another shape or off the unit norm never gets here: open_nuscenes' check_tables refuses it.
  if translation.shape != (3,) or not (np.all(np.isfinite(translation)) and np.all(np.isfinite(rotation))):
    return None
  return translation, Quaternion(rotation).normalised


def global_to_ego(points: np.ndarray, translation: np.ndarray, rotation) -> np.ndarray:
  """Global points float64 [n, 3] -> the ego frame of (translation, rotation): R^T (p - t)."""
  return (points - translation) @ rotation.rotation_matrix


def command_of(future: np.ndarray, valid: np.ndarray) -> int:
  """VAD's command from the last valid future point (ego axes, y left); 0 left, 1 right, 2 straight."""
  valid_steps = np.flatnonzero(valid)
  if valid_steps.size == 0:
    return 2
  lateral = float(future[valid_steps[-1], 1])
  if lateral <= -COMMAND_THRESHOLD_M:
    return 1
  if lateral >= COMMAND_THRESHOLD_M:
    return 0
  return 2


def _can_state(can_bus, scene_name: str, timestamp: int, cache: dict) -> Optional[tuple[float, float, float]]:
  if can_bus is None:
    return None
  if scene_name not in cache:
    try:
      messages = sorted(can_bus.get_messages(scene_name, "pose", print_warnings=False) or [],
                        key=lambda m: m["utime"])
    except Exception:  # blacklisted scenes raise a bare Exception; odd names an AssertionError; both mean "no CAN"
      messages = []
    cache[scene_name] = ([m["utime"] for m in messages], messages)
  times, messages = cache[scene_name]
  last = bisect.bisect_right(times, timestamp) - 1  # the last message at or before the keyframe
  if last < 0:
    return None
  m = messages[last]
  values = (math.hypot(m["vel"][0], m["vel"][1]), float(m["accel"][0]), float(m["rotation_rate"][2]))
  return values if all(math.isfinite(v) for v in values) else None


def pose_state(poses: list, times: np.ndarray, i: int) -> tuple[tuple[float, float, float], str]:
  """(speed, acceleration, yaw rate) at keyframe i by backward differences, forward where the past is missing;
  NaN where unknown (acceleration from fewer than 3 usable poses; all three without a neighbouring pose)."""
  def speed_between(a: int, b: int) -> float:
    return float(np.linalg.norm(poses[b][0][:2] - poses[a][0][:2]) / (times[b] - times[a]))

  def usable(j: int) -> bool:
    return 0 <= j < len(poses) and poses[j] is not None

  if not (usable(i - 1) or usable(i + 1)):
    return (math.nan, math.nan, math.nan), "unavailable"
  a, b = (i - 1, i) if usable(i - 1) else (i, i + 1)  # the interval the speed and yaw rate are taken over
  speed = speed_between(a, b)
  yaw_rate = math.remainder(_yaw(poses[b][1]) - _yaw(poses[a][1]), 2 * math.pi) / (times[b] - times[a])
  # The acceleration from the interval before [a, b], else the one after. Each difference speed sits mid-interval,
  # so two of them are (t[b] - t[a]) / 2 apart.
  if usable(a - 1):
    accel = (speed - speed_between(a - 1, a)) / ((times[b] - times[a - 1]) / 2)
  else:
    accel = (speed_between(b, b + 1) - speed) / ((times[b + 1] - times[a]) / 2) if usable(b + 1) else math.nan
  return (speed, accel, yaw_rate), "ego_pose" if usable(a - 1) else "ego_pose_forward"


def _known(value: float, digits: int) -> Optional[float]:
  """An index value: rounded, or None (JSON null) when unknown (NaN)."""
  return round(value, digits) if math.isfinite(value) else None


def extract(nusc, scene_names: list[str], options: ExtractOptions = ExtractOptions(), progress: bool = False
            ) -> Extraction:
  """Extracts every keyframe of ``scene_names`` (in split order, then time order)."""
  from tqdm import tqdm

  root = Path(nusc.dataroot)
  scenes_by_name = {scene["name"]: scene for scene in nusc.scene}
  can_bus, can_cache = None, {}
  if (root / "can_bus").is_dir():
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus
    can_bus = NuScenesCanBus(dataroot=str(root))
  routes = read_routes(nusc.table_root)
  records, skips, notes = [], collections.Counter(), collections.Counter()
  columns = collections.defaultdict(list)
  horizon_p, horizon_f = options.past_steps, options.future_steps
  for scene_name in tqdm(scene_names, desc="scenes", disable=not progress):
    scene = scenes_by_name[scene_name]
    keyframes, token = [], scene["first_sample_token"]
    while token:  # the scene's chain of keyframe samples
      keyframes.append(nusc.get("sample", token))
      token = keyframes[-1]["next"]
    poses = [_keyframe_pose(nusc, s) for s in keyframes]
    times = np.asarray([s["timestamp"] for s in keyframes], np.float64) * 1e-6
    if len(keyframes) < horizon_f + 1:
      notes["scenes_shorter_than_horizon"] += 1
    for i, sample in enumerate(keyframes):
      if poses[i] is None:
        skips["bad_or_missing_ego_pose"] += 1
        continue
      cameras = {}
      for channel in options.cameras:
        token = sample["data"].get(channel)
        if token is None:
          break
        cameras[channel] = nusc.get("sample_data", token)["filename"]
      if len(cameras) != len(options.cameras):
        skips["missing_camera_channel"] += 1
        continue
      if options.check_images and not all((root / p).is_file() for p in cameras.values()):
        skips["missing_image_file"] += 1
        continue
      translation, rotation = poses[i]

      def steps(offsets: range) -> tuple[np.ndarray, np.ndarray, list[int]]:
        points, valid, indices, ok = np.zeros((len(offsets), 2)), np.zeros(len(offsets), np.int32), [], True
        for n, offset in enumerate(offsets):
          j = i + offset
          ok = ok and 0 <= j < len(keyframes) and poses[j] is not None
          if ok:
            points[n] = global_to_ego(poses[j][0][None], translation, rotation)[0, :2]
            valid[n] = 1
          indices.append(j if ok else -1)
        return points, valid, indices

      future, future_valid, future_indices = steps(range(1, horizon_f + 1))
      past_rev, past_valid_rev, _ = steps(range(-1, -horizon_p - 1, -1))
      past, past_valid = past_rev[::-1].copy(), past_valid_rev[::-1].copy()  # oldest first
      state = _can_state(can_bus, scene_name, sample["timestamp"], can_cache)
      if state is not None:
        source = "can_bus"
      else:
        state, source = pose_state(poses, times, i)
      notes[f"ego_state_{source}"] += 1
      if future_valid.sum() < horizon_f:
        notes["partial_future"] += 1
      command = command_of(future, future_valid)
      if scene["token"] in routes:
        route, route_valid = route_ahead(routes[scene["token"]], translation[:2], _yaw(rotation))
      else:
        route, route_valid = no_route()
        notes["no_route"] += 1
      box_samples = [sample] + [keyframes[j] if j >= 0 else None for j in future_indices]
      boxes, box_valid, box_class, truncated = boxes_in_ego_frame(nusc, box_samples, translation, rotation,
                                                                  options.boxes)
      notes["boxes_truncated"] += truncated
      records.append({
          "sample_token": sample["token"], "scene_name": scene_name, "scene_token": scene["token"],
          "timestamp": int(sample["timestamp"]), "index_in_scene": i, "cameras": cameras,
          "future_waypoints": np.round(future, 4).tolist(), "future_valid": future_valid.tolist(),
          "past_waypoints": np.round(past, 4).tolist(), "past_valid": past_valid.tolist(),
          "ego_speed": _known(state[0], 4), "ego_acceleration": _known(state[1], 4),
          "ego_yaw_rate": _known(state[2], 5),
          "ego_state_source": source, "command": command, "command_name": COMMANDS[command],
          "num_boxes": int(box_valid[0].sum()),
      })
      columns["future_waypoints"].append(future.astype(np.float32))
      columns["future_valid"].append(future_valid)
      columns["past_waypoints"].append(past.astype(np.float32))
      columns["past_valid"].append(past_valid)
      columns["ego_state"].append(np.asarray(state, np.float32))
      columns["command"].append(np.int32(command))
      columns["route_points"].append(route)
      columns["route_valid"].append(route_valid)
      columns["timestamp"].append(np.int64(sample["timestamp"]))
      columns["boxes"].append(boxes)
      columns["box_valid"].append(box_valid)
      columns["box_class"].append(box_class)
  arrays = {name: np.stack(values) for name, values in columns.items()} if records else {}
  return Extraction(records=records, arrays=arrays, skips=skips, notes=notes)
