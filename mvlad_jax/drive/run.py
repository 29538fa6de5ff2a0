"""One closed-loop evaluation: load the world's held-out scenes and the planners, drive every planner through every
scene (drive.loop), score the drives (drive.infractions) and gather closed_loop.json's content (drive.report).

Used by `mvlad drive` (drive.cli) and `mvlad demo`'s closed-loop section. Checks that can fail on bad input (world,
scenes, checkpoints and their camera set / image size, tracker settings) all run before anything is driven.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import operator
from pathlib import Path
from typing import Any, Optional

from mvlad_jax.data.synth import KEYFRAME_STEPS
from mvlad_jax.drive import infractions, loop, report
from mvlad_jax.drive.tracker import TrackerConfig
from mvlad_jax.drive.world import SceneRenderer, World, held_out_scenes, load_scene, open_world
from mvlad_jax.errors import ConfigError, DataError

@dataclasses.dataclass(frozen=True)
class DriveSettings:
  scenes: int = 20  # the first N held-out scenes (unless names are given)
  names: tuple[str, ...] = ()
  split: str = ""  # default: config.data.eval_split
  seconds: float = 0.0  # 0 = the whole log
  seed: int = 0
  tracker: TrackerConfig = TrackerConfig()


def blind_config(config):
  """The vision-blind twin's config: the same model without images (as the demo trains it)."""
  return dataclasses.replace(config, vision=dataclasses.replace(config.vision, enabled=False),
                             data=dataclasses.replace(config.data, use_images=False))


def check_checkpoint(path: str | Path, config, world: World, *, vision: bool) -> None:
  """A checkpoint whose stored camera set or image size differs from the config's, or whose cameras the world does
  not have, is a ConfigError (one line, before anything runs)."""
  from mvlad_jax.planner import stored_config

  path = Path(path)
  stored = stored_config(path)

  def check(keys, same=operator.eq, differs="the config has"):
    for key in keys:
      was, now = (operator.attrgetter(key)(c) for c in (stored, config))
      if not same(was, now):
        raise ConfigError(f"{path}: trained with {key}={was}, {differs} {now}")

  # Another token layout, or other meanings of the codes, than the model was trained on.
  check(("train.stage", "data.max_instruction_tokens", "action.mode", "action.num_codes", "data.ego_state",
         "data.route_input"))
  # Both planners decode with the config's codebook and tokenizer: a checkpoint trained with others (a twin from
  # another world) would read its tokens through the wrong codes, silently.
  check(("action.codebook_path", "data.tokenizer_dir"), same_content, "which differs from the config's")
  if stored.vision.enabled != vision:
    raise ConfigError(f"{path}: vision.enabled is {stored.vision.enabled}, expected {vision} for this planner")
  if not vision:
    return
  if tuple(stored.vision.cameras) != tuple(config.vision.cameras):
    raise ConfigError(f"{path}: trained on cameras {', '.join(stored.vision.cameras)}, the config names "
                      f"{', '.join(config.vision.cameras)}")
  check(("vision.image_size", "data.image_size"))
  missing = [c for c in config.vision.cameras if c not in world.cameras]
  if missing:
    raise ConfigError(f"{path}: camera {missing[0]} is not in the world's rig ({', '.join(world.cameras)})")


def same_content(a: str, b: str) -> bool:
  """Whether two config paths name the same data: the same path, or files (folders: every file) with equal bytes.
  A stored path that no longer exists (the files were moved) cannot be compared and passes."""
  pa, pb = Path(a), Path(b)
  if a == b or not pa.exists():
    return True
  if pa.is_file() and pb.is_file():
    return pa.read_bytes() == pb.read_bytes()
  if pa.is_dir() and pb.is_dir():
    files = sorted(p.relative_to(pa) for p in pa.rglob("*") if p.is_file())
    return files == sorted(p.relative_to(pb) for p in pb.rglob("*") if p.is_file()) and all(
        (pa / f).read_bytes() == (pb / f).read_bytes() for f in files)
  return False


def world_of(config) -> World:
  """The synthetic world behind config.data.prepared_dir's eval split (its store records the world's root)."""
  from mvlad_jax.data.store import Store

  store = Store(Path(config.data.prepared_dir) / f"{config.data.eval_split}.store")
  return open_world(store.info["nuscenes_root"], store.info.get("version", config.data.version))


