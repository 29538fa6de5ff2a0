"""Training faults: SIGTERM saves at the next step and the continuation is identical (1 and 2 processes); a damaged
newest checkpoint falls back to the newest intact one (or one line when none is); one live run per workdir; the kill
soak's short version (benchmarks/soak_resume.py)."""

import importlib.util
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mvlad_jax.errors import CheckpointError
from mvlad_jax.train.checkpoint import DAMAGED_DIR, FILES_RECORD, WorkdirLock
from mvlad_jax.train.loop import train

from tests.helpers.train import SyntheticBatches, tiny_config

REPO = Path(__file__).resolve().parents[2]
RUNNER = Path(__file__).with_name("run_synthetic.py")
STEPS = 8
OVERRIDES = ("vision.enabled=false", "data.use_images=false", f"train.steps={STEPS}", "train.checkpoint_every=2",
             "train.warmup_steps=2", "train.keep_checkpoints=2")


def _soak_module():
  spec = importlib.util.spec_from_file_location("soak_resume", REPO / "benchmarks" / "soak_resume.py")
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module


soak = _soak_module()


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
  return tmp_path_factory.mktemp("jax_cache")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
  """The uninterrupted run (in this process): its workdir and its losses."""
  workdir = tmp_path_factory.mktemp("reference")
  config = tiny_config(*OVERRIDES)
  train(config, workdir, SyntheticBatches(config), progress=False)
  return workdir, soak.losses(workdir)


def _wait_for_step(workdir, step, child, timeout=300):
  deadline = time.time() + timeout
  while soak.logged_step(workdir) < step and child.poll() is None and time.time() < deadline:
    time.sleep(0.02)
  assert child.poll() is None, f"the run ended before the signal:\n{child.stdout.read()}"


