import subprocess
import sys


def test_help_lists_every_command():
  out = subprocess.run([sys.executable, "-m", "mvlad_jax.cli", "--help"], capture_output=True, text=True, check=True)
  for command in ["convert", "codebook", "data", "train", "plan-memory", "evaluate", "score", "plan", "demo"]:
    assert command in out.stdout


import pytest  # noqa: E402

from mvlad_jax import cli  # noqa: E402

SUBCOMMANDS = {"convert": ("hf-to-jax", "jax-to-hf", "export"), "codebook": ("build", "report", "embed"),
               "data": ("prepare", "synth")}


def help_text(capsys, argv):
  with pytest.raises(SystemExit) as e:
    cli.main([*argv, "--help"])
  assert e.value.code == 0, argv
  return capsys.readouterr().out


def test_every_command_and_subcommand_has_help(capsys):
  for command in cli.COMMANDS:
    text = help_text(capsys, [command])
    assert f"mvlad {command}" in text
    for sub in SUBCOMMANDS.get(command, ()):
      assert sub in text and f"mvlad {command} {sub}" in help_text(capsys, [command, sub])


@pytest.mark.parametrize("argv", [
    ["train"], ["plan-memory"], ["drive"], ["evaluate"], ["plan"], ["demo"], ["data", "prepare"],
    ["codebook", "embed"]])
def test_the_config_flag_is_one_form(capsys, argv):
  text = help_text(capsys, argv)
  assert "--config FILE[:VARIANT]" in text and "--config.KEY=VALUE" in " ".join(text.split())


@pytest.mark.parametrize("argv", [["train"], ["demo"], ["drive"], ["data", "prepare"], ["codebook", "embed"],
                                  ["convert", "hf-to-jax"], ["convert", "jax-to-hf"]])
def test_one_progress_flag(capsys, argv):
  text = help_text(capsys, argv)
  assert "--no-progress" in text and "--quiet" not in text


def test_convert_keeps_quiet_as_a_hidden_alias():
  args = cli.build_parser(["convert"]).parse_args(["convert", "hf-to-jax", "--hf-dir", "a", "--out", "b", "--quiet"])
  assert args.no_progress is True


@pytest.mark.parametrize("argv, why", [
    (["convert", "hf-to-jax", "--hf-dir", "h", "--out", "o"], "takes no config"),
    (["convert", "jax-to-hf", "--checkpoint", "c", "--out", "o"], "takes no config"),
    (["convert", "export", "--workdir", "w", "--out", "o"], "takes no config"),
    (["score", "--predictions", "p", "--ground-truth", "g", "--out", "o"], "takes no config"),
    (["codebook", "build", "--waypoints", "w", "--num-codes", "4", "--out", "o"], "takes no config"),
    (["codebook", "report", "--codebook", "c", "--waypoints", "w", "--out", "o"], "takes no config"),
    (["data", "synth", "--out", "o"], "takes no config"),
    (["codebook", "embed", "--codebook", "c", "--waypoints", "w", "--dim", "4", "--out", "o"], "need --config FILE"),
    (["data", "prepare", "--nuscenes-root", "r", "--version", "v", "--split", "s", "--out", "o"],
     "need --config FILE"),
])
def test_overrides_are_refused_where_no_config_takes_them(capsys, tmp_path, argv, why):
  """Exit 2 and one line before anything runs (nothing is read or written: the paths do not exist)."""
  argv = [a if a not in ("o", "w", "c", "h", "p", "g", "r") else str(tmp_path / a) for a in argv]
  assert cli.main([*argv, "--config.train.steps=5"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith(f"mvlad {argv[0]}: error: ") and why in err[0], err
  assert not any(tmp_path.iterdir())
