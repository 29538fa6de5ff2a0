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
    ("action.loss_weights=1,2", "'action.loss_weights' expects 3 comma-separated values, got 2"),
    ("action.loss_weights=[1, 2]", "action.loss_weights: expects 3 values, got 2"),
    ("decode.policy=beam", "'decode.policy' must be one of action_priority, global_confidence, semi_ar, got 'beam'"),
])
def test_bad_overrides_name_the_key(override, fragment):
  with pytest.raises(ConfigError, match=None) as e:
    C.load_config("configs/tiny.py", [override])
  assert fragment in str(e.value)


def test_json_round_trip(tmp_path):
  for path in ["configs/tiny.py", "configs/tiny.py:stage2", "configs/llada8b.py:stage1", "configs/llada8b.py:stage2"]:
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
  assert C.load_config("configs/tiny.py:stage2").train.stage == 2
  s1, s2 = C.load_config("configs/llada8b.py:stage1"), C.load_config("configs/llada8b.py:stage2")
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


# ----------------------------------------------------------------------------------------------------------------------
# Variants (FILE:ARG) and the one load-time check of every enum-like field


def test_variants_and_the_old_file_names_load_the_same_configs():
  tiny, stage2 = C.load_config("configs/tiny.py"), C.load_config("configs/tiny.py:stage2")
  assert C.load_config("configs/tiny.py:stage1") == tiny
  assert stage2 == dataclasses.replace(tiny, name="tiny_stage2", train=dataclasses.replace(tiny.train, stage=2))
  assert C.load_config("configs/tiny_stage2.py") == stage2
  assert C.load_config("configs/llada8b.py") == C.load_config("configs/llada8b_stage1.py")
  assert C.load_config("configs/llada8b.py:stage2") == C.load_config("configs/llada8b_stage2.py")
  demo, quick = C.load_config("configs/demo.py"), C.load_config("configs/demo.py:quick")
  assert demo.vision.cameras == ("CAM_FRONT",) and demo.model == tiny.model
  assert quick.data.synth_scenes < demo.data.synth_scenes and quick.train.steps < demo.train.steps
  drive = C.load_config("configs/demo.py:drive")  # the closed-loop recipe: the demo plus the overrides it was run with
  assert drive == dataclasses.replace(
      demo, action=dataclasses.replace(demo.action, mode="displacement"),
      data=dataclasses.replace(demo.data, route_input=True, ego_history_dropout=0.5, route_perturbation=0.5,
                               oversample_hard=2),
      train=dataclasses.replace(demo.train, action_soft_tau=0.25))
  assert C.split_variant("configs/tiny.py:stage2") == (C.Path("configs/tiny.py"), "stage2")
  assert C.split_variant("/runs/a:b/config.json") == (C.Path("/runs/a:b/config.json"), "")


def test_unknown_variant_is_one_line_naming_the_known_ones():
  with pytest.raises(ConfigError, match=r"unknown variant 'stage3' \(stage1, stage2\)"):
    C.load_config("configs/tiny.py:stage3")
  with pytest.raises(ConfigError, match="defines no variants"):
    C.load_config("configs/tiny_stage2.py:stage2")  # get_config() of the alias takes no argument


def choice_fields():
  """(dotted key, allowed values) of every Literal field of every section."""
  from mvlad_jax.config_checks import choices
  import typing

  out = []
  for section in dataclasses.fields(C.Config):
    cls = typing.get_type_hints(C.Config)[section.name]
    for field, hint in typing.get_type_hints(cls).items():
      if choices(hint) is not None:
        out.append((f"{section.name}.{field}", choices(hint)))
  return out


def test_the_enum_like_fields_are_literals():
  keys = {key for key, _ in choice_fields()}
  assert keys >= {"model.param_dtype", "model.compute_dtype", "model.remat", "model.attention", "lora.dtype",
                  "lora.targets", "vision.param_dtype", "vision.compute_dtype", "vision.remat", "action.mode",
                  "action.embedding_scale", "data.ego_state", "train.trainable", "train.loss_balance",
                  "decode.policy", "decode.schedule", "decode.action_readout"}


@pytest.mark.parametrize("key, allowed", choice_fields())
def test_a_bad_choice_is_refused_at_load_naming_key_and_choices(key, allowed):
  with pytest.raises(ConfigError) as e:
    C.load_config("configs/tiny.py", [f"{key}=bogus"])
  message = str(e.value)
  assert "\n" not in message and f"'{key}'" in message and "'bogus'" in message
  assert all(value in message for value in allowed), message


def test_a_bad_choice_in_a_config_file_or_json_is_refused_at_load(tmp_path):
  (tmp_path / "typo.py").write_text(
      "import dataclasses\nfrom mvlad_jax import config as C\n\n\ndef get_config():\n"
      "  base = C.config_from_file('configs/tiny.py')\n"
      "  return dataclasses.replace(base, decode=dataclasses.replace(base.decode, policy='action_prority'))\n")
  with pytest.raises(ConfigError, match=r"typo\.py: config key 'decode\.policy' must be one of action_priority, "
                                        r"global_confidence, semi_ar, got 'action_prority'"):
    C.load_config(tmp_path / "typo.py")
  (tmp_path / "trainable.py").write_text(
      "import dataclasses\nfrom mvlad_jax import config as C\n\n\ndef get_config():\n"
      "  base = C.config_from_file('configs/tiny.py')\n"
      "  return dataclasses.replace(base, train=dataclasses.replace(base.train, trainable=('lora', 'vision')))\n")
  with pytest.raises(ConfigError, match=r"'train\.trainable' holds 'lora'; each item must be one of action_rows"):
    C.load_config(tmp_path / "trainable.py")
  data = C.to_dict(C.Config())
  data["model"]["remat"] = "everything"
  (tmp_path / "c.json").write_text(__import__("json").dumps(data))
  with pytest.raises(ConfigError, match=r"model\.remat: expects one of none, full, "):
    C.load_config(tmp_path / "c.json")


def test_the_literals_are_the_choices_the_code_implements():
  """Each Literal against the table of the module that acts on the value (the build- and decode-time lookups)."""
  import typing

  from mvlad_jax.actions.codebook import MODES
  from mvlad_jax.diffusion import decode, loss
  from mvlad_jax.models import compute, lora
  from mvlad_jax.train import optimizer

  assert set(typing.get_args(C.Remat)) == {"none", *compute.REMAT_POLICIES}
  assert typing.get_args(C.TrainableGroup) == optimizer.TRAINABLE_GROUPS
  assert typing.get_args(C.LoRATarget) == lora.LORA_TARGETS
  assert typing.get_args(C.ActionMode) == MODES
  assert typing.get_args(C.LossBalance) == loss.BALANCES
  assert (typing.get_args(C.Policy), typing.get_args(C.Schedule), typing.get_args(C.Readout)) == (
      decode.POLICIES, decode.SCHEDULES, decode.READOUTS)
