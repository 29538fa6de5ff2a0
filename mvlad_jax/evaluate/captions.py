"""Caption metrics for Nu-X explanations: BLEU-1..4, METEOR, ROUGE-L and CIDEr from pycocoevalcap.

The COCO caption protocol (Hint-AD / Nu-X): both sides are tokenised by the Stanford PTBTokenizer (lower case,
punctuation removed), then Bleu(4) ("closest" reference length), Meteor 1.5, Rouge-L and CIDEr-D score the corpus.
Narration and reasoning are scored separately, each against its single Nu-X reference, and together: the
``explanation_*`` keys score the whole explanation (narration and reasoning joined by a space, without the
"Narration:" / "Reasoning:" headers, which would match for free) against the joined reference: the one CIDEr /
BLEU-4 / METEOR / ROUGE-L set the paper reports for Nu-X (docs/reproducing.md). Scores are pycocoevalcap's raw
values (fractions in [0, 1]; CIDEr on its own scale); papers usually print them x100.

pycocoevalcap's Bleu prints its statistics to stdout and Meteor starts a Java process (~7 s); ``CaptionScorer`` keeps
stdout clean and every scorer of a process shares one Meteor process (``shared_meteor``); pycocoevalcap stops it when
the interpreter exits.
"""

from __future__ import annotations

import contextlib
import io
import re
from typing import Any, Mapping, Sequence

from mvlad_jax.errors import DataError

CAPTION_METRICS = ("bleu_1", "bleu_2", "bleu_3", "bleu_4", "meteor", "rouge_l", "cider")
NUX_PARTS = ("narration", "reasoning")
_EXPLANATION = re.compile(r"^\s*narration\s*:\s*(?P<narration>.*?)\s*(?:reasoning\s*:\s*(?P<reasoning>.*))?$",
                          re.IGNORECASE | re.DOTALL)


def joined_explanation(narration: str, reasoning: str) -> str:
  """The whole explanation as one caption (what the combined Nu-X score compares): narration, space, reasoning."""
  return " ".join(part.strip() for part in (narration, reasoning) if part.strip())


def split_explanation(text: str) -> tuple[str, str]:
  """"Narration: A Reasoning: B" -> (A, B). Without the "Narration:" header the whole text is the narration and
  the reasoning is empty; without "Reasoning:" the reasoning is empty (a truncated output scores what it has)."""
  match = _EXPLANATION.match(text)
  if match is None:
    lower = text.lower()
    cut = lower.find("reasoning:")
    if cut < 0:
      return text.strip(), ""
    return text[:cut].strip(), text[cut + len("reasoning:"):].strip()
  return match.group("narration").strip(), (match.group("reasoning") or "").strip()


_METEOR = None  # one METEOR Java process per Python process, started on first use and stopped at exit


def shared_meteor():
  """pycocoevalcap's Meteor scorer of this process (its start-up loads the paraphrase tables, ~7 s or more)."""
  global _METEOR
  if _METEOR is None:
    from pycocoevalcap.meteor.meteor import Meteor
    _METEOR = Meteor()
  return _METEOR


class CaptionScorer:
  """Scores corpora of candidate captions against references with the process's METEOR (shared_meteor)."""

  def score(self, references: Mapping[str, str | Sequence[str]], candidates: Mapping[str, str]) -> dict[str, float]:
    """Corpus scores of ``candidates`` (id -> text) against ``references`` (id -> text or list of texts).

    Every reference id needs a candidate (an empty string is allowed and scores 0); extra candidates are an error.
    Returns {bleu_1..bleu_4, meteor, rouge_l, cider, num_captions}.
    """
    from pycocoevalcap.bleu.bleu import Bleu
    from pycocoevalcap.cider.cider import Cider
    from pycocoevalcap.rouge.rouge import Rouge
    from pycocoevalcap.tokenizer.ptbtokenizer import PTBTokenizer

    missing = [key for key in references if key not in candidates]
    extra = [key for key in candidates if key not in references]
    if missing or extra:
      which = f"no candidate for {missing[0]!r}" if missing else f"no reference for {extra[0]!r}"
      raise DataError(f"caption scoring: {which} ({len(missing)} missing, {len(extra)} extra)")
    if not references:
      return {**{name: None for name in CAPTION_METRICS}, "num_captions": 0}
    # One tokenizer run (one Java start) for both sides: references under ids 2i, candidates under 2i + 1.
    keys = list(references)
    as_list = lambda text: [text] if isinstance(text, str) else list(text)  # noqa: E731
    captions = {2 * i: [{"caption": text} for text in as_list(references[key])] for i, key in enumerate(keys)}
    captions.update({2 * i + 1: [{"caption": candidates[key]}] for i, key in enumerate(keys)})
    tokens = PTBTokenizer().tokenize(captions)
    gts_tokens = {i: tokens[2 * i] for i in range(len(keys))}
    res_tokens = {i: tokens[2 * i + 1] for i in range(len(keys))}
    with contextlib.redirect_stdout(io.StringIO()):  # Bleu prints its n-gram statistics
      bleu, _ = Bleu(4).compute_score(gts_tokens, res_tokens)
    meteor, _ = shared_meteor().compute_score(gts_tokens, res_tokens)
    rouge, _ = Rouge().compute_score(gts_tokens, res_tokens)
    cider, _ = Cider().compute_score(gts_tokens, res_tokens)
    values = list(bleu) + [meteor, rouge, cider]
    return {**{name: float(value) for name, value in zip(CAPTION_METRICS, values)}, "num_captions": len(keys)}

  def score_nux(self, references: Mapping[str, Mapping[str, str]], explanations: Mapping[str, str]
                ) -> dict[str, float]:
    """Nu-X scores: references token -> {"narration", "reasoning"}, explanations token -> generated text.

    The generated text is split by ``split_explanation``; tokens without an explanation are an error. Returns
    {narration_bleu_4, ..., reasoning_cider, explanation_bleu_1, ..., explanation_cider, num_explanations}.
    """
    split = {token: split_explanation(text) for token, text in explanations.items()}
    parts = {part: ({token: entry[part] for token, entry in references.items()},
                    {token: texts[i] for token, texts in split.items()}) for i, part in enumerate(NUX_PARTS)}
    parts["explanation"] = ({token: joined_explanation(entry["narration"], entry["reasoning"])
                             for token, entry in references.items()},
                            {token: joined_explanation(*texts) for token, texts in split.items()})
    out: dict[str, Any] = {f"{part}_{name}": value for part, (part_references, candidates) in parts.items()
                           for name, value in self.score(part_references, candidates).items() if name != "num_captions"}
    return {**out, "num_explanations": len(references)}

