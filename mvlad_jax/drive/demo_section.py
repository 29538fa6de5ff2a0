"""`mvlad demo`'s closed-loop section: the demo's model and its vision-blind twin, constant velocity and the expert
drive the demo's held-out val scenes (at most DEMO_SCENES, the whole 19.5 s log each; --quick: QUICK_SECONDS), and
the results go to DIR/closed_loop/ (closed_loop.json, timing.json, report.md, gifs/) and metrics.json "closed_loop".
Sized for the demo's 15-minute budget: about 1.5 minutes of CPU for 20 scenes x 39 closed-loop steps x 2 models.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

DEMO_SCENES = 20
QUICK_SECONDS = 2.0
SUMMARY_KEYS = ("driving_score", "driving_score_std", "route_completion", "infraction_penalty", "infractions",
                "red_light_and_crosswalk_per_km", "distance_km", "collisions_by_agent_kind")


def demo_closed_loop(final: dict[str, tuple[Any, Path]], out: Path, *, quick: bool,
                     progress: Callable[[str], None] = lambda message: None) -> dict[str, Any]:
  """Runs the section; ``final`` maps "model" / "vision_blind" to (config, training workdir). Returns metrics.json's
  "closed_loop" entry: per planner the overall driving score and infractions, plus the settings."""
  from mvlad_jax.drive.cli import write_outputs
  from mvlad_jax.drive.run import DriveSettings, drive, world_of

  config, workdir = final["model"]
  world = world_of(config)
  scenes = min(DEMO_SCENES, len(world.splits[config.data.eval_split]))
  settings = DriveSettings(scenes=scenes, seconds=QUICK_SECONDS if quick else 0.0)
  progress(f"closed loop: {scenes} val scenes, model / vision_blind / constant_velocity / expert")
  result = drive(config, workdir, final["vision_blind"][1], settings, progress=progress)
  write_outputs(Path(out), result, gifs=2)
  record = result["closed_loop"]
  return {"settings": record["settings"], "penalties": record["penalties"],
          **{planner: {key: entry["overall"][key] for key in SUMMARY_KEYS}
             for planner, entry in record["planners"].items()},
          "step_median_s": {planner: entry["step_median_s"] for planner, entry in result["timing"].items()},
          "report": f"{Path(out).name}/report.md"}
