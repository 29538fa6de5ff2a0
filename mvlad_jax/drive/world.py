"""The synthetic world behind a prepared split, rebuilt for closed-loop driving: its held-out scenes, their roads,
lights, agents and expert, and its camera rig.

A scene of `mvlad data synth` is fixed by (seed, scene index) (data/synth/world.py build_scene); synth_facts.json records the
seed, the global offset of the local frames and each scene's theme. The rebuilt scene is checked against the world's
tables: the theme, variant and every keyframe's logged ego pose (ego_pose.json) must match, so the closed loop drives
exactly the world the model was trained and evaluated on. Scenes synthesised with forced themes (--themes) are
rebuilt by trying the recorded theme as the forced one when the random draw does not reproduce them.

The camera rig is the world's: scaled intrinsics from the image size in sample_data.json (synth/cameras.py rig), and
images pass through the same JPEG encoding as the world's files (JPEG_QUALITY, synth.synthesize's default), so a
rendered frame at the log's pose is byte-identical to the keyframe's image on disk.
"""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path
from typing import Optional

import numpy as np

from mvlad_jax.data.synth import tables as T
from mvlad_jax.data.synth import (FACTS_FILE, FULL_WIDTH, KEYFRAME_STEPS, Camera, Scene, build_scene, ground_quads,
                                  image_size, prepare_cuboids, render, rig, scene_cuboids)
from mvlad_jax.data.route import read_routes
from mvlad_jax.errors import ConfigError, DataError
from mvlad_jax.fileio import read_json

JPEG_QUALITY = 90  # synth.synthesize's default jpeg_quality: what the world's camera files went through


@dataclasses.dataclass
class World:
  root: Path
  version: str
  seed: int
  offset: np.ndarray  # float64 [2]: local scene frame + offset = global
  cameras: dict[str, Camera]  # channel -> camera of the world's rig
  index: dict[str, int]  # scene name -> scene index (the rng stream)
  keyframes: dict[str, int]  # scene name -> keyframes in the log
  facts: dict[str, dict]  # scene name -> synth_facts.json entry
  splits: dict[str, list[str]]
  _poses: dict[str, list] = dataclasses.field(default_factory=dict)
  _routes: Optional[dict[str, np.ndarray]] = None

  def route(self, name: str) -> Optional[np.ndarray]:
    """Scene ``name``'s route polyline of route.json in the local frame [n, 2], or None (a world made before it)."""
    if self._routes is None:
      self._routes = read_routes(self.root / self.version)
    polyline = self._routes.get(T.make_token(self.seed, "scene", self.index[name]))
    return None if polyline is None else polyline - self.offset

  def logged_pose(self, name: str, keyframe: int) -> np.ndarray:
    """(x, y) of the keyframe's logged ego pose, in the scene's local frame."""
    if not self._poses:
      rows = read_json(self.root / self.version / "ego_pose.json", "nuScenes table")
      self._poses.update({row["token"]: row["translation"] for row in rows})
    token = T.make_token(self.seed, "ego_pose", self.index[name], keyframe, "LIDAR_TOP")
    if token not in self._poses:
      raise DataError(f"{self.root / self.version}/ego_pose.json: no LIDAR_TOP pose of {name} keyframe {keyframe}")
    return np.asarray(self._poses[token][:2], np.float64) - self.offset


