"""Multi-host start-up: detection rules, and two real processes on 127.0.0.1 agreeing with one process."""

import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from mvlad_jax.errors import ConfigError
from mvlad_jax.train import distributed


def test_detect_precedence():
  assert distributed.detect(env={}).mode == "single"
  assert distributed.detect(env={"TPU_WORKER_HOSTNAMES": "a,b"}).mode == "tpu"
  assert distributed.detect(env={"TPU_WORKER_HOSTNAMES": "a"}).mode == "single"
  assert distributed.detect(env={"SLURM_JOB_ID": "1", "SLURM_NTASKS": "4"}).mode == "slurm"
  assert distributed.detect(env={"SLURM_JOB_ID": "1", "SLURM_NTASKS": "1"}).mode == "single"
  setup = distributed.detect("10.0.0.1:1234", 2, 1, env={"SLURM_JOB_ID": "1", "SLURM_NTASKS": "4"})
  assert (setup.mode, setup.num_processes, setup.process_id) == ("explicit", 2, 1)
  env = {"MVLAD_COORDINATOR_ADDRESS": "h:1", "MVLAD_NUM_PROCESSES": "3", "MVLAD_PROCESS_ID": "2"}
  assert distributed.detect(env=env).process_id == 2


@pytest.mark.parametrize("kwargs, fragment", [
    (dict(coordinator_address="h:1"), "go together"),
    (dict(coordinator_address="nohost", num_processes=2, process_id=0), "HOST:PORT"),
    (dict(coordinator_address="h:1", num_processes=2, process_id=2), "not in 0 .. 1"),
])
def test_detect_errors(kwargs, fragment):
  with pytest.raises(ConfigError, match=fragment):
    distributed.detect(env={}, **kwargs)


_WORKER = textwrap.dedent("""
    import json, os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    os.environ["JAX_PLATFORMS"] = "cpu"
    from mvlad_jax.train import distributed
    distributed.initialize(distributed.detect(sys.argv[1], 2, int(sys.argv[2]), env={}))
    import jax, jax.numpy as jnp, numpy as np
    from jax.experimental import multihost_utils
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P, AxisType
    mesh = Mesh(np.asarray(jax.devices()).reshape(8), ("data",), axis_types=(AxisType.Auto,))
    local = np.arange(8 * 3, dtype=np.float32).reshape(8, 3)[jax.process_index() * 4:(jax.process_index() + 1) * 4]
    x = multihost_utils.host_local_array_to_global_array(local, mesh, P("data"))
    total = jax.jit(lambda a: jnp.sum(a ** 2, axis=0), out_shardings=NamedSharding(mesh, P()))(x)
    gathered = multihost_utils.process_allgather(x, tiled=True)
    print(json.dumps({"pid": jax.process_index(), "count": jax.process_count(), "devices": jax.device_count(),
                      "total": np.asarray(total).tolist(), "gathered": np.asarray(gathered).tolist()}))
""")


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


@pytest.mark.multiprocess
def test_two_processes_on_loopback_equal_one(tmp_path):
  script = tmp_path / "worker.py"
  script.write_text(_WORKER)
  address = f"127.0.0.1:{_free_port()}"
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  procs = [subprocess.Popen([sys.executable, str(script), address, str(i)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env) for i in range(2)]
  outs = []
  for p in procs:
    out, err = p.communicate(timeout=180)
    assert p.returncode == 0, err[-2000:]
    outs.append(json.loads(out.strip().splitlines()[-1]))
  full = np.arange(8 * 3, dtype=np.float32).reshape(8, 3)
  for i, o in enumerate(sorted(outs, key=lambda o: o["pid"])):
    assert (o["pid"], o["count"], o["devices"]) == (i, 2, 8)
    np.testing.assert_allclose(o["total"], (full ** 2).sum(0))
    np.testing.assert_array_equal(o["gathered"], full)
