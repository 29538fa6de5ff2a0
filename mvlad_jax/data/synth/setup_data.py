"""Everything a config needs before training when its dataset is missing: the synthetic world, its prepared splits,
an in-process tokenizer and the action codebook, all in one cache folder.

Cache folder: data.synth_cache_dir, else $MVLAD_CACHE, else ~/.cache/mvlad_jax; inside it
``synth-<version>-<scenes>scenes-seed<seed>-gen<generator version>/`` holds world/ (nuScenes format + Nu-X + QA),
prepared/ (train and val), tokenizer/ and CODEBOOK.npz. Each piece is built only when absent (each write is atomic;
a lock file serialises concurrent callers), so the second call is instant. Used by `mvlad train` and the demo.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
from pathlib import Path
from typing import Iterator

from mvlad_jax.compile_cache import default_cache_root
from mvlad_jax.config import Config
from mvlad_jax.data.synth.generate import GENERATOR_VERSION, synthesize
from mvlad_jax.errors import ConfigError

SPLITS = ("train", "val")


def cache_root(config: Config) -> Path:
  """data.synth_cache_dir, else the project's cache folder (compile_cache.default_cache_root)."""
  if config.data.synth_cache_dir:
    return Path(config.data.synth_cache_dir).expanduser()
  return default_cache_root()


def synth_folder(config: Config) -> Path:
  """The cache folder of a config's world: named by version, scene count, seed and the generator's version."""
  d = config.data
  return cache_root(config) / (f"synth-{d.version.removeprefix('v1.0-')}-{d.synth_scenes}scenes-seed{d.synth_seed}"
                               f"-gen{GENERATOR_VERSION}")


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
  folder.mkdir(parents=True, exist_ok=True)
  with open(folder / ".lock", "w") as handle:
    fcntl.flock(handle, fcntl.LOCK_EX)  # released when the file closes, whether the block succeeds or not
    yield


def _say(message: str, quiet: bool) -> None:
  if not quiet:
    print(f"mvlad: {message}", flush=True)


def build_codebook(config: Config, prepared_dir: Path, path: Path) -> None:
  """K-Means codebook (action.num_codes, action.mode) of the train split's fully valid future waypoints (and their
  mirror images with action.codebook_mirror)."""
  from mvlad_jax.actions.codebook import Codebook, fit_codebook, save_codebook, trajectory_steps
  from mvlad_jax.data.prepare import full_futures

  points = trajectory_steps(full_futures(prepared_dir, "train"), config.action.mode).reshape(-1, 2)
  result = fit_codebook(points, config.action.num_codes, mirror=config.action.codebook_mirror,
                        seed=config.data.synth_seed)
  save_codebook(Codebook(result.centroids, config.action.mode,
                         {"source": str(prepared_dir / "train.store"), "points": int(points.shape[0]),
                          "inertia": float(result.inertia), "iterations": int(result.iterations),
                          **({"mirror": True} if config.action.codebook_mirror else {})}), path)


def ensure_data(config: Config, *, quiet: bool = False) -> Config:
  """``config`` with data.prepared_dir / nuscenes_root / tokenizer_dir and action.codebook_path pointing at usable
  files: unchanged when its prepared split exists, else the synthetic world built in the cache (data.synth_if_missing).
  """
  data = config.data
  if data.prepared_dir and (Path(data.prepared_dir) / f"{data.train_split}.store").is_dir():
    return config
  if not data.synth_if_missing:
    where = data.prepared_dir or "(data.prepared_dir is empty)"
    raise ConfigError(f"prepared data not found: {where}; run `mvlad data prepare`, or set "
                      "data.synth_if_missing=true to train on the synthetic world")
  folder = synth_folder(config)
  world, prepared = folder / "world", folder / "prepared"
  digits = data.ego_state == "digits"  # the in-process tokenizer with digit splitting (its own folder)
  # each codebook mode its own cached file (the plain waypoint one keeps its old name)
  variant = config.action.mode + ("-mirror" if config.action.codebook_mirror else "")
  codebook_path = folder / ("CODEBOOK.npz" if variant == "waypoint" else f"CODEBOOK-{variant}.npz")
  tokenizer_dir = folder / ("tokenizer-digits" if digits else "tokenizer")
  version = data.version
  with _locked(folder):
    if not (world / version).is_dir():
      _say(f"dataset missing: synthesising a {data.synth_scenes}-scene world into {world} (cached for next time)",
           quiet)
      synthesize(world, data.synth_scenes, data.synth_seed, name=version.removeprefix("v1.0-"), progress=not quiet)
    for split in SPLITS:
      if not (prepared / f"{split}.store").is_dir():
        from mvlad_jax.data.prepare import extract_options, prepare
        _say(f"preparing the {split} split into {prepared}", quiet)
        prepare(world, version, split, prepared, extract_options(config), nux_dir=world, qa_dir=world,
                progress=not quiet)
    if not (tokenizer_dir / "tokenizer_config.json").is_file():
      from mvlad_jax.data.pipeline import corpus_from_prepared
      from mvlad_jax.data.tokenizer import train_tokenizer
      _say(f"training a {config.model.vocab_size}-token tokenizer on the world's texts into {tokenizer_dir}", quiet)
      train_tokenizer(corpus_from_prepared(prepared, "train"), config.model.vocab_size, tokenizer_dir,
                      split_digits=digits)
    if not codebook_path.is_file():
      _say(f"building the {config.action.num_codes}-code action codebook {codebook_path}", quiet)
      build_codebook(config, prepared, codebook_path)
  data = dataclasses.replace(data, prepared_dir=str(prepared), nuscenes_root=str(world),
                             tokenizer_dir=data.tokenizer_dir or str(tokenizer_dir))
  action = dataclasses.replace(config.action, codebook_path=config.action.codebook_path or str(codebook_path))
  return dataclasses.replace(config, data=data, action=action)