def open_world(root: str | Path, version: str) -> World:
  """Reads a synthetic world's facts, splits, scene list and camera sizes (a nuScenes folder that is not a synthetic
  world is a DataError: only the synthetic world can be driven in)."""
  root = Path(root)
  table_root = root / version
  facts_path = table_root / FACTS_FILE
  if not facts_path.is_file():
    raise DataError(f"{table_root}: not a synthetic world (no {FACTS_FILE}); closed-loop driving needs `mvlad data "
                    "synth`'s world")
  facts = read_json(facts_path, "synthetic world facts")
  splits = read_json(table_root / "splits.json", "splits")
  scenes = read_json(table_root / "scene.json", "nuScenes table")
  index = {row["name"]: int(row["name"].rsplit("-", 1)[1]) for row in scenes}
  sample_data = read_json(table_root / "sample_data.json", "nuScenes table")
  sizes = {(row["width"], row["height"]) for row in sample_data if row.get("fileformat") == "jpg"}
  if len(sizes) != 1:
    raise DataError(f"{table_root}/sample_data.json: expected one camera image size, found {sorted(sizes)}")
  width, height = sizes.pop()
  scale = width / FULL_WIDTH
  if image_size(scale) != (width, height):
    raise DataError(f"{table_root}: camera images of {width}x{height} are not the synthetic rig at any scale")
  channels = {row["filename"].split("/")[1] for row in sample_data if row.get("fileformat") == "jpg"}
  cameras = {camera.channel: camera for camera in rig(scale) if camera.channel in channels}
  return World(root=root, version=version, seed=int(facts["seed"]),
               offset=np.asarray(facts["global_offset"], np.float64), cameras=cameras, index=index,
               keyframes={row["name"]: int(row["nbr_samples"]) for row in scenes},
               facts={entry["name"]: entry for entry in facts["scenes"]}, splits=splits)


def held_out_scenes(world: World, split: str, names: list[str], count: int) -> list[str]:
  """The scenes to drive: ``names`` (each must be in ``split``) or else the first ``count`` of ``split``."""
  if split not in world.splits:
    raise ConfigError(f"{world.root / world.version}/splits.json has no split {split!r}")
  if split == "train":
    raise ConfigError("closed-loop driving is on held-out scenes: choose a split other than train")
  held_out = list(world.splits[split])
  if names:
    bad = [n for n in names if n not in held_out]
    if bad:
      raise ConfigError(f"scene {bad[0]!r} is not a held-out scene (split {split!r} of {world.root / world.version})")
    return list(names)
  if count < 1:
    raise ConfigError(f"--scenes must be >= 1, got {count}")
  if count > len(held_out):
    raise ConfigError(f"--scenes {count}: split {split!r} holds only {len(held_out)} scenes")
  return held_out[:count]


def load_scene(world: World, name: str) -> Scene:
  """Rebuilds scene ``name`` and checks it against the world's log (see the module docstring)."""
  fact = world.facts.get(name)
  if fact is None or name not in world.index:
    raise DataError(f"{world.root / world.version}: no scene {name!r}")
  keyframes = world.keyframes[name]
  logged = np.stack([world.logged_pose(name, k) for k in range(keyframes)])
  for theme in (None, fact["theme"], f"{fact['theme']}/{fact['variant']}"):
    try:
      scene = build_scene(np.random.default_rng([world.seed, world.index[name]]), keyframes, theme)
    except ConfigError:
      continue
    if scene.theme == fact["theme"] and scene.variant == fact["variant"] and np.allclose(
        scene.ego.xy[::KEYFRAME_STEPS], logged, atol=1e-6):
      return scene
  raise DataError(f"{world.root / world.version}: scene {name} cannot be rebuilt from seed {world.seed} (theme or "
                  "ego poses differ: was the world made by another generator version?)")


class SceneRenderer:
  """The cameras of one scene from any ego pose (local frame), through the world's JPEG encoding; ``channels`` are
  cameras of the world's rig (drive.run.check_checkpoint refuses others before any scene is rebuilt)."""

  def __init__(self, world: World, scene: Scene, channels: tuple[str, ...]):
    self.scene, self.cameras = scene, [world.cameras[c] for c in channels]
    self.ground = ground_quads(scene)
    self._cuboids: dict[int, object] = {}

  def images(self, step: int, xy: np.ndarray, yaw: float) -> dict[str, np.ndarray]:
    """{channel: uint8 [H, W, 3]} at simulation step ``step`` (agents and lights as the log has them then)."""
    from PIL import Image

    if step not in self._cuboids:
      self._cuboids = {step: prepare_cuboids(scene_cuboids(self.scene, step))}
    out = {}
    for camera in self.cameras:
      buffer = io.BytesIO()
      render(camera, xy, yaw, self.ground, self._cuboids[step]).save(buffer, format="JPEG", quality=JPEG_QUALITY)
      buffer.seek(0)
      with Image.open(buffer) as image:
        out[camera.channel] = np.asarray(image.convert("RGB"), np.uint8)
    return out

