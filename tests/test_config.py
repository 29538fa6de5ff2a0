import dataclasses

import pytest

from mvlad_jax import config as C
from mvlad_jax.errors import ConfigError


def test_overrides_parse_by_field_type(tmp_path):
  cfg = C.load_config("configs/tiny.py", [
      "model.num_layers=3", "lora.targets=q_proj,v_proj", "mesh.shape=[2,4,1]", "train.learning_rate=1e-4",
      "lora.enabled=false", "vision.cameras=CAM_FRONT"])
  assert cfg.model.num_layers == 3
  assert cfg.lora.targets == ("q_proj", "v_proj")
  assert cfg.mesh.shape == (2, 4, 1)
  assert cfg.train.learning_rate == 1e-4
  assert cfg.lora.enabled is False
  assert cfg.vision.cameras == ("CAM_FRONT",)


@pytest.mark.parametrize("override, fragment", [
    ("model.nope=1", "'model.nope'"),
    ("nope.x=1", "'nope.x'"),
    ("model.num_layers=x", "'model.num_layers' expects an int"),
    ("lora.enabled=maybe", "'lora.enabled' expects a bool"),
    ("model=1", "'model' is a section"),
    ("model.num_layers.x=1", "'model.num_layers' is a value"),
    ("mesh.logical_axis_rules=[[1", "malformed JSON"),
    ("train.steps", "not key=value"),
])
def test_bad_overrides_name_the_key(override, fragment):
  with pytest.raises(ConfigError, match=None) as e:
    C.load_config("configs/tiny.py", [override])
  assert fragment in str(e.value)


def test_json_round_trip(tmp_path):
  for path in ["configs/tiny.py", "configs/tiny_stage2.py", "configs/llada8b_stage1.py", "configs/llada8b_stage2.py"]:
    cfg = C.load_config(path)
    C.save_config(cfg, tmp_path / "c.json")
    assert C.read_config_json(tmp_path / "c.json") == cfg


def test_json_unknown_key_is_an_error(tmp_path):
  data = C.to_dict(C.Config())
  data["model"]["bogus"] = 1
  (tmp_path / "c.json").write_text(__import__("json").dumps(data))
  with pytest.raises(ConfigError, match="bogus"):
    C.read_config_json(tmp_path / "c.json")


def test_stage_configs():
  assert C.load_config("configs/tiny_stage2.py").train.stage == 2
  s1, s2 = C.load_config("configs/llada8b_stage1.py"), C.load_config("configs/llada8b_stage2.py")
  assert (s1.train.stage, s2.train.stage) == (1, 2)
  assert s1.lora.rank == 256 and s1.train.global_batch_size == 32
  assert dataclasses.replace(s2, train=s1.train, name=s1.name) == s1


def test_missing_config_file():
  with pytest.raises(ConfigError, match="not found"):
    C.load_config("configs/does_not_exist.py")


@pytest.mark.parametrize("override, key", [("data.prepared_dir=gs://bucket/prepared", "data.prepared_dir"),
                                           ("train.init_checkpoint=s3://b/llada", "train.init_checkpoint"),
                                           ("action.codebook_path=hf://org/cb", "action.codebook_path")])
def test_url_paths_are_refused_naming_the_key(override, key):
  """Paths go through the local file system; a URL would become a local folder named 'gs:'."""
  with pytest.raises(ConfigError, match=f"^{key}: .* is a URL"):
    C.load_config("configs/tiny.py", [override])
  C.load_config("configs/tiny.py", ["data.prepared_dir=/gcs/bucket/prepared"])


def test_cli_refuses_a_url_flag_with_one_line(capsys):
  from mvlad_jax import cli
  assert cli.main(["train", "--config", "configs/tiny.py", "--workdir", "gs://b/w"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("mvlad train: error: --workdir: 'gs://b/w' is a URL")
