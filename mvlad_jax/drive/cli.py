"""`mvlad drive --config C --checkpoint CK --scenes N --out DIR`: closed-loop driving in the synthetic world.

For each of the first N held-out scenes (the config's data.eval_split of the world behind data.prepared_dir) the ego
starts where the log starts; every 0.5 s the model sees the cameras rendered from its actual pose, plans (plan-only,
jitted, batched over the scenes) and the kinematic tracker drives 0.5 s of the plan; other agents replay their
tracks. The vision-blind twin (--vision-blind-checkpoint), constant velocity, the tracker oracle (the log's future
tracked: what the tracker alone loses) and the expert's log replay drive the same scenes. Writes DIR atomically (an existing DIR is replaced only if it is an earlier `mvlad drive` output):
  closed_loop.json   driving score, route completion, infractions and comfort per planner, per scene and overall
  timing.json        median seconds per closed-loop step and phase (render, state, build, decode, track)
  report.md          the table; gifs/<scene>.gif: animated bird's-eye view + front camera of the model's drive
See mvlad_jax/drive/infractions.py for the detectors and the penalties, docs/benchmarks.md "Closed loop".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mvlad_jax.errors import ConfigError
from mvlad_jax.fileio import atomic_directory, atomic_write_json, atomic_write_text


def add_arguments(parser: argparse.ArgumentParser) -> None:
  from mvlad_jax.cli import add_config_argument, add_progress_argument

  add_config_argument(parser, required=True)
  add_progress_argument(parser)
  parser.add_argument("--checkpoint", required=True, help="the model: checkpoint folder or training workdir")
  parser.add_argument("--vision-blind-checkpoint", default="", help="its vision-blind twin (trained without images)")
  parser.add_argument("--scenes", type=int, default=20, help="drive the first N held-out scenes (default 20)")
  parser.add_argument("--scene", action="append", default=[], help="drive this held-out scene (repeatable)")
  parser.add_argument("--split", default="", help="the held-out split (default: data.eval_split)")
  parser.add_argument("--seconds", type=float, default=0.0, help="seconds to drive (default: the whole log)")
  parser.add_argument("--seed", type=int, default=0, help="decoding seed (the loop is deterministic per seed)")
  parser.add_argument("--tracker", action="append", default=[], metavar="KEY=VALUE",
                      help="tracker setting (mvlad_jax/drive/tracker.py TrackerConfig), repeatable")
  parser.add_argument("--gifs", type=int, default=2, help="animated bird's-eye views of the first N scenes")
  parser.add_argument("--out", required=True, help="output folder")


def write_outputs(out: Path, result: dict, gifs: int) -> list[str]:
  """Writes DIR (see the module docstring) atomically; returns the GIF paths relative to DIR."""
  from mvlad_jax.drive import report

  with atomic_directory(out) as tmp:
    names = []
    for i in range(min(gifs, len(result["scenes"]))):
      name = result["names"][i]
      events = result["closed_loop"]["planners"]["model"]["scenes"][name]["events"]
      report.bev_gif(tmp / "gifs" / f"{name}.gif", result["scenes"][i], result["renderers"][i],
                     result["drives"]["model"][i], result["scenes"][i].ego, "model", events)
      names.append(f"gifs/{name}.gif")
    atomic_write_json(tmp / "timing.json", result["timing"])
    atomic_write_text(tmp / "report.md", report.markdown(result["closed_loop"], names))
    atomic_write_json(tmp / "closed_loop.json", result["closed_loop"])
  return names


def main(args: argparse.Namespace) -> int:
  from mvlad_jax.config import load_config
  from mvlad_jax.drive.run import DriveSettings, drive
  from mvlad_jax.drive.tracker import parse_tracker_settings

  from mvlad_jax.data.synth import ensure_data

  # A config without prepared data (configs/demo.py, tiny.py) drives in its cached synthetic world, as training does.
  config = ensure_data(load_config(args.config, args.config_overrides), quiet=True)
  settings = DriveSettings(scenes=args.scenes, names=tuple(args.scene), split=args.split, seconds=args.seconds,
                           seed=args.seed, tracker=parse_tracker_settings(args.tracker))
  if args.gifs < 0:
    raise ConfigError(f"--gifs must be >= 0, got {args.gifs}")
  out = Path(args.out)
  if out.exists() and (not out.is_dir() or any(out.iterdir())) and not (out / "closed_loop.json").is_file():
    raise ConfigError(f"refusing to replace {out}: it exists and is not an `mvlad drive` output (no closed_loop.json)")
  say = (lambda message: None) if args.no_progress else (lambda message: print(f"mvlad drive: {message}", flush=True))
  result = drive(config, args.checkpoint, args.vision_blind_checkpoint or None, settings, progress=say)
  write_outputs(out, result, args.gifs)
  summary = {planner: {k: entry["overall"][k] for k in ("driving_score", "route_completion", "infraction_penalty")}
             for planner, entry in result["closed_loop"]["planners"].items()}
  print(json.dumps(summary, indent=2))
  print(f"wrote {out}/closed_loop.json, timing.json, report.md")
  return 0
