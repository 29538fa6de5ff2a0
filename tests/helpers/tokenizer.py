"""The driving-text corpus the tests' tiny tokenizer is trained on (tests/conftest.py tiny_tokenizer_dir)."""

from __future__ import annotations


def tokenizer_corpus(num_instructions: int = 300, seed: int = 0) -> list[str]:
  """Driving text like the sequences hold: instructions with numbers, Nu-X-style narration, QA questions/answers."""
  import numpy as np

  from mvlad_jax.data.sequences import instruction_text

  rng = np.random.default_rng(seed)
  texts = []
  for _ in range(num_instructions):
    past = np.cumsum(rng.normal([2.0, 0.0], [1.0, 0.3], (4, 2)), axis=0) - 8.0
    texts.append(instruction_text(int(rng.integers(3)), float(rng.uniform(0, 15)), float(rng.normal(0, 1)),
                                  float(rng.normal(0, 0.1)), past, np.ones(4, int)))
  narrations = ["the ego car drives straight", "the ego car slows down", "the ego car turns left at the intersection",
                "the ego car turns right", "the ego car stops at the red light", "the ego car changes lanes"]
  reasons = ["the road ahead is clear", "a pedestrian is crossing", "the traffic light is red",
             "the lead vehicle is braking", "the road curves to the left", "the lane ends ahead"]
  for narration in narrations:
    for reason in reasons:
      texts.append(f"Narration: {narration}. Reasoning: because {reason}.")
  for question, answer in (("Are there any cars to the front?", "yes"), ("How many pedestrians are there?", "2"),
                           ("What is the status of the truck?", "moving"), ("Is there a bus?", "no")):
    texts.append(f"Question: {question} {answer}")
  return texts
