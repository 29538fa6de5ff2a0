"""The old name of `configs/llada8b.py:stage2` (kept so recorded commands still run)."""

from pathlib import Path

from mvlad_jax.config import config_from_file


def get_config():
  return config_from_file(Path(__file__).with_name("llada8b.py"), "stage2")
