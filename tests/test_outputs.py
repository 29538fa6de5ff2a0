"""Every command with --out refuses to destroy what the user did not ask to replace (mvlad_jax.fileio.check_output):
an --out that is an input (or lies inside / holds one), a foreign file or non-empty folder, an earlier output of the
same command without --force. Each refusal is one line, exit 2, before any work, and leaves what was there intact."""

import json

import pytest

from mvlad_jax import cli
from mvlad_jax.fileio import FILE_MARKERS, OUTPUT_MARKER, check_output, mark_output
from mvlad_jax.errors import ConfigError


def _argv(command: str, source: str, out: str) -> list[str]:
  """The command line of ``command`` with ``source`` as its first input and ``out`` as --out."""
  table = {
      "convert hf-to-jax": ["convert", "hf-to-jax", "--hf-dir", source, "--quiet"],
      "convert jax-to-hf": ["convert", "jax-to-hf", "--checkpoint", source, "--quiet"],
      "convert export": ["convert", "export", "--workdir", source],
      "data prepare": ["data", "prepare", "--nuscenes-root", source, "--version", "v1.0-x", "--split", "train"],
      "codebook build": ["codebook", "build", "--waypoints", source, "--num-codes", "4"],
      "codebook report": ["codebook", "report", "--waypoints", source, "--codebook", "missing.npz"],
      "codebook embed": ["codebook", "embed", "--waypoints", source, "--codebook", "missing.npz", "--dim", "4"],
      "evaluate": ["evaluate", "--config", source, "--checkpoint", "missing_ckpt"],
      "plan": ["plan", "--config", source, "--checkpoint", "missing_ckpt", "--sample-token", "t"],
      "score": ["score", "--predictions", source, "--ground-truth", "missing.json"],
      "demo": ["demo", "--config", source],
  }
  return table[command] + ["--out", out]


FILE_OUTPUTS = {"codebook build", "codebook embed", "evaluate", "score"}
FOLDER_INPUTS = {"convert hf-to-jax", "convert jax-to-hf", "convert export", "data prepare"}
COMMANDS = ["convert hf-to-jax", "convert jax-to-hf", "convert export", "data prepare", "codebook build",
            "codebook report", "codebook embed", "evaluate", "plan", "score", "demo"]


def _input(tmp_path, command):
  if command in FOLDER_INPUTS:
    folder = tmp_path / "input"
    folder.mkdir()
    (folder / "config.json").write_text("{}")
    return folder
  path = tmp_path / "input.json"
  path.write_text("{}")
  return path


def _run(argv, capsys) -> tuple[int, str]:
  code = cli.main(argv)
  err = capsys.readouterr().err.strip()
  return code, err


@pytest.mark.parametrize("command", COMMANDS)
def test_refuses_input_foreign_and_unforced_outputs(command, tmp_path, capsys, monkeypatch):
  monkeypatch.chdir(tmp_path)
  source = _input(tmp_path, command)
  before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}

  # --out is the input itself.
  code, err = _run(_argv(command, str(source), str(source)), capsys)
  assert code == 2 and "is the input" in err and len(err.splitlines()) == 1, err
  if command in FOLDER_INPUTS:  # --out holds the input
    code, err = _run(_argv(command, str(source), str(tmp_path)), capsys)
    assert code == 2 and "holds the input" in err, err
  if command not in FOLDER_INPUTS or command == "data prepare":  # --out inside the input (strict inputs only)
    inside = (source / "sub") if source.is_dir() else None
    if inside is not None and command not in ("data prepare", "convert export"):  # those may write inside
      code, err = _run(_argv(command, str(source), str(inside)), capsys)
      assert code == 2 and "lies inside it" in err, err

  # A foreign file / non-empty folder.
  foreign = tmp_path / ("foreign.json" if command in FILE_OUTPUTS else "foreign")
  if command in FILE_OUTPUTS:
    foreign.write_text("precious")
  else:
    foreign.mkdir()
    (foreign / "precious.txt").write_text("precious")
    if command == "data prepare":  # it adds splits to its folder: replacing one is what needs --force
      (foreign / "train.jsonl").write_text("")
  code, err = _run(_argv(command, str(source), str(foreign)), capsys)
  assert code == 2 and "refusing to replace" in err and len(err.splitlines()) == 1, err

  # An earlier output of another command is foreign too, and the message says whose it is.
  mark_output(foreign, "some other")
  code, err = _run(_argv(command, str(source), str(foreign)), capsys)
  assert code == 2 and "written by `mvlad some other`" in err, err

  # An earlier output of the same command: only with --force.
  mark_output(foreign, command)
  code, err = _run(_argv(command, str(source), str(foreign)), capsys)
  assert code == 2 and "pass --force" in err, err
  code, err = _run(_argv(command, str(source), str(foreign)) + ["--force"], capsys)
  assert "pass --force" not in err and "refusing" not in err  # past the check (fails later on the dummy inputs)

  for path, data in before.items():  # the inputs were never touched
    assert path.read_bytes() == data
  if command in FILE_OUTPUTS:
    assert foreign.read_text() == "precious"
  else:
    assert (foreign / "precious.txt").read_text() == "precious"


def test_score_writes_then_needs_force_then_replaces(tmp_path, capsys):
  gt = {"a": {"waypoints": [[float(i), 0.0] for i in range(6)], "valid": [1] * 6}}
  (tmp_path / "G.json").write_text(json.dumps(gt))
  (tmp_path / "P.json").write_text(json.dumps({"a": [[float(i), 1.0] for i in range(6)]}))
  argv = ["score", "--predictions", str(tmp_path / "P.json"), "--ground-truth", str(tmp_path / "G.json"),
          "--out", str(tmp_path / "M.json")]
  assert cli.main(argv) == 0
  assert json.loads((tmp_path / FILE_MARKERS).read_text()) == {"M.json": "score"}
  first = (tmp_path / "M.json").read_text()
  capsys.readouterr()
  assert cli.main(argv) == 2 and "pass --force" in capsys.readouterr().err
  (tmp_path / "P.json").write_text(json.dumps({"a": [[float(i), 2.0] for i in range(6)]}))
  assert cli.main(argv + ["--force"]) == 0
  assert (tmp_path / "M.json").read_text() != first


def test_folder_outputs_are_marked_and_data_prepare_adds_splits(tmp_path):
  out = tmp_path / "prepared"
  out.mkdir()
  (out / "train.jsonl").write_text("")
  mark_output(out, "data prepare")
  assert json.loads((out / OUTPUT_MARKER).read_text()) == {"command": "data prepare"}
  adds = lambda split: tuple(f"{split}{s}" for s in (".jsonl", ".store"))  # noqa: E731
  check_output(out, "data prepare", adds=adds("val"))  # another split: no --force needed
  with pytest.raises(ConfigError, match="pass --force"):
    check_output(out, "data prepare", adds=adds("train"))
  check_output(out, "data prepare", adds=adds("train"), force=True)
  empty = tmp_path / "empty"
  empty.mkdir()
  check_output(empty, "demo")  # an empty folder holds nothing to lose
  with pytest.raises(ConfigError, match="is a file"):
    check_output(tmp_path / "prepared" / "train.jsonl", "demo")
