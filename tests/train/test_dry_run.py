"""`mvlad train --dry-run` (issue 13, "What to build") and the step cost it shares with `mvlad plan-memory`: FLOPs
from XLA's cost analysis corrected for loops, checked against a compile with every layer written out."""

import json

import jax
import pytest

from mvlad_jax.cli import main as mvlad
from mvlad_jax.train import flops, memory_plan

from tests.helpers.train import TINY_OVERRIDES, tiny_config

KEYS = ("sample_mix", "steps_per_epoch", "total_steps", "tokens_per_step", "trainable", "frozen", "action_decode_steps",
        "per_device_bytes", "step_flops", "estimated_step_seconds")


@pytest.mark.slow  # four compiles of a 3-layer tiny step
def test_step_cost_counts_every_layer():
  """XLA's cost analysis counts a scanned layer once; step_cost's extrapolation from 1- and 2-layer compiles equals
  the cost of the 3-layer step compiled with its layers written out."""
  config = tiny_config("model.num_layers=3", "vision.enabled=false", "data.use_images=false", "train.stage=2")
  devices = jax.devices()[:2]
  compile_step = lambda c: memory_plan.compile_step(c, devices)[0]  # noqa: E731
  estimated = flops.step_cost(config, compile_step)
  scan = jax.lax.scan
  jax.lax.scan = lambda *a, **k: scan(*a, **{**k, "unroll": True})
  try:
    direct = flops.compiled_cost(compile_step(flops._unrolled_variant(config, 3, 1)))
  finally:
    jax.lax.scan = scan
  assert estimated["flops"] == pytest.approx(direct["flops"], rel=0.01)
  assert flops.compiled_cost(compile_step(config))["flops"] < 0.8 * direct["flops"]  # the loop undercount


def test_time_estimate_states_its_peak():
  estimate = flops.step_time_estimate(4.59e14, 1e9, "tpu-v5p", fraction=0.5)
  assert estimate["peak"] == "TPU v5p" and estimate["peak_fraction"] == 0.5
  assert estimate["estimated_step_seconds"] == pytest.approx(2.0)  # compute-bound: 4.59e14 / (0.5 * 459e12)


@pytest.fixture
def quick_cost(monkeypatch):
  """The dry-run tests check what the dry run reports, not step_cost (tested above): skip its three compiles."""
  monkeypatch.setattr(flops, "step_cost", lambda config, compile_step: {"flops": 1e12, "bytes_accessed": 1e9})


def test_dry_run_without_data_gives_null_counts_and_every_key(capsys, quick_cost):
  overrides = [f"--config.{o}" for o in TINY_OVERRIDES + ("vision.enabled=false", "data.use_images=false",
                                                          "data.synth_if_missing=false", "train.stage=2",
                                                          "train.epochs=8", "train.trainable=action_rows")]
  assert mvlad(["train", "--config", "configs/tiny.py", "--dry-run", "--json", "--devices", "2", *overrides]) == 0
  result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
  assert set(KEYS) <= set(result)
  assert result["sample_mix"] is None and "prepared" in result["counts_unavailable"]
  assert result["steps_per_epoch"] is None and result["total_steps"] is None
  assert result["tokens_per_step"] == {"vision": 0, "instruction": 8 * 24, "action": 8 * 6, "reasoning": 8 * 8,
                                       "total": 8 * 38}
  assert result["action_decode_steps"] == 6
  assert set(result["trainable"]) == {"action_rows", "lora"} and set(result["frozen"]) == {"backbone"}
  assert result["trainable"]["lora"]["moment_dtype"] == "float32"
  assert result["frozen"]["backbone"]["moment_dtype"] is None
  assert result["per_device_bytes"] > 0 and result["step_flops"] == 2e12  # 2 devices x the per-device figure
  assert result["estimated_step_seconds"] == pytest.approx(1e12 / (0.4 * 989e12))
