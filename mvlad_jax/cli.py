"""The `mvlad` command line: one subcommand per job, each implemented in the module that owns the concept.

docs/cli.md is the convention every command follows: a command module exposes ``add_arguments(parser)`` and
``main(args) -> int`` and is imported only when its command runs (so `mvlad --help` is fast); subcommands
``set_defaults(_run=fn)``; ``add_config_argument`` / ``add_progress_argument`` are the one ``--config`` and the one
``--no-progress``; overrides that no config takes are refused; bad input (``MvladError``) is one line on stderr, exit 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import signal
import sys

from mvlad_jax import compile_cache
from mvlad_jax.errors import DISK_FULL_ERRNOS, MvladError, Terminated, raise_on_sigterm

# command -> (module, one-line help). Modules may define nested subcommands in add_arguments.
COMMANDS = {
    "convert": ("mvlad_jax.convert.cli", "convert checkpoints: hf-to-jax, jax-to-hf"),
    "codebook": ("mvlad_jax.actions.cli", "action codebook: build, report, embed"),
    "data": ("mvlad_jax.data.cli", "datasets: prepare (nuScenes + Nu-X + QA), synth (synthetic nuScenes world)"),
    "train": ("mvlad_jax.train.cli", "train MVLAD (stage 1 or 2), resuming from the workdir"),
    "plan-memory": ("mvlad_jax.train.memory_plan", "compile the train step ahead of time and print per-device memory"),
    "evaluate": ("mvlad_jax.evaluate.cli", "decode a split and compute planning, caption and QA metrics"),
    "score": ("mvlad_jax.evaluate.planning", "score any planner's predictions against ground truth (L2)"),
    "plan": ("mvlad_jax.evaluate.plan_cli", "plan one sample: print trajectory + explanation, save pictures"),
    "drive": ("mvlad_jax.drive.cli", "closed-loop driving in the synthetic world: driving score and infractions"),
    "demo": ("mvlad_jax.demo", "the whole pipeline on a synthetic world, on the CPU"),
}


def add_config_argument(parser: argparse.ArgumentParser, *, required: bool = False, default: str | None = None,
                        missing: str = "") -> None:
  """``--config FILE[:VARIANT]``; ``missing`` says what a command does without one (when it is optional)."""
  help_text = "config file: configs/*.py[:VARIANT] or a run's config.json; --config.KEY=VALUE overrides a field"
  parser.add_argument("--config", required=required, default=default, metavar="FILE[:VARIANT]",
                      help=f"{help_text} ({missing})" if missing else help_text)


def add_progress_argument(parser: argparse.ArgumentParser, *aliases: str) -> None:
  """``--no-progress``; ``aliases`` (an older spelling still in use) are accepted but not listed in --help."""
  parser.add_argument("--no-progress", action="store_true", help="no progress bars or status lines")
  for alias in aliases:
    parser.add_argument(alias, dest="no_progress", action="store_true", help=argparse.SUPPRESS)


def override_error(args: argparse.Namespace, overrides: list[str]) -> str | None:
  """Why ``overrides`` cannot apply to this command (None when they can)."""
  if not overrides:
    return None
  if "config" not in vars(args):
    return f"--config.{overrides[0]}: this command takes no config, so --config.* overrides have nothing to set"
  if not args.config and not getattr(args, "checkpoint", None):  # no file, and no recorded config to fall back to
    return "--config.* overrides need --config FILE"
  return None


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
  parser = argparse.ArgumentParser(prog="mvlad", description="MVLAD-AD masked VLA diffusion planner in JAX.")
  subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
  chosen = next((a for a in argv if not a.startswith("-")), None)
  for name, (module_name, help_text) in COMMANDS.items():
    sub = subparsers.add_parser(name, help=help_text, description=help_text)
    if name == chosen:
      module = importlib.import_module(module_name)
      module.add_arguments(sub)
      sub.set_defaults(_main=module.main)
  return parser


def main(argv: list[str] | None = None) -> int:
  argv = sys.argv[1:] if argv is None else list(argv)
  compile_cache.enable()  # before any command module imports jax (MVLAD_COMPILE_CACHE=off turns it off)
  parser = build_parser(argv)
  args, unknown = parser.parse_known_args(argv)
  if args.command is None:
    parser.print_help()
    return 2
  # Dotted config overrides (--config.model.num_layers=2) are collected here for every command.
  is_override = lambda item: item.startswith("--config.") and "=" in item  # noqa: E731
  overrides = [item[len("--config."):] for item in unknown if is_override(item)]
  rest = [item for item in unknown if not is_override(item)]
  if rest:
    parser.error(f"unrecognized arguments: {' '.join(rest)}")
  refused = override_error(args, overrides)
  if refused:
    print(f"mvlad {args.command}: error: {refused}", file=sys.stderr)
    return 2
  args.config_overrides = overrides
  if not os.environ.get("MVLAD_DEBUG"):  # orbax's absl warnings and background-thread tracebacks are not messages
    logging.getLogger("absl").setLevel(logging.CRITICAL)
  previous = raise_on_sigterm()  # `mvlad train` saves a checkpoint instead once its loop runs (train.distributed)
  try:
    from mvlad_jax.fileio import require_local
    for name, value in vars(args).items():
      require_local(value, f"--{name.replace('_', '-')}")
    return int(args._main(args) or 0)
  except MvladError as e:
    print(f"mvlad {args.command}: error: {e}", file=sys.stderr)
    return 2
  except KeyboardInterrupt:
    print(f"mvlad {args.command}: interrupted", file=sys.stderr)
    return 130
  except Terminated:
    print(f"mvlad {args.command}: terminated (SIGTERM); no partial output was written", file=sys.stderr)
    return 143
  except OSError as e:
    # numpy's tofile reports a full disk as a short write without an errno ("N requested and M written").
    if e.errno not in DISK_FULL_ERRNOS and not (e.errno is None and " requested and " in str(e)):
      raise
    print(f"mvlad {args.command}: error: disk full or file size limit writing {e.filename or 'a file'} "
          f"({e.strerror or e}); the earlier output is unchanged", file=sys.stderr)
    return 1
  finally:
    if previous is not None:
      signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
  sys.exit(main())
