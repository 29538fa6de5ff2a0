"""The paper's stage 2 (joint VLA fine-tuning) on LLaDA-8B: stage 1's setup with reasoning targets added.

Start from the stage-1 workdir's last checkpoint: `--config.train.init_checkpoint=WORKDIR1`.
"""

import dataclasses
import importlib.util
from pathlib import Path

from mvlad_jax import config as C


def get_config() -> C.Config:
  spec = importlib.util.spec_from_file_location("_s1", Path(__file__).with_name("llada8b_stage1.py"))
  stage1 = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(stage1)
  base = stage1.get_config()
  return dataclasses.replace(base, name="llada8b_stage2", train=dataclasses.replace(base.train, stage=2))
