"""Test set-up: JAX on CPU with 8 virtual devices (so 2x4 meshes are exercised), offline, and shared-data fixtures."""

import os

_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
  os.environ["XLA_FLAGS"] = (_flags + " --xla_force_host_platform_device_count=8").strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

from mvlad_jax import compile_cache  # noqa: E402  (before jax: the settings reach the spawned `mvlad` processes too)

compile_cache.enable()  # JAX's persistent compilation cache; MVLAD_COMPILE_CACHE=off turns it off

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from tests.helpers.tokenizer import tokenizer_corpus  # noqa: E402

try:  # grain's multiprocess workers read absl flags
  from absl import flags as _absl_flags

  _absl_flags.FLAGS.mark_as_parsed()
except Exception:  # absl missing: grain is not importable either, and its tests fail loudly on their own
  pass

REPO = Path(__file__).resolve().parents[1]


def _shared_root() -> Path:
  env = os.environ.get("MVLAD_SHARED")
  return Path(env) if env else REPO.parent / "shared"


@pytest.fixture(scope="session")
def shared_dir() -> Path:
  """../shared (or $MVLAD_SHARED); tests that need it skip cleanly when it is absent."""
  root = _shared_root()
  if not (root / "data").is_dir():
    pytest.skip(f"shared reference data not found at {root}/data (set MVLAD_SHARED)")
  return root


@pytest.fixture(scope="session")
def shared_data(shared_dir) -> Path:
  return shared_dir / "data"


@pytest.fixture(scope="session")
def tiny_tokenizer_dir(tmp_path_factory) -> Path:
  """A byte-level BPE (512 tokens, LLaDA's special tokens at ids 0..6 as configs/tiny.py expects) in a tmp folder."""
  from mvlad_jax.data.tokenizer import train_tokenizer

  return train_tokenizer(tokenizer_corpus(), 512, tmp_path_factory.mktemp("tokenizer") / "tiny_tokenizer")
