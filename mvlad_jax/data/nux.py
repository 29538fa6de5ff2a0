"""Nu-X narration + reasoning (Hint-AD): ``Nu_X_{train,val}.json`` = {sample_token: {"narration", "reasoning"}}.

The training target in the reasoning slot is ``"Narration: <narration> Reasoning: <reasoning>"`` (each part ends with
sentence punctuation); mvlad_jax.evaluate.captions.split_explanation inverts it for the caption metrics, which score
narration and reasoning separately.
"""

from __future__ import annotations

from pathlib import Path

from mvlad_jax.errors import DataError
from mvlad_jax.fileio import read_json

# Prepared split -> the annotation file's split name (Nu-X and nuScenes-QA only ship train and val).
SPLIT_ALIASES = {"mini_train": "train", "mini_val": "val", "train_detect": "train", "train_track": "train"}


def split_file(directory: str | Path, pattern: str, split: str) -> Path:
  """``directory / pattern.format(split)``, falling back to the train/val file a sub-split belongs to."""
  directory = Path(directory)
  exact = directory / pattern.format(split)
  if exact.is_file():
    return exact
  alias = directory / pattern.format(SPLIT_ALIASES.get(split, split))
  if alias.is_file():
    return alias
  raise DataError(f"annotation file not found: {exact}")


def _sentence(text: str) -> str:
  text = " ".join(text.split())
  return text if text.endswith((".", "!", "?")) else text + "."


def target_text(narration: str, reasoning: str) -> str:
  """The reasoning-slot target of a Nu-X sample."""
  return f"Narration: {_sentence(narration)} Reasoning: {_sentence(reasoning)}"


def load_nux(path: str | Path) -> dict[str, tuple[str, str]]:
  """sample_token -> (narration, reasoning); a malformed file or entry is a DataError naming it."""
  path = Path(path)
  data = read_json(path, "Nu-X file")
  if not isinstance(data, dict):
    raise DataError(f"{path}: expected {{sample_token: {{narration, reasoning}}}}, got {type(data).__name__}")
  entries = {}
  for token, entry in data.items():
    if not isinstance(entry, dict) or not isinstance(entry.get("narration"), str) or not isinstance(
        entry.get("reasoning"), str):
      raise DataError(f"{path}: entry {token!r} lacks string 'narration' and 'reasoning'")
    entries[token] = (entry["narration"], entry["reasoning"])
  return entries
