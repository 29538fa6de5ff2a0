"""`mvlad data synth`: a synthetic world in the real nuScenes format, for tests and the demo (no downloads).

Writes, under ROOT:
- ``v1.0-<name>/``: the 13 tables the nuscenes-devkit loads, ``splits.json`` ({"train": [...], "val": [...]}, scenes
  split by seed, none in both), ``synth_facts.json`` (each scene's theme, driver and causal events: what happened,
  when it became visible, when the ego reacted) and ``route.json`` (each scene's route: the centreline of the lane the
  ego starts in, a global polyline every ROUTE_SPACING metres; data/route.py);
- ``samples/CAM_*/*.jpg`` (six cameras per 2 Hz keyframe), ``samples/LIDAR_TOP/*.pcd.bin``, ``maps/<token>.png``;
- ``Nu_X_{train,val}.json`` (sample_token -> {narration, reasoning}), ``NuScenes_{train,val}_questions.json``
  ({"questions": [...]}) and ``answer_dict.json`` (the closed answer vocabulary).

The same (scenes, seed, options) always give byte-identical tables (and images, for a given Pillow build).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

import mvlad_jax.data.synth.tables as T
from mvlad_jax.data.nuscenes import TABLES  # the 13 tables the devkit loads
from mvlad_jax.data.route import ROUTE_FILE
from mvlad_jax.data.synth.cameras import global_to_ego, rig
from mvlad_jax.data.synth.drive import KEYFRAME_STEPS
from mvlad_jax.data.synth.render import ground_quads, prepare_cuboids, render, scene_cuboids, strip_quads
from mvlad_jax.data.synth.road import LEFT_EDGE, RIGHT_EDGE, Strip
from mvlad_jax.data.synth.text import ANSWERS, SeenObject, narration_and_reasoning, questions
from mvlad_jax.data.synth.world import Scene, build_scene
from mvlad_jax.errors import ConfigError, DataError
from mvlad_jax.fileio import atomic_directory

FACTS_FILE = "synth_facts.json"
# Bumped whenever a change to the generator changes the world a seed produces, so caches keyed on it go stale.
GENERATOR_VERSION = 2
MAP_MARGIN = 60.0  # metres of map around the roads near every ego path
BASE_TIMESTAMP = 1_600_000_000_000_000  # microseconds
ROUTE_SPACING = 1.0  # metres between route.json points


def scene_events(scene: Scene) -> list[dict]:
  """The scene's causal events (local coordinates): the cause's time and object, and the ego's reaction time."""
  ego, times = scene.ego, scene.times()
  events = []

  def first(mask, start):
    idx = np.flatnonzero(mask & (times >= start - 1e-9))
    return float(times[idx[0]]) if len(idx) else None

  def add(kind, cause_time, reaction_time, position):
    events.append({"kind": kind, "cause_time": float(cause_time), "reaction_time": reaction_time,
                   "object_position": position})

  reason = np.array(ego.reason)
  for junction in scene.intersections:
    for t_from, state in junction.signal or ():
      if t_from <= 0.0 or t_from > times[-1]:
        continue
      if state == "red":
        reaction = first(reason == "red_light", t_from)
      else:
        released = np.concatenate([[False], (reason[:-1] == "red_light") & (reason[1:] != "red_light")])
        reaction = first(released, t_from)
      add(f"light_{state}", t_from, reaction, list(junction.signal_position))
  for track in scene.tracks:  # np.argmax of a mask: its first True step (0 if none)
    top = lambda i: [*track.xy[i].tolist(), 0.5 * track.size[2]]  # noqa: E731
    if track.role == "lead" and track.braking.any():
      i = int(np.argmax(track.braking))
      add("lead_brake", times[i], first(ego.accel < ego.accel[i] - 0.3, times[i]), top(i))
    elif track.role == "crossing_pedestrian":
      i = int(np.argmax(track.speed > 0))
      add("pedestrian_crossing", times[i], first(reason == "pedestrian", times[i]), top(i))
    elif track.role == "blocker":
      i = int(np.argmax(track.route_s[0] - ego.route_s < 100.0))
      add("blocked_lane", times[i], ego.lane_change_start, top(i))
  for start, _, _ in scene.zones:
    ahead = start - (ego.route_s + 3.6)
    if (ahead < 80.0).any():
      i = int(np.argmax(ahead < 80.0))  # the gate is in view from 80 m
      add("slow_zone", times[i], first(reason == "zone", times[i]), [*scene.route.point(start).tolist(), 0.0])
  return events


