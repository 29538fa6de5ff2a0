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
  # The stage-2 mix, explicit: one nuScenes-QA question per drive keyframe (config.py, DataConfig), so about half
  # of each batch plans and explains (Nu-X) and half answers; 8 epochs count over the ~28k drive keyframes.
  data = dataclasses.replace(base.data, use_qa=True, max_qa_per_keyframe=1)
  return dataclasses.replace(base, name="llada8b_stage2", data=data, train=dataclasses.replace(base.train, stage=2))
