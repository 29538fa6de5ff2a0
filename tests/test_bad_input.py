"""Malformed input, one table across every command: each row runs the CLI in this process and must give exit 2, one
line on stderr naming the file (or key) and what is wrong, and write nothing at --out / --workdir.

docs/reliability.md lists the same rows (input -> exit status -> message). Rows marked "convert" go through
`mvlad convert`, whose internals another module owns: they are black-box.
"""

import json
import os
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from mvlad_jax import cli
from tests.helpers.hf import torch_reference, write_hf_folder
from tests.helpers.nuscenes import driving_scene, write_nuscenes

VERSION = "v1.0-bad"
TINY = "configs/tiny.py"
GOOD_PRED = [[float(i), 0.5] for i in range(6)]


@pytest.fixture(scope="module")
def assets(tmp_path_factory, tiny_tokenizer_dir):
  """Good inputs of every kind; each row copies and damages one."""
  from mvlad_jax.actions.codebook import Codebook, save_codebook

  root = tmp_path_factory.mktemp("good")
  hf = write_hf_folder(torch_reference(seed=1), root / "hf", "llada", "float32", shards=2)
  nus = write_nuscenes(root / "nus", VERSION, [driving_scene("scene-0001", 9, 1_000_000, 4.0, 0.1)],
                       {"train": ["scene-0001"]})
  codebook = root / "codebook.npz"
  save_codebook(Codebook(np.random.default_rng(0).normal(size=(64, 2)).astype(np.float32), "waypoint", {}), codebook)
  assert cli.main(["convert", "hf-to-jax", "--hf-dir", str(hf), "--out", str(root / "ckpt"), "--quiet"]) == 0
  return {"hf": hf, "nus": nus, "codebook": codebook, "tokenizer": tiny_tokenizer_dir, "ckpt": root / "ckpt"}


def _copy(src: Path, dst: Path) -> Path:
  (shutil.copytree if src.is_dir() else shutil.copy)(src, dst)
  return dst


def _json(path: Path, obj) -> Path:
  path.write_text(obj if isinstance(obj, str) else json.dumps(obj))
  return path


def _edit_json(path: Path, fn) -> None:
  data = json.loads(path.read_text())
  fn(data)
  path.write_text(json.dumps(data))


# ---------------------------------------------------------------------------------------------------------------------
# Row builders: (tmp, assets) -> (argv, file or key the message must name); --out / --workdir is tmp / "out".


def train_with(*overrides, config=TINY):
  def build(tmp, a):
    return ["train", "--config", str(config(tmp) if callable(config) else config), "--workdir", str(tmp / "out"),
            *overrides], "config"
  return build


def config_file(text, name="bad.py"):
  def build(tmp, a):
    path = _json(tmp / name, text)
    return ["train", "--config", str(path), "--workdir", str(tmp / "out")], str(path)
  return build


def run_config_json(fn):
  def build(tmp, a):
    from mvlad_jax.config import load_config, save_config
    path = tmp / "run" / "config.json"
    save_config(load_config(TINY), path)
    fn(path)
    return ["train", "--config", str(path), "--workdir", str(tmp / "out")], str(path)
  return build


def hf_damaged(fn):
  def build(tmp, a):
    folder = _copy(a["hf"], tmp / "hf")
    named = fn(folder)
    return ["convert", "hf-to-jax", "--hf-dir", str(folder), "--out", str(tmp / "out"), "--quiet"], named
  return build


SHARD1, SHARD2 = "model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"


def _header_length(folder, value):
  path = folder / SHARD1
  data = path.read_bytes()
  path.write_bytes(struct.pack("<Q", value) + data[8:])
  return SHARD1


def _truncate(path: Path, keep: float = 0.5) -> str:
  data = path.read_bytes()
  path.write_bytes(data[:int(len(data) * keep)])
  return path.name


def _index_drop(folder):
  index = folder / "model.safetensors.index.json"
  key = next(iter(json.loads(index.read_text())["weight_map"]))
  _edit_json(index, lambda d: d["weight_map"].pop(key))
  return key


