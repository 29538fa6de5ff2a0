"""The column store's round trip and errors; Nu-X / nuScenes-QA loaders on malformed files."""

import json
import pickle

import numpy as np
import pytest

from mvlad_jax.data import nux, qa
from mvlad_jax.data.store import Store, write_store
from mvlad_jax.errors import DataError


def test_store_round_trip_and_pickles_without_memory_maps(tmp_path):
  rng = np.random.default_rng(0)
  arrays = {"boxes": rng.normal(size=(5, 7, 3, 5)).astype(np.float32), "flag": np.array([1, 0, 1, 1, 0], bool),
            "stamp": np.arange(5, dtype=np.int64) * 10**15}
  texts = {"name": ["a", "", "ünïcode ✓", "x" * 1000, "e"]}
  store = Store(write_store(tmp_path / "s", arrays, texts, {"root": "/r"}))
  assert len(store) == 5 and store.info == {"root": "/r"}
  for i in range(5):
    row = store[i]
    np.testing.assert_array_equal(row["boxes"], arrays["boxes"][i])
    assert bool(row["flag"]) == arrays["flag"][i] and int(row["stamp"]) == arrays["stamp"][i]
    assert row["name"] == texts["name"][i]
  clone = pickle.loads(pickle.dumps(store))
  assert clone._arrays is None and clone[2]["name"] == "ünïcode ✓"
  with pytest.raises(IndexError):
    store[5]


def test_store_errors_name_the_file(tmp_path):
  with pytest.raises(DataError, match="prepared store not found.*meta.json"):
    Store(tmp_path / "none")
  with pytest.raises(DataError, match="differ in length"):
    write_store(tmp_path / "bad", {"a": np.zeros(3)}, {"t": ["x"]})
  path = write_store(tmp_path / "s", {"a": np.zeros((3, 2), np.float32)}, {})
  np.save(path / "a.npy", np.zeros((4, 2), np.float32))  # a column replaced behind the meta's back
  with pytest.raises(DataError, match=r"a\.npy: .* != meta"):
    Store(path)[0]
  (path / "meta.json").write_text("{")
  with pytest.raises(DataError, match="meta.json: malformed JSON"):
    Store(path)


def test_nux_loader_rejects_malformed_entries(tmp_path):
  path = tmp_path / "Nu_X_val.json"
  path.write_text(json.dumps({"t1": {"narration": "n", "reasoning": "r"}, "t2": {"narration": "n"}}))
  with pytest.raises(DataError, match="entry 't2' lacks"):
    nux.load_nux(path)
  path.write_text("[1, 2]")
  with pytest.raises(DataError, match="expected"):
    nux.load_nux(path)
  with pytest.raises(DataError, match="annotation file not found.*Nu_X_test.json"):
    nux.split_file(tmp_path, "Nu_X_{}.json", "test")
  assert nux.split_file(tmp_path, "Nu_X_{}.json", "mini_val") == path  # mini_val reads the val file


def test_qa_loader_and_answer_normalisation(tmp_path):
  path = tmp_path / "NuScenes_val_questions.json"
  path.write_text(json.dumps({"questions": [{"question": "q", "answer": "Yes", "sample_token": "t", "num_hop": 1,
                                             "template_type": "exist"}, {"question": "q2", "sample_token": "t"}]}))
  with pytest.raises(DataError, match=r"questions\[1\] is malformed.*answer"):
    qa.load_questions(path)
  path.write_text(json.dumps({"info": {}}))
  with pytest.raises(DataError, match="expected"):
    qa.load_questions(path)
  assert [qa.normalize_answer(a) for a in (" Yes.", "2", "Moving  car ")] == ["yes", "2", "moving car"]
  (tmp_path / "answer_dict.json").write_text(json.dumps({"Yes": 0, "no": 1}))
  assert qa.load_answer_vocabulary(tmp_path) == ["yes", "no"]
  (tmp_path / "answer_dict.json").write_text(json.dumps([{"yes": 0, "2": 1}, {"0": "yes", "1": "2"}]))
  assert qa.load_answer_vocabulary(tmp_path) == ["yes", "2"]
  (tmp_path / "answer_dict.json").write_text(json.dumps([[1]]))
  with pytest.raises(DataError, match="answer_dict.json: expected"):
    qa.load_answer_vocabulary(tmp_path)
