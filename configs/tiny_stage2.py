"""configs/tiny.py, stage 2 (joint actions + reasoning)."""

import dataclasses
import importlib.util
from pathlib import Path

from mvlad_jax import config as C


def get_config() -> C.Config:
  spec = importlib.util.spec_from_file_location("_tiny", Path(__file__).with_name("tiny.py"))
  tiny = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(tiny)
  base = tiny.get_config()
  return dataclasses.replace(base, name="tiny_stage2", train=dataclasses.replace(base.train, stage=2))
