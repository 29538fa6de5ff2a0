"""Bad Hugging Face folders and checkpoints: one-line error naming the key or file, exit 2, nothing written."""

import json
import shutil

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

import mvlad_jax
from mvlad_jax import cli
from mvlad_jax.errors import CheckpointError

from tests.helpers.hf import torch_reference, write_hf_folder

SHARD2 = "model-00002-of-00003.safetensors"


@pytest.fixture(scope="module")
def good_folder(tmp_path_factory):
  return write_hf_folder(torch_reference(seed=1), tmp_path_factory.mktemp("good") / "hf", "llada", "float32",
                         shards=3)


def edit_index(folder, fn):
  path = folder / "model.safetensors.index.json"
  index = json.loads(path.read_text())
  fn(index["weight_map"])
  path.write_text(json.dumps(index))


def edit_shard(folder, name, fn):
  tensors = load_file(str(folder / name))
  fn(tensors)
  save_file(tensors, str(folder / name))


def shard_of(folder, key):
  return json.loads((folder / "model.safetensors.index.json").read_text())["weight_map"][key]


def edit_tensor(key, fn):
  def apply(folder):
    edit_shard(folder, shard_of(folder, key), lambda t: t.__setitem__(key, fn(t[key])))
  return apply


def drop_key(key):
  def apply(folder):
    name = shard_of(folder, key)
    edit_shard(folder, name, lambda t: t.pop(key))
    edit_index(folder, lambda m: m.pop(key))
  return apply


def add_key(key):
  def apply(folder):
    edit_shard(folder, SHARD2, lambda t: t.__setitem__(key, np.zeros((4,), np.float32)))
    edit_index(folder, lambda m: m.__setitem__(key, SHARD2))
  return apply


def edit_config(**changes):
  def apply(folder):
    config = json.loads((folder / "config.json").read_text())
    config.update(changes)
    (folder / "config.json").write_text(json.dumps(config))
  return apply


UP1 = "model.transformer.blocks.1.up_proj.weight"
FF0 = "model.transformer.blocks.0.ff_proj.weight"
CASES = {
    "missing shard": (lambda f: (f / SHARD2).unlink(), SHARD2),
    "index names a missing file": (
        lambda f: edit_index(f, lambda m: m.__setitem__(UP1, "model-00009-of-00003.safetensors")),
        "model-00009-of-00003.safetensors"),
    "index names a key its file lacks": (
        lambda f: edit_index(f, lambda m: m.__setitem__(
            UP1, next(n for n in sorted(set(m.values())) if n != m[UP1]))), UP1),
    "absent key": (drop_key(UP1), UP1),
    "unexpected key": (add_key("model.transformer.blocks.0.rotary.inv_freq"),
                       "model.transformer.blocks.0.rotary.inv_freq"),
    "wrong shape": (edit_tensor(FF0, lambda w: np.ascontiguousarray(w.T)), FF0),
    "wrong dtype": (edit_tensor(FF0, lambda w: w.astype(np.float16)), FF0),
    "config has more layers than tensors": (edit_config(n_layers=3), "model.transformer.blocks.2."),
    "config mlp size differs from tensors": (edit_config(mlp_hidden_size=64), FF0),
    "unsupported tied weights": (edit_config(weight_tying=True), "weight_tying"),
    "no config.json": (lambda f: (f / "config.json").unlink(), "config.json"),
    "no weights": (lambda f: [p.unlink() for p in f.glob("model*")], "model.safetensors"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_bad_folder_fails_with_one_line_and_leaves_nothing(tmp_path, capsys, good_folder, case):
  mutate, named = CASES[case]
  folder = tmp_path / "hf"
  shutil.copytree(good_folder, folder)
  mutate(folder)
  out = tmp_path / "out" / "ck"
  rc = cli.main(["convert", "hf-to-jax", "--hf-dir", str(folder), "--out", str(out), "--quiet"])
  err = capsys.readouterr().err.strip()
  assert rc == 2
  assert len(err.splitlines()) == 1 and err.startswith("mvlad convert: error:"), err
  assert named in err, err
  assert not out.exists()
  assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())  # no partial temp folder


def test_good_folder_converts(tmp_path, good_folder):
  assert cli.main(["convert", "hf-to-jax", "--hf-dir", str(good_folder), "--out", str(tmp_path / "ck"),
                   "--quiet"]) == 0
  assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]


def test_bad_checkpoints_are_reported(tmp_path, capsys):
  with pytest.raises(CheckpointError, match="checkpoint not found"):
    mvlad_jax.load_checkpoint(tmp_path / "nowhere")
  (tmp_path / "half").mkdir()
  (tmp_path / "half" / "config.json").write_text("{}")
  with pytest.raises(CheckpointError, match="checkpoint.json"):
    mvlad_jax.load_checkpoint(tmp_path / "half")
  rc = cli.main(["convert", "jax-to-hf", "--checkpoint", str(tmp_path / "half"), "--out", str(tmp_path / "o")])
  assert rc == 2 and "half" in capsys.readouterr().err and not (tmp_path / "o").exists()
