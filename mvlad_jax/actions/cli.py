"""`mvlad codebook build | report | embed`: the action codebook from waypoints, its report, its embeddings.

  build   --waypoints FILE.npy --num-codes N --seed S [--max-iter I] [--tol T] [--mode M] --out CODEBOOK.npz
  report  --codebook C --waypoints FILE.npy --out DIR
  embed   --codebook C --waypoints FILE.npy --dim D [--model-dim d_model] [--steps ...] --out E.npz

FILE.npy is float [M, 2] waypoints or [T, S, 2] trajectories (flattened to waypoints; displacement mode needs
trajectories). On a CPU-only machine, build spreads the points over one XLA device per core (data parallel).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

from mvlad_jax.errors import DataError


def add_arguments(parser: argparse.ArgumentParser) -> None:
  from mvlad_jax.cli import add_config_argument, add_progress_argument
  from mvlad_jax.fileio import add_force_argument

  commands = parser.add_subparsers(dest="codebook_command", metavar="SUBCOMMAND", required=True)

  build = commands.add_parser("build", help="K-Means codebook of waypoints")
  build.add_argument("--waypoints", required=True, help="float .npy: [M, 2] waypoints or [T, S, 2] trajectories")
  build.add_argument("--num-codes", type=int, required=True)
  build.add_argument("--seed", type=int, default=0)
  build.add_argument("--max-iter", type=int, default=300)
  build.add_argument("--tol", type=float, default=1e-4, help="relative, as sklearn's (0 = run --max-iter updates)")
  build.add_argument("--mode", choices=("waypoint", "displacement"), default="waypoint")
  build.add_argument("--mirror", action="store_true",
                     help="fit on the points and their left-right mirror images (y -> -y), then make the codes exactly "
                     "symmetric about the heading (actions.codebook.symmetrize; beyond the paper)")
  build.add_argument("--out", required=True, help="CODEBOOK.npz")
  build.set_defaults(_run=_build)

  report = commands.add_parser("report", help="quantisation error per horizon, usage histogram, pictures")
  embed = commands.add_parser("embed", help="pre-train geometry-aware action embeddings")
  for sub in (report, embed):  # both read a codebook and the waypoints (or trajectories) it encodes
    sub.add_argument("--codebook", required=True)
    sub.add_argument("--waypoints", required=True)
  report.add_argument("--out", required=True, help="output folder")
  report.set_defaults(_run=_report)

  embed.add_argument("--dim", type=int, required=True, help="embedding width D")
  embed.add_argument("--model-dim", type=int, default=None, help="d_model; != D learns a projection [D, d_model]")
  add_config_argument(embed, missing="its action section gives the defaults; default: ActionConfig's")
  embed.add_argument("--steps", type=int, default=None)
  embed.add_argument("--batch-size", type=int, default=None)
  embed.add_argument("--lr", type=float, default=None)
  embed.add_argument("--seed", type=int, default=0)
  embed.add_argument("--out", required=True, help="E.npz")
  add_progress_argument(embed)
  embed.set_defaults(_run=_embed)
  for sub in (build, report, embed):
    add_force_argument(sub)
  # One virtual CPU device per core for the data-parallel K-Means (no effect on accelerators; only before jax).
  flags = os.environ.get("XLA_FLAGS", "")
  if "jax" not in sys.modules and "xla_force_host_platform_device_count" not in flags:
    os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={os.cpu_count() or 1}".strip()


def main(args: argparse.Namespace) -> int:
  from mvlad_jax.fileio import check_output, mark_output

  command = f"codebook {args.codebook_command}"
  inputs = (args.waypoints, getattr(args, "codebook", None), getattr(args, "config", None))
  check_output(args.out, command, inputs=inputs, force=args.force,
               kind="dir" if args.codebook_command == "report" else "file")
  code = args._run(args)
  mark_output(args.out, command)
  return code


def _points_for(data, mode: str):
  from mvlad_jax.actions.codebook import trajectory_steps

  if data.ndim == 2:
    if mode == "displacement":
      raise DataError("displacement mode needs trajectories [T, S, 2], got waypoints [M, 2]")
    return data
  return trajectory_steps(data, mode).reshape(-1, 2)


def _build(args) -> int:
  from mvlad_jax.actions.codebook import Codebook, fit_codebook, load_waypoints, save_codebook

  started = time.perf_counter()
  data = load_waypoints(args.waypoints)
  points = _points_for(data, args.mode)
  if args.max_iter < 1:
    raise DataError(f"--max-iter must be >= 1, got {args.max_iter}")
  result = fit_codebook(points, args.num_codes, mirror=args.mirror, seed=args.seed, max_iter=args.max_iter,
                        tol=args.tol, where=str(args.waypoints))
  metadata = {"seed": args.seed, "inertia": result.inertia, "iterations": result.iterations,
              "max_iter": args.max_iter, "tol": args.tol, "num_points": int(points.shape[0]),
              "steps_per_trajectory": int(data.shape[1]) if data.ndim == 3 else None,
              "source": os.path.basename(str(args.waypoints)), **({"mirror": True} if args.mirror else {})}
  save_codebook(Codebook(result.centroids, args.mode, metadata), args.out)
  print(json.dumps({"out": str(args.out), "num_codes": args.num_codes, "inertia": result.inertia,
                    "iterations": result.iterations, "points": int(points.shape[0]),
                    "seconds": round(time.perf_counter() - started, 3)}))
  return 0


def _report(args) -> int:
  from mvlad_jax.actions.codebook import load_codebook, load_waypoints
  from mvlad_jax.actions.report import write_report

  codebook = load_codebook(args.codebook)
  report = write_report(codebook, load_waypoints(args.waypoints), args.out)
  summary = {name: round(value["mean_m"], 4) for name, value in report["quantization_error"].items()}
  print(json.dumps({"out": str(args.out), "mean_error_m": summary, "unused_codes": report["unused_codes"]}))
  return 0


def _embed(args) -> int:
  from mvlad_jax.actions.codebook import load_codebook, load_waypoints
  from mvlad_jax.actions.embed_train import train_action_embeddings
  from mvlad_jax.actions.embeddings import save_action_embeddings
  from mvlad_jax.config import ActionConfig, load_config, to_dict

  action = load_config(args.config, args.config_overrides).action if args.config else ActionConfig()
  if args.dim < 1:
    raise DataError(f"--dim must be >= 1, got {args.dim}")
  codebook = load_codebook(args.codebook)
  points = _points_for(load_waypoints(args.waypoints), codebook.mode)
  action = dataclasses.replace(action, embed_steps=args.steps or action.embed_steps,
                               embed_batch_size=args.batch_size or action.embed_batch_size,
                               embed_lr=args.lr or action.embed_lr)
  result = train_action_embeddings(codebook, points, action, args.dim, args.model_dim, args.seed,
                                   progress=not args.no_progress)
  settings = {"dim": args.dim, "model_dim": args.model_dim, "seed": args.seed, "action": to_dict(action)}
  metadata = {"codebook": os.path.basename(str(args.codebook)), "settings": settings, "report": result.report}
  save_action_embeddings(args.out, result.embeddings, result.projection, metadata)
  report = {k: v for k, v in result.report.items() if k != "history"}
  print(json.dumps({"out": str(args.out), **report}))
  return 0

