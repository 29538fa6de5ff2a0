"""The text tokenizer: LLaDA's (a local Hugging Face folder) or a small byte-level BPE trained in-process.

The in-process tokenizer puts LLaDA's special tokens at fixed low ids (SPECIAL_TOKENS) so that configs/tiny.py can name
them; LLaDA's own tokenizer has them at 126080.. (../shared/reference/llada.md). Both load through
``transformers.AutoTokenizer`` from a local folder, never with trust_remote_code.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Iterable, Optional

from mvlad_jax.config import LLaDAConfig
from mvlad_jax.errors import DataError
from mvlad_jax.fileio import atomic_directory

BOS = "<|startoftext|>"
EOS = "<|endoftext|>"  # also the padding token (LLaDA SFT pads answers with EOS)
MASK = "<|mdm_mask|>"
START_HEADER = "<|start_header_id|>"
END_HEADER = "<|end_header_id|>"
EOT = "<|eot_id|>"

# Fixed ids of the in-process tokenizer; <|pad|> exists only to keep the ids aligned and is never used.
SPECIAL_TOKENS = (BOS, EOS, "<|pad|>", MASK, START_HEADER, END_HEADER, EOT)

# LLaDA-8B-Instruct's chat template (tokenizer_config.json), so that apply_chat_template agrees with ours.
CHAT_TEMPLATE = (
    "{% set loop_messages = messages %}{% for message in loop_messages %}"
    "{% set content = '<|start_header_id|>' + message['role'] + '<|end_header_id|>\n\n'+ message['content'] | trim"
    " + '<|eot_id|>' %}{% if loop.index0 == 0 %}{% set content = bos_token + content %}{% endif %}{{ content }}"
    "{% endfor %}{{ '<|start_header_id|>assistant<|end_header_id|>\n\n' }}")


@dataclasses.dataclass(frozen=True)
class SpecialIds:
  """Ids of the special tokens the sequence arrays hold or the model config names."""

  bos: int
  eos: int
  mask: int


def train_tokenizer(texts: Iterable[str], vocab_size: int, out_dir: str | Path, split_digits: bool = False) -> Path:
  """Trains a byte-level BPE on ``texts`` and saves it as a Hugging Face tokenizer folder at ``out_dir``.

  The special tokens take ids 0..6 in SPECIAL_TOKENS order; every byte is in the alphabet, so any text encodes.
  ``split_digits`` (data.ego_state="digits"): every digit, and every punctuation character (the sign, the decimal
  point), is a pre-token of its own, so BPE never merges them: a number is written one token per character, and
  each of those tokens is a byte of the alphabet, whose id does not depend on the training texts (the usual digit
  splitting of LLM tokenizers).
  """
  from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
  from transformers import PreTrainedTokenizerFast

  min_size = len(SPECIAL_TOKENS) + 256
  if vocab_size < min_size:
    raise DataError(f"tokenizer vocab_size {vocab_size} is below the byte alphabet plus specials ({min_size})")
  bpe = Tokenizer(models.BPE(unk_token=None))
  byte_level = pre_tokenizers.ByteLevel(add_prefix_space=False)
  bpe.pre_tokenizer = (pre_tokenizers.Sequence([pre_tokenizers.Punctuation("isolated"),
                                                pre_tokenizers.Digits(individual_digits=True), byte_level])
                       if split_digits else byte_level)
  bpe.decoder = decoders.ByteLevel()
  trainer = trainers.BpeTrainer(
      vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS), show_progress=False,
      initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
  bpe.train_from_iterator(list(texts), trainer=trainer)
  for expected_id, token in enumerate(SPECIAL_TOKENS):
    if bpe.token_to_id(token) != expected_id:  # tokenizers assigns specials first; guard against a change
      raise DataError(f"trained tokenizer put {token} at id {bpe.token_to_id(token)}, expected {expected_id}")
  wrapped = PreTrainedTokenizerFast(
      tokenizer_object=bpe, bos_token=BOS, eos_token=EOS, pad_token=EOS, mask_token=MASK,
      additional_special_tokens=[START_HEADER, END_HEADER, EOT], clean_up_tokenization_spaces=False)
  wrapped.chat_template = CHAT_TEMPLATE
  out_dir = Path(out_dir)
  with atomic_directory(out_dir) as tmp:
    wrapped.save_pretrained(str(tmp))
  return out_dir


def load_tokenizer(tokenizer_dir: str | Path, model: Optional[LLaDAConfig] = None):
  """Loads a local tokenizer folder; with ``model`` checks that its special ids and size fit the model config."""
  from transformers import AutoTokenizer

  tokenizer_dir = Path(tokenizer_dir)
  if not tokenizer_dir.is_dir():
    raise DataError(f"tokenizer folder not found: {tokenizer_dir}")
  try:
    tokenizer = AutoTokenizer.from_pretrained(str(tokenizer_dir), local_files_only=True, trust_remote_code=False)
  except (OSError, ValueError) as e:
    first_line = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    raise DataError(f"{tokenizer_dir}: cannot load a tokenizer ({first_line})") from None
  ids = special_ids(tokenizer, tokenizer_dir)
  if model is not None:
    for name, got, want in (("bos", ids.bos, model.bos_token_id), ("eos", ids.eos, model.eos_token_id),
                            ("mask", ids.mask, model.mask_token_id)):
      if got != want:
        raise DataError(f"{tokenizer_dir}: {name} token id {got} != model.{name}_token_id {want}")
    if len(tokenizer) > model.vocab_size:
      raise DataError(f"{tokenizer_dir}: {len(tokenizer)} tokens exceed model.vocab_size {model.vocab_size}")
  return tokenizer


def special_ids(tokenizer, where: str | Path = "tokenizer") -> SpecialIds:
  """The ids of BOS, EOS and the mask token; a tokenizer that lacks one of them or of the chat template's header
  tokens (which the prompt text holds) is an error naming it."""
  ids = []
  for token in (BOS, EOS, MASK, START_HEADER, END_HEADER, EOT):
    token_id = tokenizer.convert_tokens_to_ids(token)
    if token_id is None or token_id == tokenizer.unk_token_id and tokenizer.unk_token != token:
      raise DataError(f"{where}: tokenizer has no {token} token")
    ids.append(int(token_id))
  return SpecialIds(*ids[:3])
