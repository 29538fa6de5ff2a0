"""The public planner API from raw inputs (docs/api.md): camera images, the ego state and a command -> ego-frame
waypoints (metres) and, when asked, the explanation.

    planner = mvlad_jax.Planner.from_checkpoint("runs/model/stage2")
    result = planner.plan(images={"CAM_FRONT": frame}, ego=EgoState(past_waypoints, speed, accel, yaw_rate),
                          command="straight", explain=True)
    result.waypoints  # float32 [1, N_a, 2], x forward, y left, 0.5 s apart

The preprocessing is training's: images go through data.images.stack_cameras (bicubic resize to data.image_size, as
load_image after the JPEG decode), and the rest of the sample is SequenceBuilder.build_drive of a keyframe row with
the fields the prepared split stores (float32, as its columns) and the future unknown (mask tokens). Decoding
is evaluation's jitted BatchDecoder (plan-only when ``explain`` is False: it stops once the trajectory is complete),
and waypoints are read as evaluation reads them (actions.codebook.read_trajectory, decode.action_readout): no second
copy of any of them. Lists of inputs plan a batch
(padded to the mesh's batch shards with copies of the last row; the padding's outputs are dropped).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Mapping, Optional, Sequence, Union

import numpy as np

from mvlad_jax.errors import CheckpointError, DataError

COMMANDS = {"left": 0, "turn left": 0, "right": 1, "turn right": 1, "straight": 2, "go straight": 2}


@dataclasses.dataclass(frozen=True)
class EgoState:
  """The ego's own past and motion, as a prepared keyframe holds them.

  past_waypoints: float [P, 2] earlier positions (0.5 s apart, oldest first, the current position excluded) in the
  CURRENT ego frame (x forward, y left, metres, origin at the rear axle); past_valid: which of them exist (default
  all); speed m/s, acceleration m/s^2 (along the heading), yaw_rate rad/s (counter-clockwise positive).
  route_points: float [R, 2], the route 5-40 m ahead in the same frame (data/route.py ROUTE_AHEAD_M; route_ahead
  computes them from a route polyline), read by models trained with data.route_input; route_valid: which of them
  exist (default all). Without them a route model sees the route as unknown (masked), as for a dataset without one.
  """

  past_waypoints: np.ndarray
  speed: float
  acceleration: float = 0.0
  yaw_rate: float = 0.0
  past_valid: Optional[np.ndarray] = None
  route_points: Optional[np.ndarray] = None
  route_valid: Optional[np.ndarray] = None

  @classmethod
  def from_poses(cls, past_poses: np.ndarray, pose: np.ndarray, speed: float, acceleration: float = 0.0,
                 yaw_rate: float = 0.0, past_valid: Optional[np.ndarray] = None) -> "EgoState":
    """From global planar poses (x, y, yaw): past_poses [P, 3] oldest first, pose [3] the current one."""
    past_poses, pose = np.asarray(past_poses, np.float64).reshape(-1, 3), np.asarray(pose, np.float64)
    local = to_ego_frame(past_poses[:, :2], pose[:2], pose[2])
    return cls(local, float(speed), float(acceleration), float(yaw_rate), past_valid)


def to_ego_frame(points: np.ndarray, origin: np.ndarray, yaw) -> np.ndarray:
  """Planar points [..., 2] in the frame of the pose (origin [..., 2], heading yaw): x forward, y left."""
  rel = np.asarray(points) - origin
  c, s = np.cos(yaw), np.sin(yaw)
  return np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], axis=-1)


@dataclasses.dataclass
class PlanResult:
  waypoints: np.ndarray  # float32 [b, N_a, 2], ego frame, 0.5 s apart
  action_codes: np.ndarray  # int32 [b, N_a]
  explanations: Optional[list[str]]  # per row, when explain=True (stage-2 models)
  seconds: float  # decode wall clock (dispatch to host)


def command_id(command: Union[int, str]) -> int:
  if isinstance(command, (int, np.integer)) and 0 <= int(command) <= 2:
    return int(command)
  if isinstance(command, str) and command.strip().lower() in COMMANDS:
    return COMMANDS[command.strip().lower()]
  raise DataError(f"command {command!r}: expected 0/1/2 or one of left, right, straight")


def stored_config(path: Path):
  """The config stored with a model checkpoint folder, a training workdir or one of its step folders."""
  from mvlad_jax.checkpoint import read_meta
  from mvlad_jax.config import read_config_json

  if not path.exists():
    raise CheckpointError(f"checkpoint not found: {path}")
  if (path / "checkpoint.json").is_file():
    return read_meta(path)[0]
  for candidate in (path / "config.json", path.parent.parent / "config.json"):
    if candidate.is_file() and (candidate.parent / "checkpoints").is_dir():
      return read_config_json(candidate)
  raise CheckpointError(f"{path}: no config.json (neither a model checkpoint nor a training workdir)")


class Planner:
  """A loaded MVLAD model with its tokenizer, codebook and jitted decoders, planning from raw inputs."""

  def __init__(self, config, model, mesh):
    from mvlad_jax.data.pipeline import builder_from_config
    from mvlad_jax.evaluate.decoding import BatchDecoder

    self.config, self.mesh = config, mesh
    self.builder = builder_from_config(config)
    self.codebook = self.builder.encode_actions.codebook  # the one builder_from_config loaded and checked
    self.decoder = BatchDecoder(config, model, mesh)
    self.uses_images = bool(config.vision.enabled and config.data.use_images)
    self.cameras = tuple(config.vision.cameras)

  @classmethod
  def from_checkpoint(cls, path: str | Path, config=None) -> "Planner":
    """Loads a model checkpoint folder or training workdir; ``config`` defaults to the one stored with it."""
    from mvlad_jax.evaluate.model_loading import load_on_mesh

    path = Path(path)
    config = stored_config(path) if config is None else config  # a missing path: load_model's error
    mesh, model = load_on_mesh(path, config)
    return cls(config, model, mesh)

  def sample(self, images: Optional[Mapping[str, np.ndarray]], ego: EgoState, command: Union[int, str]
             ) -> dict[str, np.ndarray]:
    """The model input of one raw observation: the arrays a prepared drive sample has (future unknown)."""
    from mvlad_jax.data.images import stack_cameras

    past = np.asarray(ego.past_waypoints, np.float64).reshape(-1, 2)
    past_steps = self.config.data.past_steps
    if len(past) != past_steps:
      raise DataError(f"ego.past_waypoints: expected {past_steps} points (data.past_steps), got {len(past)}")
    valid = np.ones(past_steps, np.int32) if ego.past_valid is None else np.asarray(ego.past_valid, np.int32)
    if valid.shape != (past_steps,):
      raise DataError(f"ego.past_valid: expected shape ({past_steps},), got {valid.shape}")
    num_actions = self.builder.layout.num_actions
    # A keyframe row as the prepared store holds it (float32 columns), the future unknown; training's build_drive
    # turns it into the sample (instruction, token region, and whatever else the builder adds).
    row = {"command": np.int32(command_id(command)),
           "ego_state": np.asarray([ego.speed, ego.acceleration, ego.yaw_rate], np.float32),
           "past_waypoints": past.astype(np.float32), "past_valid": valid,
           "future_waypoints": np.zeros((num_actions, 2), np.float32), "future_valid": np.zeros(num_actions, np.int32),
           "action_codes": np.zeros(num_actions, np.int64),
           "has_nux": bool(self.builder.layout.reasoning_tokens), "narration": "", "reasoning": ""}
    if self.builder.layout.route_input:
      row["route_points"], row["route_valid"] = self._route(ego)
    sample = self.builder.build_drive(row)
    if self.uses_images:
      if images is None:
        raise DataError(f"images: this model needs cameras {', '.join(self.cameras)}")
      sample["images"] = stack_cameras(images, self.cameras, self.config.data.image_size, where="images")
    return sample

  @staticmethod
  def _route(ego: EgoState) -> tuple[np.ndarray, np.ndarray]:
    from mvlad_jax.data.route import ROUTE_AHEAD_M, no_route

    if ego.route_points is None:
      return no_route()
    points = np.asarray(ego.route_points, np.float32)
    valid = np.ones(len(points), np.int32) if ego.route_valid is None else np.asarray(ego.route_valid, np.int32)
    if points.shape != (len(ROUTE_AHEAD_M), 2) or valid.shape != (len(ROUTE_AHEAD_M),):
      raise DataError(f"ego.route_points / route_valid: expected shapes ({len(ROUTE_AHEAD_M)}, 2) and "
                      f"({len(ROUTE_AHEAD_M)},) (data/route.py ROUTE_AHEAD_M), got {points.shape} and {valid.shape}")
    return points, valid

  def plan_samples(self, samples: Sequence[Mapping[str, np.ndarray]], *, explain: bool = False, seed: int = 0,
                   rng=None) -> PlanResult:
    """Plans a batch of prepared-style samples (``sample()`` outputs or pipeline rows)."""
    import jax

    from mvlad_jax.actions.codebook import read_trajectory
    from mvlad_jax.evaluate.decoding import DECODE_KEYS

    if not samples:
      raise DataError("plan: no inputs")
    rows = list(samples)
    rows += [rows[-1]] * (-len(rows) % self.decoder.shards)
    batch = {key: np.stack([np.asarray(row[key]) for row in rows]) for key in DECODE_KEYS if key in rows[0]}
    key = jax.random.key(seed) if rng is None else rng
    timed = self.decoder(batch, key, plan_only=not explain)
    n = len(samples)
    codes = np.asarray(timed.output["action_codes"][:n], np.int32)
    probs = timed.output.get("action_probs")
    waypoints = read_trajectory(self.codebook, codes, None if probs is None else np.asarray(probs[:n]),
                                self.config.decode.action_readout)
    explanations = [self.builder.decode_reasoning(ids) for ids in timed.output["token_ids"][:n]] if explain else None
    return PlanResult(waypoints=waypoints, action_codes=codes, explanations=explanations, seconds=timed.seconds)

  def plan(self, images, ego, command, *, explain: bool = False, seed: int = 0, rng=None) -> PlanResult:
    """Plans one observation (images a {camera: uint8 [H, W, 3]} dict, ego an EgoState, command 0/1/2 or
    left/right/straight) or a batch (lists of each, the same length). Returns a PlanResult with a batch axis."""
    if isinstance(ego, EgoState):
      images, ego, command = [images], [ego], [command]
    if not (len(ego) == len(command) == len(images)):
      raise DataError(f"plan: {len(images)} image sets, {len(ego)} ego states and {len(command)} commands")
    samples = [self.sample(i, e, c) for i, e, c in zip(images, ego, command)]
    return self.plan_samples(samples, explain=explain, seed=seed, rng=rng)