def _tensor_edit(fn):
  def apply(folder):
    from safetensors.numpy import load_file, save_file
    tensors = load_file(str(folder / SHARD2))
    key = next(k for k in sorted(tensors) if k.endswith("ff_proj.weight"))
    tensors[key] = fn(tensors[key])
    save_file(tensors, str(folder / SHARD2))
    return key
  return apply


def ckpt_damaged(fn):
  def build(tmp, a):
    folder = _copy(a["ckpt"], tmp / "ckpt")
    named = fn(folder)
    return ["convert", "jax-to-hf", "--checkpoint", str(folder), "--out", str(tmp / "out"), "--quiet"], named
  return build


def _largest_state_file(folder: Path) -> Path:
  return max((p for p in (folder / "state").rglob("*") if p.is_file() and p.name != "parts.json"),
             key=lambda p: p.stat().st_size)


def plan_with(tokenizer=None, codebook=None, extra=()):
  """`mvlad plan` reads the codebook and the tokenizer before any model or data."""
  def build(tmp, a):
    tok = tokenizer(tmp, a) if tokenizer else a["tokenizer"]
    book = codebook(tmp, a) if codebook else a["codebook"]
    return ["plan", "--config", TINY, "--checkpoint", str(a["ckpt"]), "--sample-token", "t", "--out",
            str(tmp / "out"), f"--config.data.tokenizer_dir={tok}", f"--config.action.codebook_path={book}",
            *extra], str(tok if tokenizer else book)
  return build


def _tokenizer_copy(fn):
  def make(tmp, a):
    folder = _copy(a["tokenizer"], tmp / "tok")
    fn(folder)
    return folder
  return make


def _drop_mask_token(folder):
  def edit(data):
    data["added_tokens"] = [t for t in data["added_tokens"] if t["content"] != "<|mdm_mask|>"]
    data["model"]["vocab"].pop("<|mdm_mask|>", None)
  _edit_json(folder / "tokenizer.json", edit)
  config = folder / "tokenizer_config.json"
  if config.exists():
    _edit_json(config, lambda d: d.get("added_tokens_decoder", {}).pop("3", None))


def _codebook(centroids, mode="waypoint"):
  def make(tmp, a):
    path = tmp / "cb.npz"
    np.savez(path, centroids=centroids, mode=np.asarray(mode), metadata=np.asarray("{}"))
    return path
  return make


def prepare_with(fn, nux=None, qa=None):
  def build(tmp, a):
    root = _copy(a["nus"], tmp / "nus")
    named = fn(root) if fn else None
    argv = ["data", "prepare", "--nuscenes-root", str(root), "--version", VERSION, "--split", "train",
            "--out", str(tmp / "out")]
    if nux is not None:
      named = str(_json(tmp / "Nu_X_train.json", nux(root)))
      argv += ["--nux-dir", str(tmp)]
    if qa is not None:
      named = str(_json(tmp / "NuScenes_train_questions.json", qa(root)))
      argv += ["--qa-dir", str(tmp)]
    return argv, named
  return build


def _table_edit(table, fn):
  def apply(root):
    path = root / VERSION / f"{table}.json"
    rows = json.loads(path.read_text())
    fn(rows)
    path.write_text(json.dumps(rows))
    return f"{table}"
  return apply


def _sample_tokens(root):
  return [r["token"] for r in json.loads((root / VERSION / "sample.json").read_text())]


def score_with(predictions, ground_truth=None):
  def build(tmp, a):
    gt = ground_truth if ground_truth is not None else {"a": {"waypoints": GOOD_PRED, "valid": [1] * 6}}
    p = _json(tmp / "P.json", predictions)
    g = _json(tmp / "G.json", gt)
    named = str(g) if ground_truth is not None else str(p)
    return ["score", "--predictions", str(p), "--ground-truth", str(g), "--out", str(tmp / "out")], named
  return build


def waypoints(array):
  def build(tmp, a):
    path = tmp / "w.npy"
    np.save(path, array)
    return ["codebook", "build", "--waypoints", str(path), "--num-codes", "4", "--out", str(tmp / "out")], str(path)
  return build


