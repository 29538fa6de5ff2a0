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
