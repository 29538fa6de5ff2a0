"""Launch scripts: they check their inputs, and the commands they would run are the right ones (fake gcloud/kubectl)."""

import os
import subprocess
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]


def _run(script, env, *args):
  return subprocess.run(["bash", str(REPO / "launch" / script), *args], capture_output=True, text=True,
                        env={"PATH": env.pop("PATH", os.environ["PATH"]), **env}, cwd=REPO)


@pytest.fixture
def fake_bin(tmp_path):
  log = tmp_path / "calls.log"
  for name in ("gcloud", "kubectl"):
    tool = tmp_path / name
    tool.write_text(f'#!/usr/bin/env bash\necho "{name} $*" >> {log}\ncat >> {log} 2>/dev/null || true\n')
    tool.chmod(0o755)
  return tmp_path, log


def test_all_scripts_parse():
  for script in ["tpu_vm.sh", "slurm_gpu.sbatch", "k8s.sh"]:
    subprocess.run(["bash", "-n", str(REPO / "launch" / script)], check=True)


def test_tpu_missing_variables_fail_clearly():
  out = _run("tpu_vm.sh", {}, "run")
  assert out.returncode == 2 and "set PROJECT" in out.stderr


def test_tpu_run_uses_all_workers_and_a_mounted_path(fake_bin):
  bin_dir, log = fake_bin
  env = dict(PATH=f"{bin_dir}:{os.environ['PATH']}", PROJECT="p", ZONE="z", TPU_NAME="t",
             CONFIG="configs/llada8b.py:stage1", WORKDIR="/gcs/b/w")
  out = _run("tpu_vm.sh", dict(env), "run")
  assert out.returncode == 0, out.stderr
  call = log.read_text()
  assert "tpu-vm" in call and "--worker=all" in call and "mvlad train --config configs/llada8b.py:stage1" in call
  bad = _run("tpu_vm.sh", dict(env, WORKDIR="gs://b/w"), "run")  # mvlad_jax would write to a local "gs:" folder
  assert bad.returncode == 2 and "not a URL" in bad.stderr
  bad = _run("tpu_vm.sh", dict(env, WORKDIR="relative/dir"), "run")
  assert bad.returncode == 2 and "absolute path" in bad.stderr
  bad = _run("tpu_vm.sh", dict(env, CONFIG="configs/nope.py"), "run")
  assert bad.returncode == 2 and "configs/nope.py not found" in bad.stderr


def test_tpu_mount_and_evaluate_run_on_every_worker(fake_bin):
  bin_dir, log = fake_bin
  env = dict(PATH=f"{bin_dir}:{os.environ['PATH']}", PROJECT="p", ZONE="z", TPU_NAME="t")
  out = _run("tpu_vm.sh", dict(env, BUCKET="b"), "mount")
  assert out.returncode == 0, out.stderr
  assert "--worker=all" in log.read_text() and "gcsfuse --implicit-dirs b /gcs/b" in log.read_text()
  evaluate = dict(env, CONFIG="configs/llada8b.py:stage2", CHECKPOINT="/gcs/b/run", OUT="/gcs/b/run/eval/m.json")
  out = _run("tpu_vm.sh", dict(evaluate), "evaluate")
  assert out.returncode == 0, out.stderr
  assert "mvlad evaluate --config configs/llada8b.py:stage2 --checkpoint /gcs/b/run --out /gcs/b/run/eval/m.json" in \
      log.read_text()
  bad = _run("tpu_vm.sh", dict(evaluate, OUT="gs://b/m.json"), "evaluate")
  assert bad.returncode == 2 and "OUT must be a path mounted on every host" in bad.stderr
  assert _run("tpu_vm.sh", dict(env), "evaluate").returncode == 2


def test_slurm_checks_inputs():
  out = _run("slurm_gpu.sbatch", {"CONFIG": "configs/tiny.py"})
  assert out.returncode == 2 and "set WORKDIR" in out.stderr


def test_k8s_renders_a_valid_jobset(fake_bin):
  bin_dir, log = fake_bin
  env = dict(PATH=f"{bin_dir}:{os.environ['PATH']}", JOB_NAME="mvlad-s1", IMAGE="img:1", NUM_HOSTS="4",
             NODE_SELECTOR_KEY="cloud.google.com/gke-tpu-accelerator", NODE_SELECTOR_VALUE="tpu-v5p-slice",
             ACCELERATOR_RESOURCE="google.com/tpu", ACCELERATORS_PER_HOST="4", CONFIG="configs/llada8b.py:stage1",
             WORKDIR="/gcs/b/w", BUCKET="b", SERVICE_ACCOUNT="ksa")
  out = _run("k8s.sh", dict(env, DRY_RUN="1"))
  assert out.returncode == 0, out.stderr
  doc = yaml.safe_load(out.stdout)
  job = doc["spec"]["replicatedJobs"][0]["template"]["spec"]
  assert job["parallelism"] == 4
  container = job["template"]["spec"]["containers"][0]
  assert container["resources"]["limits"] == {"google.com/tpu": 4}
  assert "$JOB_COMPLETION_INDEX" in container["args"][0]
  assert {e["name"]: e["value"] for e in container["env"]}["MVLAD_NUM_PROCESSES"] == "4"
  assert container["volumeMounts"] == [{"name": "bucket", "mountPath": "/gcs/b"}]
  volume = job["template"]["spec"]["volumes"][0]["csi"]
  assert volume["driver"] == "gcsfuse.csi.storage.gke.io" and volume["volumeAttributes"]["bucketName"] == "b"
  assert _run("k8s.sh", dict(env, WORKDIR="gs://b/w", DRY_RUN="1")).returncode == 2
  assert _run("k8s.sh", dict(env)).returncode == 0 and "kubectl apply -f -" in log.read_text()
  bad = _run("k8s.sh", dict(env, NUM_HOSTS="zero"))
  assert bad.returncode == 2 and "NUM_HOSTS" in bad.stderr