@pytest.mark.slow
def test_sigterm_saves_at_next_step_and_continues_identically(tmp_path, reference, cache):
  env = soak.child_env(cache)
  workdir = tmp_path / "run"
  child = subprocess.Popen([sys.executable, str(RUNNER), str(workdir), *OVERRIDES], cwd=REPO, env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
  _wait_for_step(workdir, 3, child)
  child.send_signal(signal.SIGTERM)
  out, _ = child.communicate(timeout=300)
  assert child.returncode == 0, out[-3000:]
  stopped = int(out.split("preempted at step ")[1].split()[0])
  assert 3 <= stopped < STEPS and (workdir / "checkpoints" / str(stopped) / FILES_RECORD).is_file()
  assert soak.logged_step(workdir) == stopped
  again = subprocess.run([sys.executable, str(RUNNER), str(workdir), *OVERRIDES], cwd=REPO, env=env,
                         capture_output=True, text=True, timeout=300)
  assert again.returncode == 0 and f"finished at step {STEPS}" in again.stdout, again.stdout + again.stderr
  assert soak.losses(workdir) == reference[1]  # bit for bit


_TWO = """
import os, sys, time
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
os.environ["JAX_PLATFORMS"] = "cpu"
sys.path.insert(0, {tests!r})
from mvlad_jax.train import distributed
distributed.initialize(distributed.detect(sys.argv[1], 2, int(sys.argv[2]), env={{}}))
import jax
from tests.helpers.train import SyntheticBatches, tiny_config
from mvlad_jax.train.loop import train

class Rows(SyntheticBatches):  # this process's half of every global batch
  def __next__(self):
    # A real step lasts seconds; the preemption notice takes a moment to reach every process through the
    # coordination service, and on an idle machine these tiny steps all finished before it arrived.
    time.sleep(0.5)
    batch = super().__next__()
    half = len(batch["token_ids"]) // 2
    return {{k: v[jax.process_index() * half:(jax.process_index() + 1) * half] for k, v in batch.items()}}

config = tiny_config(*{overrides!r})
result = train(config, sys.argv[3], Rows(config), progress=False)
print(("preempted" if result.preempted else "finished") + f" at step {{result.final_step}}", flush=True)
"""


@pytest.mark.slow
@pytest.mark.multiprocess
def test_sigterm_on_two_processes_saves_the_same_step(tmp_path, reference, cache):
  script = tmp_path / "two.py"
  script.write_text(_TWO.format(tests=str(REPO), overrides=OVERRIDES))
  env = {k: v for k, v in soak.child_env(cache).items() if k != "XLA_FLAGS"}
  workdir = tmp_path / "run"

  def launch():
    with socket.socket() as s:
      s.bind(("127.0.0.1", 0))
      address = f"127.0.0.1:{s.getsockname()[1]}"
    return [subprocess.Popen([sys.executable, str(script), address, str(i), str(workdir)], cwd=REPO, env=env,
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]

  procs = launch()
  _wait_for_step(workdir, 3, procs[0])
  procs[1].send_signal(signal.SIGTERM)  # one process told: both stop at the same step
  outs = [p.communicate(timeout=300)[0] for p in procs]
  assert [p.returncode for p in procs] == [0, 0], "\n".join(o[-2000:] for o in outs)
  stopped = {int(o.split("preempted at step ")[1].split()[0]) for o in outs}
  assert len(stopped) == 1, outs
  step = stopped.pop()
  assert 3 <= step < STEPS and (workdir / "checkpoints" / str(step)).is_dir()
  procs = launch()
  outs = [p.communicate(timeout=300)[0] for p in procs]
  assert [p.returncode for p in procs] == [0, 0], "\n".join(o[-2000:] for o in outs)
  assert all(f"finished at step {STEPS}" in o for o in outs)
  got = soak.losses(workdir)
  assert sorted(got) == list(range(1, STEPS + 1))
  # Two processes each feed half of the same global batch: the same run as one process, up to float reordering
  # of the cross-process reductions.
  assert got == pytest.approx(reference[1], rel=1e-5)


def _damage(folder: Path, kind: str) -> str:
  """Damages checkpoint ``folder``; returns the words the warning must contain."""
  files = sorted((p for p in folder.rglob("*") if p.is_file() and p.name != FILES_RECORD),
                 key=lambda p: p.stat().st_size)
  if kind == "truncated":
    largest = files[-1]
    largest.write_bytes(largest.read_bytes()[:-10])
    return "truncated file"
  if kind == "missing":
    files[-1].unlink()
    return "missing file"
  shutil.rmtree(folder)
  folder.mkdir()
  return "empty folder"


@pytest.mark.parametrize("kind", ["truncated", "missing", "empty"])
def test_damaged_latest_checkpoint_falls_back(kind, tmp_path, reference, capsys):
  workdir = tmp_path / "run"
  shutil.copytree(reference[0], workdir)
  config = tiny_config(*OVERRIDES[:-1], "train.keep_checkpoints=2")
  words = _damage(workdir / "checkpoints" / str(STEPS), kind)
  result = train(config, workdir, SyntheticBatches(config), progress=False)
  err = capsys.readouterr().err
  assert words in err and f"checkpoints/{STEPS} is damaged" in err, err
  assert result.start_step == STEPS - 2 and result.final_step == STEPS
  assert soak.losses(workdir) == reference[1]  # redone from the older checkpoint: the same losses
  assert len(list((workdir / DAMAGED_DIR).iterdir())) == 1  # set aside, not deleted


def test_no_intact_checkpoint_is_one_line(tmp_path, reference, capsys):
  from mvlad_jax import cli

  workdir = tmp_path / "run"
  shutil.copytree(reference[0], workdir)
  for step in (STEPS - 2, STEPS):
    _damage(workdir / "checkpoints" / str(step), "missing")
  config = tiny_config(*OVERRIDES)
  with pytest.raises(CheckpointError, match="no intact checkpoint"):
    train(config, workdir, SyntheticBatches(config), progress=False)
  assert sorted(p.name for p in (workdir / "checkpoints").iterdir()) == [str(STEPS - 2), str(STEPS)]  # untouched


def test_one_live_run_per_workdir(tmp_path):
  config = tiny_config(*OVERRIDES)
  with WorkdirLock(tmp_path):
    with pytest.raises(CheckpointError, match=f"pid {os.getpid()}.*one run per workdir"):
      train(config, tmp_path, SyntheticBatches(config), progress=False)
  # A holder killed with SIGKILL leaves nothing stuck.
  holder = subprocess.Popen([sys.executable, "-c", "import sys, time; sys.path.insert(0, sys.argv[1]);"
                             "from mvlad_jax.train.checkpoint import WorkdirLock;"
                             "lock = WorkdirLock(sys.argv[2]).acquire();"
                             "print('held', flush=True); time.sleep(600)", str(REPO), str(tmp_path)],
                            stdout=subprocess.PIPE, text=True)
  assert holder.stdout.readline().strip() == "held"
  with pytest.raises(CheckpointError, match=f"pid {holder.pid}"):
    WorkdirLock(tmp_path).acquire()
  holder.kill()
  holder.wait()
  WorkdirLock(tmp_path).acquire().release()


@pytest.mark.slow
def test_kill_soak_short(tmp_path, reference, cache):
  shutil.copytree(cache, tmp_path / "jax_cache")
  result = soak.soak(3, STEPS + 4, seed=1, root=tmp_path, reference=None)
  assert result["kills"] == 3 and result["bit_identical_losses"]


_FULL = """
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails (EFBIG) as on a full disk
resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
sys.path.insert(0, sys.argv[2])
from tests.helpers.train import SyntheticBatches, tiny_config
from mvlad_jax.errors import MvladError
from mvlad_jax.train.loop import train
config = tiny_config(*sys.argv[4:])
try:
  train(config, sys.argv[3], SyntheticBatches(config), progress=False)
except (MvladError, OSError) as e:
  print(f"error: {e}", file=sys.stderr)
  sys.exit(2)
"""


@pytest.mark.slow
def test_checkpoint_save_on_a_full_disk_keeps_the_earlier_ones(tmp_path, reference, cache):
  workdir = tmp_path / "run"
  shutil.copytree(reference[0], workdir)
  before = {p: p.read_bytes() for p in (workdir / "checkpoints" / str(STEPS)).rglob("*") if p.is_file()}
  longer = [o if not o.startswith("train.steps=") else f"train.steps={STEPS + 2}" for o in OVERRIDES]
  done = subprocess.run([sys.executable, "-c", _FULL, str(200 * 1024), str(REPO), str(workdir),
                         *longer], cwd=REPO, env=soak.child_env(cache), capture_output=True, text=True, timeout=600)
  assert done.returncode == 2, done.stderr[-3000:]
  # The one error line (orbax's closed background loop may add a thread traceback at exit after it).
  message = next((line for line in done.stderr.splitlines() if line.startswith("error: ")), done.stderr[-3000:])
  assert "File too large" in message and "checkpoints" in message, message
  assert {p: p.read_bytes() for p in (workdir / "checkpoints" / str(STEPS)).rglob("*") if p.is_file()} == before
