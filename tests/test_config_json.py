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


def test_a_stored_config_from_before_a_new_logical_axis_still_loads(tmp_path):
  """A config.json written before the "lora_rank" rule existed (the lr x0.3 demo checkpoints) gains today's default
  rule for it, after its own; a rule it does store, even a replicated one, is kept as stored."""
  import json

  from mvlad_jax.config import read_config_json

  data = json.loads(json.dumps(__import__("dataclasses").asdict(load_config("configs/tiny.py"))))
  data["mesh"]["logical_axis_rules"] = [r for r in data["mesh"]["logical_axis_rules"]
                                        if r[0] not in ("lora_rank", "ego_hidden")]
  data["mesh"]["logical_axis_rules"].insert(0, ["ego_hidden", "tensor"])
  (tmp_path / "config.json").write_text(json.dumps(data))
  rules = read_config_json(tmp_path / "config.json").mesh.logical_axis_rules
  assert rules[-1] == ("lora_rank", "fsdp") and rules[0] == ("ego_hidden", "tensor")
  assert [name for name, _ in rules].count("ego_hidden") == 1  # the stored rule, not the default as well
  assert read_config_json(tmp_path / "config.json") == load_config(tmp_path / "config.json")


def test_decode_action_steps_takes_the_decoders_own_range():
  # -1 is the decoder's proportional share (diffusion/decode.py), so loading must accept it; below is an error
  assert load_config("configs/tiny.py", ["decode.action_steps=-1"]).decode.action_steps == -1
  with pytest.raises(ConfigError, match="'decode.action_steps' must be >= -1, got -2"):
    load_config("configs/tiny.py", ["decode.action_steps=-2"])


def test_a_retired_key_at_its_off_value_still_loads(tmp_path):
  # data.synth_recovery was removed; run folders written before that hold it (0 unless the run used it)
  import json

  from mvlad_jax.config import to_dict
  original = load_config("configs/tiny.py")
  stored = to_dict(original)
  stored["data"]["synth_recovery"] = 0
  (tmp_path / "config.json").write_text(json.dumps(stored))
  assert load_config(tmp_path / "config.json") == original
  stored["data"]["synth_recovery"] = 10
  (tmp_path / "config.json").write_text(json.dumps(stored))
  with pytest.raises(ConfigError, match="'synth_recovery' = 10 was removed"):
    load_config(tmp_path / "config.json")
