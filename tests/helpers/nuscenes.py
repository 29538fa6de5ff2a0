"""A hand-written nuScenes-format dataset for the data tests: the 13 tables, a map PNG, camera JPEGs, splits.json.

Written from plain numbers (positions, yaw/pitch/roll) with this file's own quaternion code, so the tests can compare
the devkit-based extraction against an independent computation. Camera sample_data get their own ego poses, offset
from the LIDAR_TOP one, so a test notices if extraction read the wrong sensor's pose.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
from PIL import Image

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")


def quaternion_from_ypr(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> list[float]:
  """[w, x, y, z] of R = Rz(yaw) Ry(pitch) Rx(roll)."""
  cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
  cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
  cr, sr = np.cos(roll / 2), np.sin(roll / 2)
  return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
          cr * cp * sy - sr * sp * cy]


def rotation_matrix(q) -> np.ndarray:
  """3x3 rotation matrix of a unit quaternion [w, x, y, z] (textbook formula)."""
  w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
  return np.array([
      [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@dataclasses.dataclass
class Agent:
  category: str
  translation: list[float]  # global
  size: list[float]  # width, length, height
  yaw: float


@dataclasses.dataclass
class Keyframe:
  timestamp: int  # microseconds
  translation: list[float]  # LIDAR_TOP ego pose, global
  rotation: list[float]  # [w, x, y, z]
  agents: list[Agent] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class Scene:
  name: str
  keyframes: list[Keyframe]


def driving_scene(name: str, n: int, start_time: int, speed: float, yaw_rate: float, yaw0: float = 0.3,
                  origin=(100.0, 200.0), tilt: float = 0.02) -> Scene:
  """An ego driving at constant speed and yaw rate (a circle arc), with a car ahead, a pedestrian and a cone."""
  keyframes, x, y, yaw = [], origin[0], origin[1], yaw0
  for i in range(n):
    t = i * 0.5
    agents = [
        Agent("vehicle.car", [x + 12 * np.cos(yaw), y + 12 * np.sin(yaw), 0.8], [1.9, 4.5, 1.6], yaw + 0.1),
        Agent("human.pedestrian.adult", [x + 6 * np.cos(yaw) - 5 * np.sin(yaw), y + 6 * np.sin(yaw) + 5 *
                                         np.cos(yaw), 0.9], [0.6, 0.7, 1.8], yaw + 1.5),
        Agent("movable_object.trafficcone", [x + 3, y - 3, 0.3], [0.3, 0.3, 0.6], 0.0),
    ]
    keyframes.append(Keyframe(start_time + int(t * 1e6), [x, y, 0.1 * i],
                              quaternion_from_ypr(yaw, tilt * np.sin(i), -tilt * np.cos(i)), agents))
    x += speed * 0.5 * np.cos(yaw + yaw_rate * 0.25)
    y += speed * 0.5 * np.sin(yaw + yaw_rate * 0.25)
    yaw += yaw_rate * 0.5
    speed += 0.2
  return Scene(name, keyframes)


def write_nuscenes(root: Path, version: str, scenes: list[Scene], splits: dict[str, list[str]] | None = None,
                   image_size: tuple[int, int] = (32, 24)) -> Path:
  """Writes ROOT/VERSION/*.json, ROOT/maps/, ROOT/samples/CAM_*/... and (if given) ROOT/VERSION/splits.json."""
  root = Path(root)
  tables = {name: [] for name in ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
                                  "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")}
  counter = iter(range(10**9))

  def token(kind: str) -> str:
    return f"{kind}{next(counter):020d}"

  tables["visibility"].append({"token": "4", "level": "v80-100", "description": "visible"})
  categories: dict[str, str] = {}
  sensors = {}
  for channel in ("LIDAR_TOP",) + CAMERAS:
    sensor = {"token": token("sensor"), "channel": channel, "modality": "lidar" if channel == "LIDAR_TOP" else "camera"}
    tables["sensor"].append(sensor)
    calib = {"token": token("calib"), "sensor_token": sensor["token"], "translation": [1.0, 0.0, 1.6],
             "rotation": [1.0, 0.0, 0.0, 0.0],
             "camera_intrinsic": [] if channel == "LIDAR_TOP" else [[20.0, 0, 16], [0, 20.0, 12], [0, 0, 1]]}
    tables["calibrated_sensor"].append(calib)
    sensors[channel] = calib["token"]
  (root / "maps").mkdir(parents=True, exist_ok=True)
  Image.fromarray(np.zeros((8, 8), np.uint8)).save(root / "maps" / "fixture.png")
  log_tokens = []
  rng = np.random.default_rng(0)
  for scene in scenes:
    log = {"token": token("log"), "logfile": f"log-{scene.name}", "vehicle": "n0", "date_captured": "2026-01-01",
           "location": "boston-seaport"}
    tables["log"].append(log)
    log_tokens.append(log["token"])
    scene_token = token("scene")
    sample_tokens = [token("sample") for _ in scene.keyframes]
    instances: dict[int, dict] = {}
    previous_annotation: dict[int, dict] = {}
    previous_data: dict[str, dict] = {}
    for i, (keyframe, sample_token) in enumerate(zip(scene.keyframes, sample_tokens)):
      tables["sample"].append({
          "token": sample_token, "timestamp": keyframe.timestamp, "scene_token": scene_token,
          "prev": sample_tokens[i - 1] if i > 0 else "", "next": sample_tokens[i + 1] if i + 1 < len(sample_tokens)
          else ""})
      for c, channel in enumerate(("LIDAR_TOP",) + CAMERAS):
        offset = 0.0 if channel == "LIDAR_TOP" else 0.3 + 0.05 * c  # cameras fire later: a different ego pose
        pose = {"token": token("pose"), "timestamp": keyframe.timestamp + c * 1000,
                "translation": [keyframe.translation[0] + offset, keyframe.translation[1] - offset,
                                keyframe.translation[2]], "rotation": keyframe.rotation}
        tables["ego_pose"].append(pose)
        if channel == "LIDAR_TOP":
          filename = f"samples/LIDAR_TOP/{scene.name}__LIDAR_TOP__{keyframe.timestamp}.pcd.bin"
        else:
          filename = f"samples/{channel}/{scene.name}__{channel}__{keyframe.timestamp}.jpg"
          path = root / filename
          path.parent.mkdir(parents=True, exist_ok=True)
          Image.fromarray(rng.integers(0, 255, (image_size[1], image_size[0], 3), dtype=np.uint8)).save(path)
        data = {"token": token("sd"), "sample_token": sample_token, "ego_pose_token": pose["token"],
                "calibrated_sensor_token": sensors[channel], "timestamp": pose["timestamp"],
                "fileformat": "pcd" if channel == "LIDAR_TOP" else "jpg", "is_key_frame": True,
                "height": 0 if channel == "LIDAR_TOP" else image_size[1],
                "width": 0 if channel == "LIDAR_TOP" else image_size[0], "filename": filename,
                "prev": previous_data[channel]["token"] if channel in previous_data else "", "next": ""}
        if channel in previous_data:
          previous_data[channel]["next"] = data["token"]
        previous_data[channel] = data
        tables["sample_data"].append(data)
      for a, agent in enumerate(keyframe.agents):
        if agent.category not in categories:
          categories[agent.category] = token("cat")
          tables["category"].append({"token": categories[agent.category], "name": agent.category,
                                     "description": agent.category})
        if a not in instances:
          instances[a] = {"token": token("inst"), "category_token": categories[agent.category],
                          "nbr_annotations": 0, "first_annotation_token": "", "last_annotation_token": ""}
          tables["instance"].append(instances[a])
        annotation = {"token": token("ann"), "sample_token": sample_token, "instance_token": instances[a]["token"],
                      "visibility_token": "4", "attribute_tokens": [], "translation": list(agent.translation),
                      "size": list(agent.size), "rotation": quaternion_from_ypr(agent.yaw),
                      "prev": previous_annotation[a]["token"] if a in previous_annotation else "", "next": "",
                      "num_lidar_pts": 10, "num_radar_pts": 0}
        if a in previous_annotation:
          previous_annotation[a]["next"] = annotation["token"]
        else:
          instances[a]["first_annotation_token"] = annotation["token"]
        instances[a]["last_annotation_token"] = annotation["token"]
        instances[a]["nbr_annotations"] += 1
        previous_annotation[a] = annotation
        tables["sample_annotation"].append(annotation)
    tables["scene"].append({"token": scene_token, "log_token": log["token"], "nbr_samples": len(sample_tokens),
                            "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                            "name": scene.name, "description": "fixture"})
  tables["map"].append({"token": token("map"), "log_tokens": log_tokens, "category": "semantic_prior",
                        "filename": "maps/fixture.png"})
  table_dir = root / version
  table_dir.mkdir(parents=True, exist_ok=True)
  for name, rows in tables.items():
    (table_dir / f"{name}.json").write_text(json.dumps(rows))
  if splits is not None:
    (table_dir / "splits.json").write_text(json.dumps(splits))
  return root


def raw_lidar_poses(root: Path, version: str) -> dict:
  """scene name -> [(sample token, translation, rotation matrix)] of the LIDAR_TOP keyframe poses, in time order."""
  tables = {n: json.loads((Path(root) / version / f"{n}.json").read_text())
            for n in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor")}
  by_token = {n: {r["token"]: r for r in rows} for n, rows in tables.items()}
  lidar_calibs = {c["token"] for c in tables["calibrated_sensor"]
                  if by_token["sensor"][c["sensor_token"]]["channel"] == "LIDAR_TOP"}
  lidar_of = {d["sample_token"]: d for d in tables["sample_data"]
              if d["calibrated_sensor_token"] in lidar_calibs and d["is_key_frame"]}
  result = {}
  for scene in tables["scene"]:
    poses, token = [], scene["first_sample_token"]
    while token:
      pose = by_token["ego_pose"][lidar_of[token]["ego_pose_token"]]
      poses.append((token, np.array(pose["translation"]), rotation_matrix(pose["rotation"])))
      token = by_token["sample"][token]["next"]
    result[scene["name"]] = poses
  return result
