"""docs/reproducing.md says which `mvlad evaluate` key compares with each paper figure (issue 13 item 5), and every
key it names is one `mvlad evaluate` writes."""

import re
from pathlib import Path

from mvlad_jax.evaluate.captions import CAPTION_METRICS, NUX_PARTS
from mvlad_jax.evaluate.planning import METRIC_KEYS

DOC = Path(__file__).resolve().parents[1] / "docs" / "reproducing.md"


def test_every_paper_figure_has_an_existing_key():
  text = DOC.read_text()
  section = text[text.index("## Which key compares with which paper figure"):text.index("## Expected figures")]
  rows = [line for line in section.splitlines() if line.startswith("| ") and "---" not in line][1:]
  named = {key for row in rows for key in re.findall(r"`([a-z0-9_]+)`", row.split("|")[2])}
  written = set(METRIC_KEYS) | {"failure_rate", "qa_accuracy_h0", "qa_accuracy_h1", "qa_accuracy_all"}
  written |= {f"{part}_{name}" for part in NUX_PARTS + ("explanation",) for name in CAPTION_METRICS}
  assert named and named <= written, named - written
  papers = {row.split("|")[1].strip() for row in rows}
  for figure in ("planning L2 1 s / 2 s / 3 s", "planning L2 Avg (1.28)", "FR",
                 "Nu-X CIDEr / BLEU-4 / METEOR / ROUGE-L", "nuScenes-QA H0 / H1 / All"):
    assert figure in papers, figure
  avg = next(row for row in rows if "Avg" in row.split("|")[1])
  assert "`l2_cumulative_3s`" in avg and "**The Avg oddity.**" in section and "1.45" in section
