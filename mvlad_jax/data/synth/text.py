"""Language of the synthetic world, generated from the scene's facts: Nu-X-style narration + reasoning per keyframe
(what the ego does in the next 3 s, and why) and nuScenes-QA-style questions (exist, count, object, status,
comparison; zero- and one-hop) over the keyframe's annotations, answered from a small closed vocabulary.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mvlad_jax.data.synth.drive import KEYFRAME_STEPS, SIM_DT

HORIZON_STEPS = 6 * KEYFRAME_STEPS  # 3 s
CATEGORIES = ("car", "truck", "bus", "pedestrian")
PLURAL = {"car": "cars", "truck": "trucks", "bus": "buses", "pedestrian": "pedestrians"}
STATUSES = {"car": ("moving", "stopped", "parked"), "truck": ("moving", "stopped", "parked"),
            "bus": ("moving", "stopped", "parked"), "pedestrian": ("moving", "standing")}
DIRECTIONS = ("front", "front right", "back right", "back", "back left", "front left")
# Every answer a template can produce (yes/no, counts 0-10, categories, statuses).
ANSWERS = ("yes", "no") + tuple(str(n) for n in range(11)) + CATEGORIES + ("moving", "stopped", "parked", "standing")


@dataclasses.dataclass(frozen=True)
class SeenObject:
  category: str  # car | truck | bus | pedestrian
  status: str  # moving | stopped | parked | standing
  ego_xy: tuple[float, float]  # x forward, y left

  @property
  def direction(self) -> str:
    """The camera sector the object is in (nuScenes-QA's six directions)."""
    azimuth = np.degrees(np.arctan2(self.ego_xy[1], self.ego_xy[0]))  # left positive
    if abs(azimuth) <= 30:
      return "front"
    if abs(azimuth) >= 150:
      return "back"
    side = "left" if azimuth > 0 else "right"
    return f"front {side}" if abs(azimuth) < 90 else f"back {side}"


def _lateral_phrase(scene, i: int, j: int) -> tuple[str, str | None]:
  """What the ego does laterally over steps i..j, and the cause when the road decides it."""
  ego = scene.ego
  s0, s1 = ego.route_s[i], ego.route_s[j]
  for junction in scene.intersections:
    if junction.turn != "straight" and s0 < junction.s_exit and s1 > junction.s_stop - 2.0:
      return f"turns {junction.turn} at the intersection", f"its route turns {junction.turn} at the intersection ahead"
  if ego.lane_change_start is not None:
    t_lc = ego.lane_change_start
    duration = max(25.0, 4.0 * scene.params.desired_speed) / max(scene.params.desired_speed, 1.0)
    if i * SIM_DT - duration <= t_lc <= j * SIM_DT:
      return f"changes to the {ego.lane_change_side} lane", "a stopped vehicle blocks its lane ahead"
  turn = float(np.degrees(ego.yaw[j] - ego.yaw[i]))
  if abs(turn) > 8.0 and ego.speed[i:j + 1].max() > 0.5:
    side = "left" if turn > 0 else "right"
    return f"follows the road curving to the {side}", f"the road ahead curves to the {side}"
  return "drives straight", None


def narration_and_reasoning(scene, step: int) -> tuple[str, str]:
  """Nu-X-style (narration, reasoning) of the keyframe at simulation ``step``."""
  ego = scene.ego
  end = min(step + HORIZON_STEPS, scene.steps)
  v_now, v_end = float(ego.speed[step]), float(ego.speed[end])
  v_min, v_max = float(ego.speed[step:end + 1].min()), float(ego.speed[step:end + 1].max())
  if v_now < 0.3 and v_max < 0.5:
    longitudinal = "remains stationary"
  elif v_now < 0.5 and v_end > v_now + 1.0:
    longitudinal = "starts moving"
  elif v_min < 0.3 and v_now > 1.0:
    longitudinal = "slows down to a stop"
  elif v_end < v_now - 1.0:
    longitudinal = "slows down"
  elif v_end > v_now + 1.0:
    longitudinal = "speeds up"
  else:
    longitudinal = "keeps a steady speed"
  lateral, lateral_cause = _lateral_phrase(scene, step, end)
  reasons = [r for r in ego.reason[step:end + 1] if r != "free"]
  cause = None
  t = step * SIM_DT
  if longitudinal in ("slows down to a stop", "slows down", "remains stationary") and reasons:
    main = max(set(reasons), key=reasons.count)
    cause = {"red_light": "the traffic light ahead is red", "lead": "the vehicle ahead is braking",
             "pedestrian": "a pedestrian is crossing the road ahead", "curve": lateral_cause,
             "zone": "it enters a slow zone ahead"}.get(main)
    if main == "lead" and not any(track.braking[step:end + 1].any() for track in scene.tracks if track.role == "lead"):
      cause = "it keeps a safe distance to the slower vehicle ahead"
  elif longitudinal in ("starts moving", "speeds up"):
    for junction in scene.intersections:
      for t_from, state in junction.signal or ():
        if state == "green" and t_from > 0 and t - 2.0 <= t_from <= t + 3.0 and junction.s_stop > ego.route_s[step]:
          cause = "the traffic light ahead turns green"
    front = ego.route_s[step] + 3.6
    if cause is None and any(front - 30.0 <= end <= front + 3.0 * max(v_now, 1.0) for _, end, _ in scene.zones):
      cause = "it leaves the slow zone"
    if cause is None and scene.crossings and "pedestrian" in ego.reason[max(0, step - 20):step + 1]:
      cause = "the pedestrian has crossed the road"
    if cause is None and "lead" in reasons:
      cause = "the vehicle ahead speeds up"
  if cause is None and lateral_cause is not None:
    cause = lateral_cause
  if cause is None:
    cause = "the road ahead is clear" if longitudinal != "remains stationary" else "the traffic ahead is stopped"
  if lateral == "drives straight" and longitudinal in ("remains stationary", "slows down to a stop"):
    narration = f"The ego car {longitudinal}."
  else:
    narration = f"The ego car {longitudinal} and {lateral}."
  return narration, f"Because {cause}."


def questions(objects: list[SeenObject], rng: np.random.Generator) -> list[dict]:
  """Five questions, one per template type, each zero- or one-hop at random; answers from ANSWERS."""
  out = []
  # The objects whose fields (category, status, direction) equal the given values.
  by = lambda **kw: [o for o in objects if all(getattr(o, k) == v for k, v in kw.items())]  # noqa: E731

  def pick(seq):
    return seq[int(rng.integers(len(seq)))]

  def add(template, hop, question, answer):
    assert answer in ANSWERS, answer
    out.append({"question": question, "answer": answer, "num_hop": hop, "template_type": template})

  # exist
  category = pick(CATEGORIES)
  if rng.random() < 0.5:
    status = pick(STATUSES[category])
    add("exist", 0, f"Are there any {status} {PLURAL[category]}?", "yes" if by(category=category, status=status)
        else "no")
  else:
    direction = pick(DIRECTIONS)
    found = by(category=category, direction=direction)
    add("exist", 1, f"Are there any {PLURAL[category]} to the {direction} of the ego car?", "yes" if found else "no")
  # count (answers above 10 are "10")
  category = pick(CATEGORIES)
  if rng.random() < 0.5:
    add("count", 0, f"How many {PLURAL[category]} are there?", str(min(len(by(category=category)), 10)))
  else:
    status, direction = pick(STATUSES[category]), pick(DIRECTIONS)
    found = by(category=category, status=status, direction=direction)
    add("count", 1, f"How many {status} {PLURAL[category]} are to the {direction} of the ego car?",
        str(min(len(found), 10)))
  # object: only asked when the answer is unique
  candidates = []
  for status in ("moving", "stopped", "parked", "standing"):
    cats = {o.category for o in by(status=status)}
    if len(cats) == 1:
      candidates.append((0, f"What is the {status} thing?", cats.pop()))
    for direction in DIRECTIONS:
      cats = {o.category for o in by(status=status, direction=direction)}
      if len(cats) == 1:
        candidates.append((1, f"What is the {status} thing to the {direction} of the ego car?", cats.pop()))
  if candidates:
    add("object", *pick(candidates))
  # status: only asked about an object that is the only one of its kind (in its direction)
  candidates = []
  for category in CATEGORIES:
    same = by(category=category)
    if len(same) == 1:
      candidates.append((0, f"What status is the {category}?", same[0].status))
    for direction in DIRECTIONS:
      here = by(category=category, direction=direction)
      if len(here) == 1:
        candidates.append((1, f"What status is the {category} to the {direction} of the ego car?", here[0].status))
  if candidates:
    add("status", *pick(candidates))
  # comparison
  if rng.random() < 0.5:
    a, b = rng.choice(len(CATEGORIES), size=2, replace=False)
    ca, cb = CATEGORIES[int(a)], CATEGORIES[int(b)]
    add("comparison", 0, f"Are there an equal number of {PLURAL[ca]} and {PLURAL[cb]}?",
        "yes" if len(by(category=ca)) == len(by(category=cb)) else "no")
  else:
    category = pick(CATEGORIES)
    d1, d2 = (DIRECTIONS[int(d)] for d in rng.choice(len(DIRECTIONS), size=2, replace=False))
    more = len(by(category=category, direction=d1)) > len(by(category=category, direction=d2))
    add("comparison", 1, f"Are there more {PLURAL[category]} to the {d1} of the ego car than to the {d2}?",
        "yes" if more else "no")
  return out
