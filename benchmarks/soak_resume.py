"""Kill soak: SIGKILL a training run at random moments (some while an async checkpoint is being written), restart it
each time, and check that nothing was lost.

  python benchmarks/soak_resume.py --kills 10 [--steps 40] [--seed 0] [--workdir DIR]

Each round starts tests/train/run_synthetic.py (the tiny config on a synthetic batch stream, every step logged) on
the same workdir and SIGKILLs it either when a logged step it picked at random is reached plus a random delay of up to
0.3 s, or (every other kill) as soon as an orbax temporary folder shows that a checkpoint write is in flight. After
every kill each checkpoint left must pass the size record check (mvlad_jax.train.checkpoint); at the end the run is
let finish and: its metrics.jsonl losses must equal an uninterrupted run's bit for bit, every checkpoint must restore,
and the workdir must hold no temporary folder or file. Prints one JSON line with the counts; exit 1 on any failure.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RUNNER = REPO / "tests" / "train" / "run_synthetic.py"
TMP_MARK = ".orbax-checkpoint-tmp"


def overrides(steps: int) -> list[str]:
  return ["vision.enabled=false", "data.use_images=false", f"train.steps={steps}", "train.checkpoint_every=2",
          "train.warmup_steps=2", "train.keep_checkpoints=2"]


def child_env(cache: Path) -> dict[str, str]:
  """The repository first on the path, and one persistent compilation cache shared by every restart."""
  return dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
              JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
              JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0", XLA_FLAGS="--xla_force_host_platform_device_count=8",
              JAX_PLATFORMS="cpu")


def start(workdir: Path, steps: int, env: dict) -> subprocess.Popen:
  return subprocess.Popen([sys.executable, str(RUNNER), str(workdir), *overrides(steps)], cwd=REPO, env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def losses(workdir: Path) -> dict[int, float]:
  records = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
  steps = [r["step"] for r in records]
  assert steps == sorted(set(steps)), f"a step logged twice after a restart: {steps}"
  return {r["step"]: r["loss"] for r in records}


def logged_step(workdir: Path) -> int:
  path = workdir / "metrics.jsonl"
  if not path.exists():
    return 0
  lines = [line for line in path.read_text().splitlines() if line.endswith("}")]
  return json.loads(lines[-1])["step"] if lines else 0


def writing(workdir: Path) -> bool:
  folder = workdir / "checkpoints"
  return folder.is_dir() and any(TMP_MARK in p.name for p in folder.iterdir())


def stray_temporaries(workdir: Path) -> list[str]:
  return [str(p.relative_to(workdir)) for p in workdir.rglob("*") if TMP_MARK in p.name or p.name.endswith(".tmp")]


def check_sizes(workdir: Path) -> list[str]:
  """Problems the size records find in the checkpoints on disk (no JAX needed)."""
  from mvlad_jax.train.checkpoint import FILES_RECORD

  problems = []
  folder = workdir / "checkpoints"
  for step in sorted(p for p in folder.iterdir() if p.name.isdigit()) if folder.is_dir() else []:
    record = step / FILES_RECORD
    if not record.is_file():
      continue
    for name, size in json.loads(record.read_text())["files"].items():
      path = step / name
      if not path.is_file() or path.stat().st_size != size:
        problems.append(f"{step.name}/{name}")
  return problems


def restore_all(workdir: Path, steps: int) -> list[int]:
  """Restores every checkpoint left (in a child: the JAX set-up of the runner); returns the steps restored."""
  code = f"""
import sys; sys.path.insert(0, {str(REPO)!r})
from tests.helpers.train import tiny_config
from mvlad_jax.models.mvlad import MVLAD
from mvlad_jax.sharding import make_mesh
from mvlad_jax.train.checkpoint import RunCheckpoints
from mvlad_jax.train.optimizer import make_optimizer, trainable_filter
from mvlad_jax.train.state import abstract_train_state
config = tiny_config(*{overrides(steps)!r})
mesh = make_mesh(config.mesh)
_, abstract, _ = abstract_train_state(lambda r: MVLAD(config, rngs=r), trainable_filter(config),
                                      make_optimizer(config.train, {steps}), mesh, config.mesh.logical_axis_rules)