ROWS = {
    # configs
    "config: unknown key": (train_with("--config.train.nope=1"), "unknown config key 'train.nope'"),
    "config: wrong type": (train_with("--config.train.steps=many"), "expects an int"),
    "config: bad enum": (train_with("--config.decode.policy=random"), "'decode.policy' must be one of"),
    "config: negative batch size": (train_with("--config.train.global_batch_size=-4"),
                                    "'train.global_batch_size' must be >= 1, got -4"),
    "config: probability out of range": (train_with("--config.train.mask_eps=2"), "'train.mask_eps' must be in"),
    "config: file that raises": (config_file("raise RuntimeError('boom')\n"), "RuntimeError: boom"),
    "config: no get_config": (config_file("x = 1\n"), "defines no get_config()"),
    "config: file not found": (train_with(config=lambda tmp: tmp / "none.py"), "config file not found"),
    "config: run config.json malformed": (run_config_json(lambda p: p.write_text("{")), "malformed JSON"),
    "config: run config.json unknown key": (
        run_config_json(lambda p: _edit_json(p, lambda d: d["train"].__setitem__("speed", 1))),
        "unknown config key 'speed'"),
    # Hugging Face folders (convert)
    "convert: index entry missing": (hf_damaged(_index_drop), "model.transformer"),
    "convert: wrong shape": (hf_damaged(_tensor_edit(lambda w: np.ascontiguousarray(w.T))), "shape"),
    "convert: wrong dtype": (hf_damaged(_tensor_edit(lambda w: w.astype(np.float16))), "dtype"),
    "convert: header length beyond the file": (hf_damaged(lambda f: _header_length(f, 10 ** 6)), SHARD1),
    "convert: header claims terabytes": (hf_damaged(lambda f: _header_length(f, 2 ** 42)), SHARD1),
    "convert: truncated tensor data": (hf_damaged(lambda f: _truncate(f / SHARD2, 0.6)), SHARD2),
    "convert: no config.json": (hf_damaged(lambda f: (f / "config.json").unlink() or "config.json"), "config.json"),
    # our checkpoint folders (convert jax-to-hf reads them with mvlad_jax.checkpoint)
    "checkpoint: no checkpoint.json": (ckpt_damaged(lambda f: (f / "checkpoint.json").unlink() or "checkpoint.json"),
                                       "missing checkpoint.json"),
    "checkpoint: malformed checkpoint.json": (
        ckpt_damaged(lambda f: _json(f / "checkpoint.json", "{kind") and "checkpoint.json"), "malformed JSON"),
    "checkpoint: unknown kind": (
        ckpt_damaged(lambda f: _json(f / "checkpoint.json", {"kind": "gpt", "format": 1}) and "checkpoint.json"),
        "unknown kind 'gpt'"),
    "checkpoint: truncated state file": (ckpt_damaged(lambda f: _truncate(_largest_state_file(f), 0.9)),
                                         "inconsistent with its shape"),
    "checkpoint: state file missing": (ckpt_damaged(lambda f: _largest_state_file(f).unlink() or "state"),
                                       "not a readable safetensors file"),
    # tokenizer folders
    "tokenizer: folder missing": (plan_with(tokenizer=lambda tmp, a: tmp / "no_tokenizer"),
                                  "tokenizer folder not found"),
    "tokenizer: malformed tokenizer.json": (
        plan_with(tokenizer=_tokenizer_copy(lambda f: (f / "tokenizer.json").write_text("{oops"))),
        "cannot load a tokenizer"),
    "tokenizer: mask token absent": (plan_with(tokenizer=_tokenizer_copy(_drop_mask_token)), "mask"),
    # codebook files
    "codebook: NaN centroids": (plan_with(codebook=_codebook(np.full((64, 2), np.nan, np.float32))),
                                "not all finite"),
    "codebook: wrong number of codes": (plan_with(codebook=_codebook(np.zeros((32, 2), np.float32))),
                                        "action.num_codes"),
    "codebook: missing key": (plan_with(codebook=lambda tmp, a: (np.savez(tmp / "cb.npz", x=np.zeros(2)),
                                                                 tmp / "cb.npz")[1]), "missing key 'centroids'"),
    "codebook: waypoints of the wrong shape": (waypoints(np.zeros((10, 3), np.float32)), "expected waypoints"),
    "codebook: waypoints with NaN": (waypoints(np.full((10, 2), np.nan, np.float32)), "finite"),
    # nuScenes tables
    "nuscenes: missing table": (prepare_with(lambda r: (r / VERSION / "log.json").unlink() or "log.json"),
                                "log.json"),
    "nuscenes: malformed table": (prepare_with(lambda r: _json(r / VERSION / "scene.json", "[{") and "scene.json"),
                                  "malformed JSON"),
    "nuscenes: dangling token": (prepare_with(_table_edit("sample_data", lambda rows: rows[0].__setitem__(
        "ego_pose_token", "ego_pose_that_does_not_exist"))), "ego_pose_that_does_not_exist"),
    "nuscenes: non-unit quaternion": (prepare_with(_table_edit("calibrated_sensor", lambda rows: rows[0].__setitem__(
        "rotation", [2.0, 0.0, 0.0, 0.0]))), "quaternion"),
    "nuscenes: image path leaves the data root": (prepare_with(_table_edit(
        "sample_data", lambda rows: rows[0].__setitem__("filename", "../../../etc/passwd"))),
        "leaves the nuScenes root"),
    # Nu-X / QA
    "nux: wrong types": (prepare_with(None, nux=lambda r: {_sample_tokens(r)[0]: {"narration": 3, "reasoning": []}}),
                         "lacks string 'narration'"),
    "nux: not an object": (prepare_with(None, nux=lambda r: [1, 2]), "expected {sample_token"),
    "nux: no entry matches a keyframe": (prepare_with(None, nux=lambda r: {"unknown_token": {
        "narration": "n", "reasoning": "r"}}), "none of its 1 sample tokens"),
    "qa: wrong types": (prepare_with(None, qa=lambda r: {"questions": [{"sample_token": 5}]}), "questions"),
    # predictions / ground truth for `mvlad score`
    "score: prediction of the wrong shape": (score_with({"a": [[1.0, 2.0]] * 5}), "sample_token a"),
    "score: NaN in a prediction": (score_with({"a": [[float("nan"), 0.0]] + GOOD_PRED[1:]}), "sample_token a"),
    "score: duplicate token": (lambda tmp, a: score_with(
        '{"a": %s, "a": %s}' % (json.dumps(GOOD_PRED), json.dumps(GOOD_PRED)))(tmp, a), "appears twice"),
    "score: empty ground truth": (score_with({"a": GOOD_PRED}, ground_truth={}), "nothing to score"),
    "score: no prediction token in the ground truth": (score_with({"b": GOOD_PRED}), "none of its 1 sample tokens"),
    "score: predictions not an object": (score_with([GOOD_PRED]), "expected an object"),
}


@pytest.mark.parametrize("row", list(ROWS))
def test_bad_input_row(row, assets, tmp_path, capsys, monkeypatch):
  monkeypatch.chdir(Path(__file__).resolve().parents[1])
  build, fragment = ROWS[row]
  argv, named = build(tmp_path, assets)
  capsys.readouterr()
  code = cli.main(argv)
  err = "\n".join(line for line in capsys.readouterr().err.strip().splitlines()
                  if "it/s]" not in line and "s/it]" not in line)  # progress bars are not messages
  if os.environ.get("MVLAD_BAD_INPUT_LOG"):  # docs/reliability.md's table is made from this log
    with open(os.environ["MVLAD_BAD_INPUT_LOG"], "a") as log:
      log.write(json.dumps({"row": row, "argv": argv[:2], "code": code,
                            "message": err.replace(str(tmp_path), "TMP")}) + "\n")
  assert code == 2, (code, err)
  assert len(err.splitlines()) == 1, err
  assert fragment in err, err
  assert named in err, (named, err)
  assert not (tmp_path / "out").exists(), "something was written"


def test_table_size():
  assert len(ROWS) >= 30