def synthesize(out_root: str | Path, num_scenes: int, seed: int, *, name: str = "synth", num_keyframes: int = 40,
               image_scale: float = 0.125, val_fraction: float = 0.2, jpeg_quality: int = 90,
               themes: tuple[str, ...] = (), progress: bool = False) -> Path:
  """Writes a synthetic nuScenes-format world of ``num_scenes`` scenes (``num_keyframes`` keyframes each) to
  ``out_root`` atomically and returns ``out_root``.

  ``themes`` (cycled over the scenes) forces each scene's theme, e.g. ("light/turns_red", "lead"); empty = random.
  """
  if num_scenes < 1 or num_keyframes < 2:
    raise ConfigError(f"synth needs scenes >= 1 and keyframes >= 2 (got {num_scenes}, {num_keyframes})")
  if not 0.0 < image_scale <= 1.0 or not 0.0 <= val_fraction < 1.0:
    raise ConfigError(f"synth: image_scale must be in (0, 1] and val_fraction in [0, 1) "
                      f"(got {image_scale}, {val_fraction})")
  root = Path(out_root)
  version = f"v1.0-{name}"
  if root.exists() and (not root.is_dir() or any(root.iterdir())) and not (root / version / FACTS_FILE).is_file():
    raise DataError(f"refusing to replace {root}: it exists and is not a synthetic world (no {version}/{FACTS_FILE})")
  cameras = rig(image_scale)
  scenes = [build_scene(np.random.default_rng([seed, i]), num_keyframes, themes[i % len(themes)] if themes else None)
            for i in tqdm(range(num_scenes), desc="synth: simulating", disable=not progress)]
  # All scenes share one map (one town): their local frames are shifted so every global coordinate is positive.
  road_quads = [_near_path_road(scene) for scene in scenes]
  lo = np.min([q[..., :2].reshape(-1, 2).min(0) for q in road_quads], axis=0) - MAP_MARGIN
  hi = np.max([q[..., :2].reshape(-1, 2).max(0) for q in road_quads], axis=0) + MAP_MARGIN
  offset = -lo
  names = [f"synth-{i:04d}" for i in range(num_scenes)]
  order = np.random.default_rng([seed, 10 ** 6]).permutation(num_scenes)
  num_val = int(round(val_fraction * num_scenes)) if num_scenes > 1 else 0
  if val_fraction > 0 and num_scenes > 1:
    num_val = min(max(num_val, 1), num_scenes - 1)
  val_names = sorted(names[int(i)] for i in order[:num_val])
  splits = {"train": sorted(set(names) - set(val_names)), "val": val_names}
  with atomic_directory(root) as tmp:
    tables: dict[str, list[dict]] = {table: [] for table in TABLES}
    tables.update(T.static_tables(seed, cameras))
    map_token = T.make_token(seed, "map")
    text = {"train": ({}, []), "val": ({}, [])}
    facts = {"seed": seed, "version": version, "global_offset": offset.tolist(), "scenes": []}
    routes = {T.make_token(seed, "scene", i): np.round(_lane_route(scene) + offset, 3).tolist()
              for i, scene in enumerate(scenes)}
    for i, scene in enumerate(tqdm(scenes, desc="synth: rendering", disable=not progress)):
      split = "val" if names[i] in val_names else "train"
      _write_scene(tmp, tables, text[split], facts, scene, i, names[i], seed, cameras, offset, map_token,
                   jpeg_quality)
    (tmp / "maps").mkdir()
    (tmp / "maps" / f"{map_token}.png").write_bytes(T.map_png([q[..., :2] + offset for q in road_quads],
                                                              tuple(hi - lo)))
    tables["map"] = [{"token": map_token, "log_tokens": [log["token"] for log in tables["log"]],
                      "category": "semantic_prior", "filename": f"maps/{map_token}.png"}]
    (tmp / version).mkdir()
    for table in TABLES:
      (tmp / version / f"{table}.json").write_text(json.dumps(tables[table], indent=0) + "\n")
    (tmp / version / "splits.json").write_text(json.dumps(splits, indent=2) + "\n")
    (tmp / version / FACTS_FILE).write_text(json.dumps(facts, indent=1) + "\n")
    (tmp / version / ROUTE_FILE).write_text(json.dumps(routes) + "\n")
    for split, (nux, qa) in text.items():
      (tmp / f"Nu_X_{split}.json").write_text(json.dumps(nux, indent=1) + "\n")
      (tmp / f"NuScenes_{split}_questions.json").write_text(json.dumps({"questions": qa}, indent=1) + "\n")
    (tmp / "answer_dict.json").write_text(json.dumps(list(ANSWERS)) + "\n")
  return root