def prepare_drive(config, checkpoint: str | Path, blind_checkpoint: Optional[str | Path], settings: DriveSettings):
  """Every check on the inputs (``config`` reads settings.split as its eval split); returns (world, scene names,
  keyframes to drive)."""
  world = world_of(config)
  names = held_out_scenes(world, config.data.eval_split, list(settings.names), settings.scenes)
  check_checkpoint(checkpoint, config, world, vision=bool(config.vision.enabled and config.data.use_images))
  if blind_checkpoint:
    check_checkpoint(blind_checkpoint, blind_config(config), world, vision=False)
  available = min(world.keyframes[n] for n in names) - 1
  if settings.seconds < 0:
    raise ConfigError(f"--seconds must be >= 0, got {settings.seconds}")
  keyframes = available if settings.seconds == 0 else int(round(settings.seconds / 0.5))
  if not 1 <= keyframes <= available:
    raise ConfigError(f"--seconds {settings.seconds}: the scenes' logs allow 0.5 to {available * 0.5} s")
  return world, names, keyframes


def drive(config, checkpoint: str | Path, blind_checkpoint: Optional[str | Path], settings: DriveSettings,
          *, progress=lambda message: None) -> dict[str, Any]:
  """Runs the whole closed-loop evaluation; returns {"closed_loop": closed_loop.json content, "timing": per-phase
  seconds, "drives": {planner: [loop.Drive per scene]}, "scenes": [Scene], "names", "world"}."""
  from mvlad_jax.planner import Planner

  if settings.split:
    config = dataclasses.replace(config, data=dataclasses.replace(config.data, eval_split=settings.split))
  world, names, keyframes = prepare_drive(config, checkpoint, blind_checkpoint, settings)
  progress(f"rebuilding {len(names)} held-out scenes")
  scenes = [load_scene(world, name) for name in names]
  uses_images = bool(config.vision.enabled and config.data.use_images)
  renderers = [SceneRenderer(world, scene, tuple(config.vision.cameras)) for scene in scenes] if uses_images \
      else [None] * len(scenes)
  routes = [world.route(name) for name in names] if config.data.route_input else None
  missing = [name for name, route in zip(names, routes or ()) if route is None]
  if missing:  # (list.index(None) would compare arrays with None)
    raise DataError(f"{world.root / world.version}: no route for scene {missing[0]} in route.json, but the model "
                    "reads the route (data.route_input)")
  drive_all = functools.partial(loop.run_closed_loop, scenes, renderers, keyframes=keyframes,
                                past_steps=config.data.past_steps, tracker=settings.tracker, routes=routes)
  drives: dict[str, list[loop.Drive]] = {}
  timing: dict[str, dict[str, list[float]]] = {}
  planners = [("model", checkpoint, config)]
  if blind_checkpoint:
    planners.append(("vision_blind", blind_checkpoint, blind_config(config)))
  for name, path, planner_config in planners:
    progress(f"{name}: driving {len(names)} scenes x {keyframes * 0.5:g} s")
    planner = Planner.from_checkpoint(path, planner_config)
    timings = collections.defaultdict(list)
    drives[name] = drive_all(loop.model_plans(planner, settings.seed, timings), needs_images=planner.uses_images,
                             timings=timings)
    timing[name] = dict(timings)
  num_waypoints = config.action.num_waypoints
  drives["constant_velocity"] = drive_all(lambda obs: loop.constant_velocity_plans(obs, num_waypoints),
                                          needs_images=False, timings=collections.defaultdict(list))
  drives["tracker_oracle"] = drive_all(loop.log_future_plans(scenes, num_waypoints), needs_images=False,
                                       timings=collections.defaultdict(list))
  if config.action.codebook_path:
    from mvlad_jax.actions.codebook import load_codebook

    drives["codebook_oracle"] = drive_all(
        loop.codebook_plans(loop.log_future_plans(scenes, num_waypoints), load_codebook(config.action.codebook_path)),
        needs_images=False, timings=collections.defaultdict(list))
  drives["expert"] = [loop.expert_drive(scene, keyframes) for scene in scenes]
  progress("scoring")
  scores = {planner: [infractions.evaluate_drive(scene, d.xy, d.yaw, d.speed, scene.ego.route_s)
                      for scene, d in zip(scenes, planner_drives)]
            for planner, planner_drives in drives.items()}
  skipped = {} if blind_checkpoint else {"vision_blind": "no vision-blind checkpoint given"}
  closed_loop = report.closed_loop_record(
      scores, names, [(s.theme, s.variant) for s in scenes], skipped,
      settings={"split": config.data.eval_split, "scenes": len(names), "seconds": keyframes * 0.5,
                "keyframes": keyframes, "simulation_steps": keyframes * KEYFRAME_STEPS, "seed": settings.seed,
                "tracker": dataclasses.asdict(settings.tracker), "world": str(world.root / world.version),
                "cameras": list(config.vision.cameras) if uses_images else []})
  return {"closed_loop": closed_loop, "timing": report.timing_record(timing, len(names)), "drives": drives,
          "scenes": scenes, "names": names, "world": world, "renderers": renderers, "keyframes": keyframes}
