"""`mvlad data prepare` (nuScenes + Nu-X + nuScenes-QA -> prepared split) and `mvlad data synth` (synthetic world)."""

from __future__ import annotations

import argparse

from mvlad_jax.cli import add_config_argument, add_progress_argument
from mvlad_jax.data.synth import add_arguments_synth, main_synth
from mvlad_jax.fileio import add_force_argument, check_output, mark_output


def add_arguments(parser: argparse.ArgumentParser) -> None:
  subparsers = parser.add_subparsers(dest="data_command", metavar="SUBCOMMAND", required=True)
  prepare = subparsers.add_parser("prepare", help="extract keyframes of one split into DIR/SPLIT.{jsonl,store}")
  prepare.add_argument("--nuscenes-root", required=True, help="folder holding VERSION/ (the 13 tables) and samples/")
  prepare.add_argument("--version", required=True, help="e.g. v1.0-trainval, v1.0-mini, v1.0-synth")
  prepare.add_argument("--split", required=True, help="official split name, or one from VERSION/splits.json")
  prepare.add_argument("--out", required=True, help="output folder")
  prepare.add_argument("--nux-dir", default="", help="folder with Nu_X_{train,val}.json (optional)")
  prepare.add_argument("--qa-dir", default="", help="folder with NuScenes_{train,val}_questions.json (optional)")
  add_config_argument(prepare, default="", missing="its data/vision sections set steps, cameras, boxes")
  prepare.add_argument("--no-image-check", action="store_true", help="do not require every camera image on disk")
  add_force_argument(prepare)
  add_progress_argument(prepare)
  prepare.set_defaults(_run=_main_prepare)
  synth = subparsers.add_parser("synth", help="write a synthetic nuScenes-format world")
  synth.set_defaults(_run=main_synth)
  add_arguments_synth(synth)


def main(args: argparse.Namespace) -> int:
  return args._run(args)


def _main_prepare(args: argparse.Namespace) -> int:
  from mvlad_jax.data.nuscenes import ExtractOptions
  from mvlad_jax.data.prepare import extract_options, format_summary, prepare

  # The folder may hold other splits (earlier runs): only this split's files are replaced, with --force.
  split_files = tuple(f"{args.split}{suffix}" for suffix in (".jsonl", ".store", ".qa.jsonl", ".qa.store",
                                                              ".summary.json"))
  check_output(args.out, "data prepare", inputs=(args.config,), force=args.force, adds=split_files,
               roots=(args.nuscenes_root, args.nux_dir, args.qa_dir))
  options = ExtractOptions(check_images=not args.no_image_check)
  if args.config:
    from mvlad_jax.config import load_config
    options = extract_options(load_config(args.config, args.config_overrides), check_images=not args.no_image_check)
  summary = prepare(args.nuscenes_root, args.version, args.split, args.out, options,
                    nux_dir=args.nux_dir or None, qa_dir=args.qa_dir or None, progress=not args.no_progress)
  mark_output(args.out, "data prepare")
  print(format_summary(summary))
  print(f"wrote {args.out}/{args.split}.jsonl and {args.split}.store")
  return 0
