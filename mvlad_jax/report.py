"""The demo's report: the metrics table, loss curves, sample pictures, explanations and answers, as Markdown.

Pure functions of the demo's results (mvlad_jax.demo): ``markdown`` renders the text, ``loss_curves`` and
``draw_samples`` write the pictures (each PNG atomically), ``improvements`` and ``summary_line`` condense the metrics.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

BASELINES = ("constant_velocity", "vision_blind")
TABLE_KEYS = ("l2_at_1s", "l2_at_2s", "l2_at_3s", "l2_at_avg", "l2_cumulative_3s", "l2_cumulative_avg")
TABLE_ROWS = (("model", "MVLAD (tiny, with CAM_FRONT)"), ("vision_blind", "same model, trained without images"),
              ("constant_velocity", "constant velocity"))


def read_metrics_log(workdir: str | Path) -> list[dict[str, Any]]:
  """The complete JSON records of WORKDIR/metrics.jsonl (missing file: none; a torn last line is skipped)."""
  path = Path(workdir) / "metrics.jsonl"
  if not path.is_file():
    return []
  records = []
  for line in path.read_text().splitlines():
    try:
      record = json.loads(line)
    except json.JSONDecodeError:
      continue
    if isinstance(record, dict) and "step" in record and "loss" in record:
      records.append(record)
  return records


def improvements(entries: Mapping[str, Mapping[str, Any]], key: str) -> dict[str, Optional[float]]:
  """1 - model / baseline of ``key`` for each baseline (0.15 = the model's error is 15% lower); None if unknown."""
  model = entries["model"].get(key)
  values = {baseline: entries.get(baseline, {}).get(key) for baseline in BASELINES}
  return {baseline: None if model is None or not value else float(1.0 - model / value)
          for baseline, value in values.items()}


def _cell(value: Any) -> str:
  return "n/a" if value is None else f"{value:.3f}"


def summary_line(metrics: Mapping[str, Any]) -> str:
  gains = metrics.get("improvement_at_3s", {})
  parts = [f"L2@3s model {_cell(metrics['model'].get('l2_at_3s'))} m"]
  for baseline in BASELINES:
    gain = gains.get(baseline)
    parts.append(f"{baseline} {_cell(metrics[baseline].get('l2_at_3s'))} m"
                 + ("" if gain is None else f" ({100 * gain:+.0f}% better)" if gain >= 0 else f" ({100 * gain:.0f}%)"))
  return ", ".join(parts)


def loss_curves(path: str | Path, runs: Mapping[str, Sequence[Mapping[str, Any]]]) -> None:
  """Training loss against step, one line per run (stage 2 continues after stage 1 on the x axis)."""
  from mvlad_jax.evaluate.plots import pyplot, save_png

  figure, axes = pyplot().subplots(figsize=(7, 4), dpi=100)
  offsets: dict[str, int] = {}
  for name, records in runs.items():
    if not records:
      continue
    variant = name.split(" stage")[0]
    steps = np.array([r["step"] for r in records]) + offsets.get(variant, 0)
    axes.plot(steps, [r["loss"] for r in records], label=name, linestyle="-" if "stage 1" in name else "--")
    offsets[variant] = int(steps[-1])
  axes.set_xlabel("step (stage 2 continues stage 1)")
  axes.set_ylabel("training loss")
  axes.grid(alpha=0.3)
  axes.legend(fontsize=8)
  figure.tight_layout()
  save_png(figure, path, 100)


def pick_tokens(ground_truth: Mapping[str, Mapping[str, Any]], count: int) -> list[str]:
  """``count`` fully valid keyframe tokens spread evenly over the split (sorted tokens, first and last included)."""
  tokens = sorted(t for t, g in ground_truth.items() if np.all(np.asarray(g["valid"]) != 0))
  if not tokens or count < 1:
    return []
  indices = np.unique(np.linspace(0, len(tokens) - 1, min(count, len(tokens))).round().astype(int))
  return [tokens[i] for i in indices]


def draw_samples(folder: Path, config, outputs: Mapping[str, Any], constant_velocity: Mapping[str, np.ndarray],
                 count: int) -> list[dict[str, Any]]:
  """Front-camera and BEV pictures of ``count`` val keyframes; returns what the report says about each."""
  from mvlad_jax.data.store import Store
  from mvlad_jax.evaluate import plots

  model = outputs["model"]
  store = Store(Path(config.data.prepared_dir) / f"{config.data.eval_split}.store")
  rows = {store.text("sample_token", i): i for i in range(len(store))}
  root = Path(store.info["nuscenes_root"])
  version = store.info.get("version", config.data.version)
  samples = []
  for index, token in enumerate(pick_tokens(model.ground_truth, count)):
    raw = store[rows[token]]
    truth = np.asarray(model.ground_truth[token]["waypoints"], np.float64)
    predictions = {"model": np.asarray(model.trajectories[token]), "constant_velocity": constant_velocity[token]}
    blind = outputs.get("vision_blind")
    if blind is not None and token in blind.trajectories:
      predictions["vision_blind"] = np.asarray(blind.trajectories[token])
    errors = {name: float(np.linalg.norm(p[-1] - truth[-1])) for name, p in predictions.items()}
    title = "L2@3s " + ", ".join(f"{name} {value:.2f} m" for name, value in errors.items())
    bev, camera = f"bev_{index}.png", f"camera_{index}.png"
    plots.save_keyframe_plots(folder / bev, folder / camera, raw, predictions["model"], truth, root, version, token,
                              bev_title=f"{store.text('scene_name', rows[token])}: {title}")
    samples.append({"token": token, "scene": store.text("scene_name", rows[token]), "bev": f"figures/{bev}",
                    "camera": f"figures/{camera}", "l2_at_3s": errors,
                    "explanation": model.explanations.get(token, ""),
                    "reference": model.references.get(token, {})})
  return samples


def _quote(text: str) -> str:
  return text.replace("|", "\\|").replace("\n", " ") or "(empty)"


def markdown(metrics: Mapping[str, Any], samples: Sequence[Mapping[str, Any]], model_outputs: Any,
             answers: Sequence[Mapping[str, str]]) -> str:
  """The report text (links are relative to the demo folder)."""
  gains = metrics.get("improvement_at_3s", {})
  seconds = metrics.get("seconds", {})
  world = metrics.get("world", {})
  table = ["| planner | " + " | ".join(TABLE_KEYS) + " | samples |", "|" + "---|" * (len(TABLE_KEYS) + 2)]
  for name, label in TABLE_ROWS:  # the L2 figures (metres) of the model and both baselines
    entry = metrics.get(name, {})
    table.append(f"| {label} | " + " | ".join(_cell(entry.get(k)) for k in TABLE_KEYS)
                 + f" | {entry.get('num_scored', 'n/a')} |")
  lines = ["# MVLAD-AD demo", "",
           f"A tiny MVLAD (random-init backbone and vision tower) trained on the CPU through stage 1 and stage 2 on a "
           f"synthetic {world.get('scenes', '?')}-scene nuScenes-format world (seed {world.get('seed', '?')}), "
           f"evaluated on its held-out val scenes. Everything took {seconds.get('total', 0):.0f} s.", "",
           "## Planning (L2, metres, val keyframes with a full 3 s future)", "", "\n".join(table), ""]
  for baseline in BASELINES:
    gain = gains.get(baseline)
    lines.append(f"- L2 at 3 s vs {baseline}: " + ("n/a" if gain is None else f"{100 * gain:+.1f}% "
                                                  f"({'lower error' if gain >= 0 else 'higher error'})"))
  evaluation = metrics.get("evaluation", {}).get("model", {})
  extra = {k: evaluation.get(k) for k in ("collision_rate_3s", "meteor", "cider", "time_to_trajectory_median_s",
                                         "time_to_full_output_median_s") if evaluation.get(k) is not None}
  if extra:
    lines += ["", "Other model metrics: " + ", ".join(f"{k} {v:.4g}" for k, v in extra.items()) + "."]
  lines += ["", "## Training", "", "![loss curves](figures/loss_curves.png)", "",
            "## Action codebook", "", "![codebook centroids](figures/codebook/centroids.png) "
            "![code usage](figures/codebook/usage.png)", "", "## Samples", ""]
  for sample in samples:
    errors = ", ".join(f"{k} {v:.2f} m" for k, v in sample["l2_at_3s"].items())
    reference = sample.get("reference") or {}
    lines += [f"### {sample['scene']} / `{sample['token']}`", "", f"L2 at 3 s: {errors}", "",
              f"![front camera]({sample['camera']}) ![bird's-eye view]({sample['bev']})", "",
              f"- generated explanation: {_quote(sample.get('explanation', ''))}",
              f"- reference: {_quote(' '.join(v for v in (reference.get('narration', ''), reference.get('reasoning', '')) if v))}",
              ""]
  if answers:
    lines += ["## Sample answers (nuScenes-QA style)", "", "| question | answer | reference |", "|---|---|---|"]
    lines += [f"| {_quote(a['question'])} | {_quote(a['answer'])} | {_quote(a['reference'])} |" for a in answers]
    lines.append("")
  lines += ["## Timings (s)", "", ", ".join(f"{k} {v}" for k, v in seconds.items()), ""]
  return "\n".join(lines)
