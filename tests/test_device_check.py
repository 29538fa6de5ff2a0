"""benchmarks/device_check.py --smoke: every accelerator check runs end to end with tiny shapes on the CPU and writes
its JSON and Markdown, so the script is known to work before a GPU ever sees it."""

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_device_check_smoke_runs_every_check(tmp_path):
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # the script asks for one CPU device per core
  env["PYTHONPATH"] = str(REPO)
  done = subprocess.run([sys.executable, str(REPO / "benchmarks" / "device_check.py"), "--out", str(tmp_path),
                         "--smoke"], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
  assert done.returncode == 0, done.stderr[-3000:]
  report = json.loads((tmp_path / "device_check.json").read_text())
  assert report["smoke"] and report["platform"] == "cpu"
  for check in ("parity", "attention", "train", "decode", "kmeans"):
    assert report[check], check
  # CPU against CPU: the same program on the same device, so parity is exact and every row passes.
  assert {row["compute_dtype"] for row in report["parity"]} == {"float32", "bfloat16"}
  assert all(row["ok"] and row["logits_max_rel_diff"] == 0.0 for row in report["parity"])
  measured = [row for row in report["attention"] if "skipped" not in row]
  assert {row["kind"] for row in measured} == {"xla", "dot_product_attention(xla)"}
  assert all(row["ok"] for row in measured)
  assert any(row.get("skipped") == "skipped: needs a GPU" for row in report["attention"])
  assert report["train"]["step_s"] > 0 and report["train"]["tokens_per_s"] > 0 and report["train"]["loss"] > 0
  assert {(r["prefix_cache"], r["output"]) for r in report["decode"]} == {
      (False, "plan"), (False, "full"), (True, "plan"), (True, "full")}
  assert [row["where"] for row in report["kmeans"]] == ["device", "cpu"]
  markdown = (tmp_path / "device_check.md").read_text()
  assert markdown.startswith("# device_check (smoke, CPU)") and "## decode" in markdown
