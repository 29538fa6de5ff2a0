import pickle

import numpy as np
import pytest

from mvlad_jax import fileio
from mvlad_jax.errors import DataError


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
  path = tmp_path / "out.json"
  fileio.atomic_write_json(path, {"a": 1})
  with pytest.raises(RuntimeError):
    with fileio.atomic_file(path, "w") as f:
      f.write("partial")
      raise RuntimeError("crash")
  assert path.read_text().strip() == '{\n  "a": 1\n}'
  assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_atomic_directory_replaces_only_on_success(tmp_path):
  target = tmp_path / "d"
  with fileio.atomic_directory(target) as tmp:
    (tmp / "x").write_text("1")
  with pytest.raises(ValueError):
    with fileio.atomic_directory(target) as tmp:
      (tmp / "x").write_text("2")
      raise ValueError
  assert (target / "x").read_text() == "1"
  assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


class _Evil:
  def __reduce__(self):
    return (print, ("pwned",))


def test_restricted_unpickler(tmp_path):
  good = tmp_path / "good.pkl"
  good.write_bytes(pickle.dumps({"a": np.arange(3.0), "b": [1, "x"]}))
  data = fileio.load_untrusted_pickle(good)
  np.testing.assert_array_equal(data["a"], np.arange(3.0))
  bad = tmp_path / "bad.pkl"
  bad.write_bytes(pickle.dumps(_Evil()))
  with pytest.raises(DataError, match="refusing"):
    fileio.load_untrusted_pickle(bad)


def test_restricted_unpickler_refuses_a_pickle_that_would_run_a_command(tmp_path):
  """A pickle whose reduce calls os.system (and one through builtins.eval / subprocess) is refused before anything
  runs: the marker file the command would create never appears, while plain pickle.load does create it."""
  marker = tmp_path / "ran"

  class Command:
    def __init__(self, call):
      self.call = call

    def __reduce__(self):
      return self.call

  import os
  import subprocess
  payloads = {"os.system": Command((os.system, (f"touch {marker}",))),
              "builtins.eval": Command((eval, (f"open({str(marker)!r}, 'w')",))),
              "subprocess.call": Command((subprocess.call, (["touch", str(marker)],)))}
  for name, payload in payloads.items():
    path = tmp_path / f"{name}.pkl"
    path.write_bytes(pickle.dumps(payload))
    with pytest.raises(DataError, match="refusing to load"):
      fileio.load_untrusted_pickle(path)
    assert not marker.exists(), name
  pickle.loads((tmp_path / "os.system.pkl").read_bytes())  # the payload is real: an ordinary unpickler runs it
  assert marker.exists()
