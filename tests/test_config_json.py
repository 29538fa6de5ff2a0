"""A run's recorded config.json is accepted wherever a config file is (`--config RUN/config.json`, or `--config RUN`),
overrides still apply and ranges are checked; evaluate/plan default --config to the checkpoint's own config."""

import pytest

from mvlad_jax.config import load_config, save_config
from mvlad_jax.errors import ConfigError
from mvlad_jax.evaluate.model_loading import config_path


def test_run_config_json_loads_with_overrides(tmp_path):
  original = load_config("configs/tiny.py", ["train.steps=7"])
  save_config(original, tmp_path / "run" / "config.json")
  assert load_config(tmp_path / "run" / "config.json") == original
  assert load_config(tmp_path / "run") == original  # the run folder itself
  assert load_config(tmp_path / "run" / "config.json", ["train.steps=9"]).train.steps == 9
  with pytest.raises(ConfigError, match="'train.global_batch_size' must be >= 1, got -4"):
    load_config(tmp_path / "run" / "config.json", ["train.global_batch_size=-4"])


def test_config_defaults_to_the_checkpoints_own(tmp_path):
  (tmp_path / "run" / "checkpoints" / "8").mkdir(parents=True)
  (tmp_path / "run" / "config.json").write_text("{}")
  assert config_path(None, tmp_path / "run") == str(tmp_path / "run" / "config.json")
  assert config_path(None, tmp_path / "run" / "checkpoints" / "8") == str(tmp_path / "run" / "config.json")
  assert config_path("configs/tiny.py", tmp_path / "run") == "configs/tiny.py"
  with pytest.raises(ConfigError, match="records no config.json"):
    config_path(None, tmp_path / "elsewhere")