def _lane_route(scene: Scene) -> np.ndarray:
  """The scene's route as the ego's navigation sees it: the centreline of the lane it starts in (a lane change
  around a blocker is the driver's, not the route's), [n, 2] local, from the route's start to its end."""
  _, lane = scene.route.project(scene.ego.xy[0], float(scene.ego.route_s[0]))
  return scene.route.point(np.arange(0.0, scene.route.length, ROUTE_SPACING), lane)


def _near_path_road(scene: Scene) -> np.ndarray:
  """Road quads [n, 4, 2] of the route stretch the ego drives plus the view range, and of each junction's crossing
  road and box (local coordinates)."""
  s, edges = scene.ego.route_s, (RIGHT_EDGE, LEFT_EDGE)
  quads = [strip_quads(Strip(scene.route, (0.0, scene.route.length)), s.min() - 40.0, s.max() + 80.0, 4.0, edges)]
  for junction in scene.intersections:
    quads += [strip_quads(junction.crossing, *junction.crossing.s_range, 4.0, edges), junction.box.corners()[None]]
  return np.concatenate(quads)


def _write_scene(tmp: Path, tables, text, facts, scene: Scene, index: int, name: str, seed: int, cameras, offset,
                 map_token: str, jpeg_quality: int) -> None:
  """Writes one scene's rows and files."""
  tok = lambda *parts: T.make_token(seed, *parts)  # noqa: E731
  log_token, scene_token = tok("log", index), tok("scene", index)
  logfile = f"synth-{seed}-{index:04d}"
  calibration = T.calibrated_sensor_rows(seed, index, cameras)
  tables["log"].append({"token": log_token, "logfile": logfile, "vehicle": "synth-ego",
                        "date_captured": "2026-01-01", "location": "synth-town"})
  tables["calibrated_sensor"] += list(calibration.values())
  channels = [c.channel for c in cameras] + ["LIDAR_TOP"]
  ground = ground_quads(scene)
  samples, chains = [], {channel: [] for channel in channels}
  annotations: dict[int, list[dict]] = {}
  category_token = {short: tok("category", full) for short, full in T.CATEGORY_NAMES.items()}
  rng = np.random.default_rng([seed, index, 7])
  nux, qa = text
  for k in range(scene.steps // KEYFRAME_STEPS + 1):
    step = k * KEYFRAME_STEPS
    timestamp = BASE_TIMESTAMP + index * 100_000_000 + k * 500_000
    sample_token = tok("sample", index, k)
    samples.append({"token": sample_token, "timestamp": timestamp, "scene_token": scene_token})
    ego_xy, ego_yaw = scene.ego.xy[step], float(scene.ego.yaw[step])
    cuboids = prepare_cuboids(scene_cuboids(scene, step))
    for camera in cameras:
      filename = f"samples/{camera.channel}/{logfile}__{camera.channel}__{timestamp}.jpg"
      path = tmp / filename
      path.parent.mkdir(parents=True, exist_ok=True)
      render(camera, ego_xy, ego_yaw, ground, cuboids).save(path, format="JPEG", quality=jpeg_quality)
      chains[camera.channel].append(_sample_data(tables, tok, index, k, camera.channel, sample_token, timestamp,
                                                 calibration, ego_xy + offset, ego_yaw, filename, "jpg",
                                                 camera.width, camera.height))
    boxes, seen = [], []
    for t_index, track in enumerate(scene.tracks):
      distance = float(np.linalg.norm(track.xy[step] - ego_xy))
      if distance > T.ANNOTATION_RANGE:
        continue
      w, l, h = track.size
      centre = np.array([*(track.xy[step] + offset), 0.5 * h])
      count = T.num_lidar_points(track.size, distance)
      status = T.status_of(track, step)
      group = "pedestrian" if track.kind == "pedestrian" else "vehicle"
      annotations.setdefault(t_index, []).append({
          "token": tok("sample_annotation", index, t_index, k), "sample_token": sample_token,
          "instance_token": tok("instance", index, t_index), "visibility_token": T.visibility_token(distance),
          "attribute_tokens": [tok("attribute", f"{group}.{status}")],
          "translation": centre.tolist(), "size": [w, l, h], "rotation": T.yaw_quaternion(float(track.yaw[step])),
          "num_lidar_pts": count, "num_radar_pts": 0})
      boxes.append((centre - np.array([*offset, 0.0]), float(track.yaw[step]), track.size, count))
      x, y, _ = global_to_ego(np.array([*track.xy[step], 0.0]), ego_xy, ego_yaw)
      seen.append(SeenObject(track.kind, status, (float(x), float(y))))
    filename = f"samples/LIDAR_TOP/{logfile}__LIDAR_TOP__{timestamp}.pcd.bin"
    (tmp / filename).parent.mkdir(parents=True, exist_ok=True)
    (tmp / filename).write_bytes(T.lidar_file(rng, boxes, ego_xy, ego_yaw))
    chains["LIDAR_TOP"].append(_sample_data(tables, tok, index, k, "LIDAR_TOP", sample_token, timestamp, calibration,
                                            ego_xy + offset, ego_yaw, filename, "pcd", 0, 0))
    narration, reasoning = narration_and_reasoning(scene, step)
    nux[sample_token] = {"narration": narration, "reasoning": reasoning}
    for question in questions(seen, rng):
      qa.append({**question, "sample_token": sample_token})
  T.link(samples)
  tables["sample"] += samples
  for chain in chains.values():
    T.link(chain)
    tables["sample_data"] += chain
  for t_index, rows in annotations.items():
    T.link(rows)
    tables["sample_annotation"] += rows
    track = scene.tracks[t_index]
    tables["instance"].append({"token": tok("instance", index, t_index), "category_token": category_token[track.kind],
                               "nbr_annotations": len(rows), "first_annotation_token": rows[0]["token"],
                               "last_annotation_token": rows[-1]["token"]})
  tables["scene"].append({"token": scene_token, "log_token": log_token, "nbr_samples": len(samples),
                          "first_sample_token": samples[0]["token"], "last_sample_token": samples[-1]["token"],
                          "name": name, "description": f"{scene.theme}: {scene.variant}"})
  events = scene_events(scene)
  for event in events:
    event["object_position"] = [event["object_position"][0] + float(offset[0]),
                                event["object_position"][1] + float(offset[1]), event["object_position"][2]]
  facts["scenes"].append({"name": name, "token": scene_token, "theme": scene.theme, "variant": scene.variant,
                          "reaction_delay": scene.params.reaction_delay, "desired_speed": scene.params.desired_speed,
                          "events": events})


def _sample_data(tables, tok, index, k, channel, sample_token, timestamp, calibration, xy, yaw, filename, fileformat,
                 width, height) -> dict:
  pose_token = tok("ego_pose", index, k, channel)
  tables["ego_pose"].append(T.ego_pose_row(pose_token, timestamp, xy, yaw))
  return {"token": tok("sample_data", index, k, channel), "sample_token": sample_token, "ego_pose_token": pose_token,
          "calibrated_sensor_token": calibration[channel]["token"], "timestamp": timestamp,
          "fileformat": fileformat, "is_key_frame": True, "height": height, "width": width, "filename": filename}


def add_arguments_synth(parser: argparse.ArgumentParser) -> None:
  parser.add_argument("--out", required=True, help="dataset root to write (replaced if it is an earlier synth world)")
  parser.add_argument("--scenes", type=int, default=40, help="number of 20 s scenes")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--name", default="synth", help="version name: tables go to ROOT/v1.0-NAME/")
  parser.add_argument("--keyframes", type=int, default=40, help="2 Hz keyframes per scene")
  parser.add_argument("--image-scale", type=float, default=0.125, help="camera resolution as a fraction of 1600x900")
  parser.add_argument("--val-fraction", type=float, default=0.2, help="share of scenes in the val split")
  parser.add_argument("--themes", default="", help="comma-separated themes cycled over the scenes (default random): "
                      "light[/turns_red|red_then_green|green], lead, pedestrian, curve, turn[/left|right], lane_change")


def main_synth(args: argparse.Namespace) -> int:
  start = time.perf_counter()
  root = synthesize(args.out, args.scenes, args.seed, name=args.name, num_keyframes=args.keyframes,
                    image_scale=args.image_scale, val_fraction=args.val_fraction,
                    themes=tuple(t.strip() for t in args.themes.split(",") if t.strip()), progress=True)
  splits = json.loads((root / f"v1.0-{args.name}" / "splits.json").read_text())
  print(f"wrote {root}/v1.0-{args.name}: {args.scenes} scenes x {args.keyframes} keyframes "
        f"({len(splits['train'])} train / {len(splits['val'])} val) in {time.perf_counter() - start:.1f} s")
  return 0
