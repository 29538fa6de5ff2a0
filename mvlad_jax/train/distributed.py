"""Multi-host start-up: jax.distributed.initialize from explicit flags, or auto-detected on Cloud TPU and SLURM.

Order of precedence:
1. ``--coordinator-address HOST:PORT --num-processes N --process-id I`` (or the environment variables
   MVLAD_COORDINATOR_ADDRESS, MVLAD_NUM_PROCESSES, MVLAD_PROCESS_ID, as the Kubernetes manifest sets them);
2. a Cloud TPU VM slice with several workers, or a SLURM job step with several tasks: ``jax.distributed.initialize()``
   with no arguments, which reads the cluster's own environment (TPU metadata, SLURM_* variables);
3. otherwise one process: nothing to do.
Must run before anything touches a JAX backend (jax.devices(), array creation).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import signal
from typing import Mapping

from mvlad_jax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class DistributedSetup:
  mode: str  # "explicit" | "tpu" | "slurm" | "single"
  coordinator_address: str | None = None
  num_processes: int | None = None
  process_id: int | None = None


def add_distributed_arguments(parser: argparse.ArgumentParser) -> None:
  group = parser.add_argument_group("multi-host (auto-detected on Cloud TPU and SLURM)")
  group.add_argument("--coordinator-address", default=None, help="HOST:PORT of process 0's coordinator")
  group.add_argument("--num-processes", type=int, default=None, help="number of processes in the job")
  group.add_argument("--process-id", type=int, default=None, help="this process's index, 0 .. num-processes - 1")


def detect(coordinator_address: str | None = None, num_processes: int | None = None, process_id: int | None = None,
           env: Mapping[str, str] | None = None) -> DistributedSetup:
  """Decides how to start, from flags first, then the environment. Pure: starts nothing."""
  env = os.environ if env is None else env
  address = coordinator_address or env.get("MVLAD_COORDINATOR_ADDRESS")
  count = num_processes if num_processes is not None else _int_env(env, "MVLAD_NUM_PROCESSES")
  index = process_id if process_id is not None else _int_env(env, "MVLAD_PROCESS_ID")
  given = [v is not None for v in (address, count, index)]
  if any(given):
    if not all(given):
      raise ConfigError("multi-host: --coordinator-address, --num-processes and --process-id go together "
                        f"(got address={address!r}, num_processes={count!r}, process_id={index!r})")
    if ":" not in address:
      raise ConfigError(f"multi-host: --coordinator-address {address!r} is not HOST:PORT")
    if count < 1 or not 0 <= index < count:
      raise ConfigError(f"multi-host: process id {index} is not in 0 .. {count - 1}")
    return DistributedSetup("explicit", address, count, index)
  hosts = [h for h in env.get("TPU_WORKER_HOSTNAMES", "").split(",") if h.strip()]
  if len(hosts) > 1:
    return DistributedSetup("tpu")
  if "SLURM_JOB_ID" in env and (_int_env(env, "SLURM_NTASKS") or 1) > 1:
    return DistributedSetup("slurm")
  return DistributedSetup("single")


def initialize(setup: DistributedSetup) -> DistributedSetup:
  """Starts jax.distributed per ``setup`` (a no-op for a single process)."""
  import jax

  if setup.mode == "explicit":
    jax.distributed.initialize(setup.coordinator_address, num_processes=setup.num_processes,
                               process_id=setup.process_id)
  elif setup.mode in ("tpu", "slurm"):
    jax.distributed.initialize()
  return setup


def initialize_from_args(args: argparse.Namespace) -> DistributedSetup:
  return initialize(detect(args.coordinator_address, args.num_processes, args.process_id))


def _int_env(env: Mapping[str, str], name: str) -> int | None:
  raw = env.get(name)
  if not raw:
    return None
  try:
    return int(raw)
  except ValueError:
    raise ConfigError(f"environment variable {name}={raw!r} is not an integer") from None


class PreemptionWatch:
  """SIGTERM (Cloud TPU, GKE, SLURM before they take a machine) -> stop at a step boundary, the same on every process.

  Several processes: JAX's preemption sync point (jax.distributed starts a service whose own SIGTERM handler tells
  every process; ``reached_preemption_sync_point(step)`` is then True on all of them at the same step). One process,
  or a JAX without that service: a Python SIGTERM handler sets a flag, shared through an all-gather when there are
  several processes. ``reached(step)`` must be called by every process at every step.
  """

  def __init__(self):
    import jax

    self.processes = jax.process_count()
    self.signalled = False
    self._previous = None
    self._jax_sync = False
    if self.processes > 1:
      with contextlib.suppress(ImportError, AttributeError):  # a JAX without the service: the handler below
        from jax._src import distributed as jax_distributed
        self._jax_sync = jax_distributed.global_state.preemption_sync_manager is not None
    if not self._jax_sync:
      with contextlib.suppress(ValueError):  # not the main thread (an embedding application): SIGTERM keeps its meaning
        self._previous = signal.signal(signal.SIGTERM, self._on_sigterm)

  def _on_sigterm(self, signum, frame) -> None:
    self.signalled = True

  def reached(self, step: int) -> bool:
    if self._jax_sync:
      from jax.experimental import multihost_utils
      return bool(multihost_utils.reached_preemption_sync_point(step))
    if self.processes == 1:
      return self.signalled
    import numpy as np
    from jax.experimental import multihost_utils
    return bool(np.any(multihost_utils.process_allgather(np.asarray([self.signalled]))))

  def close(self) -> None:
    if self._previous is not None:
      signal.signal(signal.SIGTERM, self._previous)
      self._previous = None
