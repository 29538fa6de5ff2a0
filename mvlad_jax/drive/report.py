"""closed_loop.json (one schema per planner, per scene and overall), timing.json, report.md and the animated BEV GIFs.

closed_loop.json = {"settings", "penalties", "rules", "scenes": [names], "skipped": {planner: why},
  "planners": {planner: {"overall": OVERALL, "scenes": {name: SCENE}}}}
  SCENE = infractions.evaluate_drive's record (driving_score and route_completion in percent, infraction_penalty,
          progress_m, expert_progress_m, distance_m, infractions {kind: count}, events [...], comfort {...}) + theme,
          variant.
  OVERALL = means over scenes of driving_score, route_completion, infraction_penalty (CARLA's global record) and of
          the comfort maxima; distance_km; infractions {kind: total}; infractions_per_km {kind: total / km};
          collisions_by_agent_kind; scenes_without_infraction.
Floats are rounded to 4 decimals. Wall-clock timings are in timing.json, not here, so the same seed gives an
identical closed_loop.json. GIFs are written with Pillow (already a dependency): ``Image.save(save_all=True)``.
"""

from __future__ import annotations

import collections
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from mvlad_jax.drive import infractions
from mvlad_jax.evaluate.collision import box_corners
from mvlad_jax.planner import to_ego_frame

PLANNER_LABELS = {"model": "MVLAD (cameras)", "vision_blind": "vision-blind twin", "constant_velocity":
                  "constant velocity", "tracker_oracle": "tracker oracle (log future tracked)",
                  "codebook_oracle": "codebook oracle (log future in the model's codes)",
                  "expert": "expert (log replay)"}


def _round(obj: Any) -> Any:
  if isinstance(obj, dict):
    return {k: _round(v) for k, v in obj.items()}
  if isinstance(obj, (list, tuple)):
    return [_round(v) for v in obj]
  if isinstance(obj, (float, np.floating)):
    return round(float(obj), 4)
  if isinstance(obj, np.integer):
    return int(obj)
  return obj


