"""`mvlad convert hf-to-jax --hf-dir DIR --out CKPT`, `mvlad convert jax-to-hf --checkpoint CKPT --out DIR` and
`mvlad convert export --workdir W --out CKPT` (a training run -> a model checkpoint).

Both directions go through mvlad_jax.convert.dispatch, which picks the converter (llada, siglip, llada_v) by the
folder's keys or the checkpoint's kind.
"""

from __future__ import annotations

import argparse

from mvlad_jax.convert import dispatch  # imports no jax: a "llada" conversion runs without it


def add_arguments(parser: argparse.ArgumentParser) -> None:
  from mvlad_jax.cli import add_progress_argument
  from mvlad_jax.fileio import add_force_argument

  sub = parser.add_subparsers(dest="direction", metavar="SUBCOMMAND", required=True)
  to_jax = sub.add_parser("hf-to-jax", help="a Hugging Face LLaDA folder (either layout) -> our checkpoint")
  to_jax.add_argument("--hf-dir", required=True, help="folder with config.json and safetensors")
  to_jax.add_argument("--out", required=True, help="checkpoint folder to write (replaced only when complete)")
  to_hf = sub.add_parser("jax-to-hf", help="our checkpoint -> Hugging Face folder, original LLaDA layout")
  to_hf.add_argument("--checkpoint", required=True, help="checkpoint folder (from hf-to-jax or training)")
  to_hf.add_argument("--out", required=True, help="folder to write (replaced only when complete)")
  to_hf.add_argument("--max-shard-mb", type=int, default=5 * 1024, help="largest safetensors shard, MiB")
  export = sub.add_parser("export", help="a training workdir's weights -> an 'mvlad' checkpoint folder")
  export.add_argument("--workdir", required=True, help="training run folder (config.json + checkpoints/)")
  export.add_argument("--out", required=True, help="checkpoint folder to write (replaced only when complete)")
  export.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
  export.add_argument("--merge-lora", action="store_true", help="fold the LoRA adapters into the kernels")
  for p, run in ((to_jax, _hf_to_jax), (to_hf, _jax_to_hf), (export, _export)):
    add_force_argument(p)
    p.set_defaults(_run=run)
  for p in (to_jax, to_hf):
    add_progress_argument(p, "--quiet")


_INPUTS = {"hf-to-jax": "hf_dir", "jax-to-hf": "checkpoint", "export": "workdir"}


def main(args: argparse.Namespace) -> int:
  from mvlad_jax.fileio import check_output, mark_output

  command = f"convert {args.direction}"
  source = getattr(args, _INPUTS[args.direction])
  # An export may go inside its training workdir (WORKDIR/export); a converted folder never inside its source.
  check_output(args.out, command, inputs=() if args.direction == "export" else (source,),
               roots=(source,) if args.direction == "export" else (), force=args.force)
  code = args._run(args)
  mark_output(args.out, command)
  return code


def _export(args: argparse.Namespace) -> int:
  step = dispatch.export_workdir(args.workdir, args.out, step=args.step, merge_lora=args.merge_lora)
  print(f"wrote {args.out}: step {step} of {args.workdir}")
  return 0


def _hf_to_jax(args: argparse.Namespace) -> int:
  kind = dispatch.detect(args.hf_dir) or "llada"
  config = dispatch.hf_to_jax(args.hf_dir, args.out, progress=not args.no_progress, kind=kind)
  print(f"wrote {args.out}: {dispatch.summary(kind, config)}")
  return 0


def _jax_to_hf(args: argparse.Namespace) -> int:
  dispatch.jax_to_hf(args.checkpoint, args.out, max_shard_bytes=args.max_shard_mb * 1024 * 1024,
                     progress=not args.no_progress)
  print(f"wrote {args.out}")
  return 0