ck = RunCheckpoints({str(workdir)!r}, keep=2, async_save=False)
for step in ck.manager.all_steps():
  assert ck.check(step) is None, (step, ck.check(step))
  ck.restore(step, abstract)
  print(step)
ck.close()
"""
  env = child_env(workdir.parent / "jax_cache")
  done = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
  if done.returncode != 0:
    raise RuntimeError(f"restoring the checkpoints failed:\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}")
  return [int(line) for line in done.stdout.split() if line.isdigit()]


def soak(kills: int, steps: int, seed: int, root: Path, reference: dict[int, float] | None = None) -> dict:
  """Runs the soak in ``root``; returns the figures (raises AssertionError on a failure)."""
  rng = random.Random(seed)
  env = child_env(root / "jax_cache")
  if reference is None:
    ref = start(root / "reference", steps, env)
    out, _ = ref.communicate(timeout=1200)
    assert ref.returncode == 0, out[-3000:]
    reference = losses(root / "reference")
  workdir = root / "killed"
  done_kills, during_write, restarts = 0, 0, 0
  started = time.perf_counter()
  while done_kills < kills:
    child = start(workdir, steps, env)
    restarts += 1
    base = logged_step(workdir)
    in_write = done_kills % 2 == 1
    target = base + rng.randint(1, 3)
    delay = rng.uniform(0.0, 0.3)
    deadline = time.time() + 900
    hit = False
    while child.poll() is None and time.time() < deadline:
      # A write in flight counts only once this child has made a step: before that, a temporary folder is the
      # killed predecessor's (the restart removes it when it opens the checkpoints).
      progressed = logged_step(workdir) > base
      if in_write and progressed and writing(workdir):
        hit = True
        break
      if not in_write and logged_step(workdir) >= target:
        time.sleep(delay)
        break
      time.sleep(0.005)
    if child.poll() is not None:  # the run got to its end first: no kill this round
      out = child.stdout.read()
      assert child.returncode == 0, out[-3000:]
      if logged_step(workdir) >= steps:
        raise AssertionError(f"the run finished after {done_kills} kills; use more --steps")
      continue
    hit = hit or (logged_step(workdir) > base and writing(workdir))
    child.send_signal(signal.SIGKILL)
    child.wait()
    done_kills += 1
    during_write += int(hit)
    problems = check_sizes(workdir)
    assert not problems, f"after kill {done_kills}: damaged checkpoint files {problems}"
  final = start(workdir, steps, env)
  out, _ = final.communicate(timeout=1200)
  restarts += 1
  assert final.returncode == 0 and "resuming" in out and f"finished at step {steps}" in out, out[-3000:]
  got = losses(workdir)
  assert sorted(got) == list(range(1, steps + 1)), sorted(got)
  mismatched = [s for s in reference if got.get(s) != reference[s]]
  assert not mismatched, f"losses differ from the uninterrupted run at steps {mismatched[:5]}"
  stray = stray_temporaries(workdir)
  assert not stray, f"stray temporary files: {stray}"
  restored = restore_all(workdir, steps)
  return {"kills": done_kills, "kills_during_checkpoint_write": during_write, "restarts": restarts,
          "steps": steps, "bit_identical_losses": True, "checkpoints_restored": restored,
          "stray_temporaries": 0, "seconds": round(time.perf_counter() - started, 1)}


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--kills", type=int, default=10)
  parser.add_argument("--steps", type=int, default=0, help="run length (default 4 per kill + 8)")
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--workdir", default="", help="scratch folder (default: a temporary one)")
  args = parser.parse_args()
  steps = args.steps or 4 * args.kills + 8
  root = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="soak_resume."))
  root.mkdir(parents=True, exist_ok=True)
  try:
    result = soak(args.kills, steps, args.seed, root)
  except AssertionError as e:
    print(json.dumps({"ok": False, "error": str(e)[:2000]}))
    return 1
  print(json.dumps({"ok": True, **result}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