def overall(scores: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
  km = sum(s["distance_m"] for s in scores) / 1000.0
  totals = {kind: int(sum(s["infractions"][kind] for s in scores)) for kind in infractions.INFRACTION_KINDS}
  by_agent = collections.Counter(e["agent_kind"] for s in scores for e in s["events"]
                                 if e["kind"].startswith("collision"))
  mean = lambda key: float(np.mean([s[key] for s in scores]))  # noqa: E731
  return {
      "driving_score": mean("driving_score"), "driving_score_std": float(np.std([s["driving_score"] for s in scores])),
      "route_completion": mean("route_completion"), "infraction_penalty": mean("infraction_penalty"),
      "distance_km": km, "infractions": totals,
      "infractions_per_km": {kind: (n / km if km > 0 else None) for kind, n in totals.items()},
      "red_light_and_crosswalk_per_km": (totals["red_light"] + totals["crosswalk"]) / km if km > 0 else None,
      "collisions_by_agent_kind": dict(sorted(by_agent.items())),
      "scenes_without_infraction": int(sum(not s["events"] for s in scores)),
      "comfort": {key: float(np.mean([s["comfort"][key] for s in scores])) for key in scores[0]["comfort"]},
  }


def closed_loop_record(scores: Mapping[str, Sequence[dict]], names: Sequence[str], themes, skipped: dict,
                       settings: dict) -> dict[str, Any]:
  planners = {planner: {"overall": overall(per_scene),
                        "scenes": {name: {"theme": theme, "variant": variant, **score}
                                   for name, (theme, variant), score in zip(names, themes, per_scene)}}
              for planner, per_scene in scores.items()}
  return _round({"settings": settings, "penalties": dict(infractions.PENALTIES),
                 "rules": {"speeding_tolerance_mps": infractions.SPEEDING_TOLERANCE,
                           "speeding_min_s": infractions.SPEEDING_MIN_S,
                           "score": "driving_score = route_completion (%) x prod(penalties of the events)"},
                 "scenes": list(names), "skipped": skipped, "planners": planners})


def timing_record(timing: Mapping[str, Mapping[str, list[float]]], batch: int) -> dict[str, Any]:
  """Per planner: median seconds per closed-loop step of each phase (render, state, build, decode, track)."""
  out = {}
  for planner, phases in timing.items():
    medians = {phase: float(np.median(values)) for phase, values in phases.items() if values}
    out[planner] = {"batch": batch, "steps": len(phases.get("decode", [])), "median_s": medians,
                    "step_median_s": float(sum(medians.values()))}
  return _round(out)


def markdown(record: Mapping[str, Any], gifs: Sequence[str]) -> str:
  s = record["settings"]
  lines = [f"# Closed-loop driving: {s['scenes']} held-out scenes x {s['seconds']:g} s", "",
           f"World `{s['world']}`, split `{s['split']}`, seed {s['seed']}; "
           f"cameras {', '.join(s['cameras']) or 'none'}.",
           "Driving score = route completion (%) x product of penalties (" +
           ", ".join(f"{k} {v}" for k, v in record["penalties"].items()) + "). Non-reactive agents; the ego follows "
           "each plan for 0.5 s through the kinematic tracker.", "",
           "| planner | driving score | route completion % | penalty | collisions (ped / veh) | red lights | "
           "crosswalk | speeding | off-road | red light + crosswalk per km | km | max accel | max jerk |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
  for planner, entry in record["planners"].items():
    o, n = entry["overall"], entry["overall"]["infractions"]
    per_km = "n/a" if o["red_light_and_crosswalk_per_km"] is None else f"{o['red_light_and_crosswalk_per_km']:.2f}"
    lines.append(f"| {PLANNER_LABELS.get(planner, planner)} | "
                 f"{o['driving_score']:.1f} ± {o['driving_score_std']:.1f} | "
                 f"{o['route_completion']:.1f} | {o['infraction_penalty']:.3f} | {n['collision_pedestrian']} / "
                 f"{n['collision_vehicle']} | {n['red_light']} | {n['crosswalk']} | {n['speeding']} | "
                 f"{n['off_road']} | {per_km} | {o['distance_km']:.2f} | "
                 f"{o['comfort']['max_abs_accel']:.2f} | {o['comfort']['max_abs_jerk']:.2f} |")
  for planner, why in record["skipped"].items():
    lines.append(f"\n{PLANNER_LABELS.get(planner, planner)}: not run ({why}).")
  lines += ["", "± is the standard deviation over scenes. Per scene:", "",
            "| scene | theme | " + " | ".join(PLANNER_LABELS.get(p, p) for p in record["planners"]) + " |",
            "| --- | --- |" + " --- |" * len(record["planners"])]
  for name in record["scenes"]:
    first = next(iter(record["planners"].values()))["scenes"][name]
    cells = []
    for entry in record["planners"].values():
      scene = entry["scenes"][name]
      kinds = ", ".join(f"{k} {v}" for k, v in scene["infractions"].items() if v)
      cells.append(f"{scene['driving_score']:.0f}" + (f" ({kinds})" if kinds else ""))
    lines.append(f"| {name} | {first['theme']}/{first['variant']} | " + " | ".join(cells) + " |")
  if gifs:
    lines += ["", "## Animated bird's-eye views (model)", ""]
    lines += [f"![{Path(g).stem}]({g})" for g in gifs]
  return "\n".join(lines) + "\n"


def bev_gif(path: Path, scene, renderer, drive, log, label: str, events: Sequence[Mapping[str, Any]] = (), *,
            size: int = 300, metres: float = 60.0) -> None:
  """An animated bird's-eye view (ego-centred, heading up) of one drive, one frame per plan, with the front camera:
  road, lights (stop line in the signal's colour), agents, the ego (blue), the log's ego (white outline), the plan
  (magenta) and the infractions of the last 0.5 s."""
  from PIL import Image, ImageDraw

  from mvlad_jax.data.synth import GRASS, GREEN, KEYFRAME_STEPS, RED, ground_quads

  quads, colours = renderer.ground if renderer is not None else ground_quads(scene)
  quads = quads[..., :2]
  scale = size / metres
  frames = []
  for k, plan in enumerate(drive.plans):
    step = k * KEYFRAME_STEPS
    xy, yaw = drive.xy[step], float(drive.yaw[step])
    c, s = np.cos(yaw), np.sin(yaw)

    def pixels(points: np.ndarray) -> list[tuple[float, float]]:
      fwd, left = to_ego_frame(np.asarray(points, np.float64).reshape(-1, 2), xy, yaw).T
      return list(zip((size / 2 - left * scale).tolist(), (size * 0.7 - fwd * scale).tolist()))

    image = Image.new("RGB", (size, size), GRASS)
    draw = ImageDraw.Draw(image)
    near = np.linalg.norm(quads[:, 0] - xy, axis=-1) < metres
    for quad, colour in zip(quads[near], colours[near]):
      draw.polygon(pixels(quad), fill=tuple(int(v) for v in colour))
    for junction in scene.intersections:
      state = junction.signal_state(step * 0.05)
      if state is not None:
        line = [scene.route.point(junction.s_stop, o) for o in (-1.75, 5.25)]
        draw.line(pixels(np.stack(line)), fill=RED if state == "red" else GREEN, width=3)
    for track in scene.tracks:
      w, l, _ = track.size
      box = np.array([*track.xy[step], l, w, track.yaw[step]])
      draw.polygon(pixels(box_corners(box)), fill=tuple(track.colour), outline=(0, 0, 0))
    ghost, ego = box_corners(infractions.ego_boxes(np.stack([log.xy[step], xy]), np.array([log.yaw[step], yaw])))
    draw.polygon(pixels(ghost), outline=(255, 255, 255))
    draw.polygon(pixels(ego), fill=(0, 120, 255), outline=(255, 255, 255))
    plan_global = xy + np.stack([c * plan[:, 0] - s * plan[:, 1], s * plan[:, 0] + c * plan[:, 1]], -1)
    points = pixels(np.concatenate([xy[None], plan_global]))
    draw.line(points, fill=(255, 0, 200), width=2)
    for p in points[1:]:
      draw.ellipse([p[0] - 2, p[1] - 2, p[0] + 2, p[1] + 2], fill=(255, 0, 200))
    draw.text((4, 4), f"{label} t={k * 0.5:4.1f}s v={drive.speed[step]:4.1f} m/s", fill=(255, 255, 255))
    recent = sorted({e["kind"] for e in events if k * 0.5 - 0.5 < e["time"] <= k * 0.5})
    if recent:
      draw.text((4, 18), " ".join(recent).upper(), fill=(255, 40, 40))
    if renderer is not None:
      front = renderer.images(step, xy, yaw).get("CAM_FRONT")
      if front is not None:
        camera = Image.fromarray(front)
        camera = camera.resize((int(camera.width * size / camera.height), size))
        both = Image.new("RGB", (size + camera.width, size))
        both.paste(image, (0, 0))
        both.paste(camera, (size, 0))
        image = both
    frames.append(image)
  path.parent.mkdir(parents=True, exist_ok=True)
  frames[0].save(path, format="GIF", save_all=True, append_images=frames[1:], duration=500, loop=0)
