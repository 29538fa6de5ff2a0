"""`mvlad drive` and the planner API end to end on a 4-scene synthetic world (2 held out), with random tiny MVLAD
checkpoints (cameras and vision-blind), the tiny tokenizer and a grid codebook:
- the closed-loop sample at the log's own pose is the prepared sample (image bytes, ego state, past, command, route);
- planning prepared samples through Planner.plan from raw inputs equals `mvlad evaluate`'s predictions;
- a two-scene closed-loop run writes every planner in one schema; the same seed gives an identical closed_loop.json;
- bad input (a scene not held out, an unknown tracker setting, a camera-set mismatch): exit 2, one line, no output.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from flax import nnx
from PIL import Image

from mvlad_jax import cli
from mvlad_jax.actions.codebook import Codebook, save_codebook
from mvlad_jax.checkpoint import save_checkpoint
from mvlad_jax.config import load_config
from mvlad_jax.data.prepare import prepare
from mvlad_jax.data.route import route_ahead
from mvlad_jax.data.store import Store
from mvlad_jax.data.synth import synthesize
from mvlad_jax.drive import loop
from mvlad_jax.drive.run import blind_config
from mvlad_jax.drive.world import SceneRenderer, load_scene, open_world
from mvlad_jax.models.mvlad import MVLAD

CONFIG = Path(__file__).resolve().parents[2] / "configs" / "tiny.py"


@pytest.fixture(scope="module")
def setup(tmp_path_factory, tiny_tokenizer_dir):
  tmp = tmp_path_factory.mktemp("drive")
  root = synthesize(tmp / "world", 4, seed=3, num_keyframes=8, val_fraction=0.5, image_scale=0.05)
  for split in ("train", "val"):
    prepare(root, "v1.0-synth", split, tmp / "prepared")
  grid_x, grid_y = np.meshgrid(np.linspace(0.0, 30.0, 8), np.linspace(-6.0, 6.0, 8), indexing="ij")
  save_codebook(Codebook(np.stack([grid_x.ravel(), grid_y.ravel()], -1)), tmp / "CODEBOOK.npz")
  overrides = [f"data.prepared_dir={tmp / 'prepared'}", f"data.tokenizer_dir={tiny_tokenizer_dir}",
               f"action.codebook_path={tmp / 'CODEBOOK.npz'}", "decode.batch_size=8", "data.eval_split=val",
               "vision.cameras=CAM_FRONT"]
  config = load_config(CONFIG, overrides)
  save_checkpoint(tmp / "ckpt", config, MVLAD(config, rngs=nnx.Rngs(0)), kind="mvlad")
  save_checkpoint(tmp / "blind", blind_config(config), MVLAD(blind_config(config), rngs=nnx.Rngs(1)), kind="mvlad")
  common = ["--config", str(CONFIG), "--checkpoint", str(tmp / "ckpt")] + [f"--config.{o}" for o in overrides]
  return tmp, root, config, common


def test_closed_loop_sample_on_the_log_path_is_the_prepared_sample(setup):
  tmp, root, _, _ = setup
  world = open_world(root, "v1.0-synth")
  store = Store(tmp / "prepared" / "val.store")
  for name in world.splits["val"]:
    scene = load_scene(world, name)
    renderer = SceneRenderer(world, scene, ("CAM_FRONT",))
    rows = [i for i in range(len(store)) if store.text("scene_name", i) == name]
    log = scene.ego
    for k in (0, 2, len(rows) - 1):  # k = 1 differs by design: training's acceleration there reads the future
      row, step = store[rows[k]], 10 * k
      image = renderer.images(step, log.xy[step], float(log.yaw[step]))["CAM_FRONT"]
      with Image.open(root / row["camera_CAM_FRONT"]) as disk:
        assert np.array_equal(image, np.asarray(disk.convert("RGB")))
      ego = loop.ego_state(log.xy[:step + 1:10], log.yaw[:step + 1:10], 4, log.xy[::10], log.yaw[::10])
      np.testing.assert_allclose([ego.speed, ego.acceleration, ego.yaw_rate], row["ego_state"], atol=1e-5)
      np.testing.assert_array_equal(ego.past_valid, row["past_valid"])
      np.testing.assert_allclose(ego.past_waypoints, row["past_waypoints"], atol=1e-5)
      assert loop.route_command(scene, step, log.xy[step], float(log.yaw[step]), float(log.route_s[step])) == \
          row["command"]
      points, valid = route_ahead(world.route(name), log.xy[step], float(log.yaw[step]))
      np.testing.assert_array_equal(valid, row["route_valid"])
      assert valid.all()
      np.testing.assert_allclose(points, row["route_points"], atol=1e-3)


@pytest.mark.parametrize("readout", ["code", "centroid"])
def test_planner_api_from_raw_inputs_equals_evaluate(setup, readout):
  import dataclasses

  import mvlad_jax

  tmp, root, config, common = setup
  out = tmp / f"eval_{readout}" / "metrics.json"
  assert cli.main(["evaluate", *common, "--split", "val", "--out", str(out), "--no-latency", "--no-captions",
                   f"--config.decode.action_readout={readout}"]) == 0
  predictions = json.loads(out.with_name("metrics.predictions.json").read_text())
  store = Store(tmp / "prepared" / "val.store")
  config = dataclasses.replace(config, decode=dataclasses.replace(config.decode, action_readout=readout))
  planner = mvlad_jax.Planner.from_checkpoint(tmp / "ckpt", config)
  images, egos, commands, tokens = [], [], [], []
  for i in range(len(store)):
    row = store[i]
    with Image.open(root / row["camera_CAM_FRONT"]) as picture:
      images.append({"CAM_FRONT": np.asarray(picture.convert("RGB"))})  # full-size frames: the API resizes
    speed, accel, yaw_rate = (float(v) for v in row["ego_state"])
    egos.append(mvlad_jax.EgoState(row["past_waypoints"], speed, accel, yaw_rate, past_valid=row["past_valid"]))
    commands.append(["left", "right", "straight"][int(row["command"])])
    tokens.append(store.text("sample_token", i))
  result = planner.plan(images, egos, commands)
  assert result.waypoints.shape == (len(store), 6, 2)
  np.testing.assert_allclose(result.waypoints, np.asarray([predictions[t] for t in tokens]), atol=1e-6)
  single = planner.plan(images[0], egos[0], commands[0])  # one observation: a batch of one
  np.testing.assert_allclose(single.waypoints[0], predictions[tokens[0]], atol=1e-6)


def test_two_scene_closed_loop_run_is_complete_and_deterministic(setup):
  tmp, _, _, common = setup
  args = ["drive", *common, "--vision-blind-checkpoint", str(tmp / "blind"), "--scenes", "2", "--seconds", "1.5",
          "--gifs", "1"]
  assert cli.main([*args, "--out", str(tmp / "run1")]) == 0
  record = json.loads((tmp / "run1" / "closed_loop.json").read_text())
  assert set(record["planners"]) == {"model", "vision_blind", "constant_velocity", "tracker_oracle",
                                     "codebook_oracle", "expert"}
  assert len(record["scenes"]) == 2 and record["settings"]["keyframes"] == 3 and record["skipped"] == {}
  keys = None
  for planner, entry in record["planners"].items():
    assert set(entry["scenes"]) == set(record["scenes"])
    for scene in entry["scenes"].values():
      keys = keys or set(scene)
      assert set(scene) == keys and 0.0 <= scene["driving_score"] <= 100.0
      assert scene["driving_score"] == pytest.approx(scene["route_completion"] * scene["infraction_penalty"],
                                                     abs=1e-3)
    overall = entry["overall"]
    assert overall["driving_score"] == pytest.approx(np.mean([s["driving_score"] for s in entry["scenes"].values()]),
                                                     abs=1e-3)
  assert record["planners"]["expert"]["overall"]["route_completion"] == 100.0
  oracle = record["planners"]["tracker_oracle"]["overall"]  # the log's future tracked: what the tracker alone loses
  assert oracle["route_completion"] > 99.0 and sum(oracle["infractions"].values()) == 0
  table = [line for line in (tmp / "run1" / "report.md").read_text().splitlines() if line.startswith("| expert")]
  assert len(table) == 1 and table[0].startswith("| expert (log replay) | 100.0 ± 0.0 | 100.0 | 1.000 |")
  with Image.open(tmp / "run1" / "gifs" / f"{record['scenes'][0]}.gif") as gif:
    assert gif.n_frames == 3
  timing = json.loads((tmp / "run1" / "timing.json").read_text())
  assert set(timing["model"]["median_s"]) == {"render", "state", "build", "decode", "track"}
  assert cli.main([*args, "--out", str(tmp / "run2")]) == 0
  assert (tmp / "run2" / "closed_loop.json").read_bytes() == (tmp / "run1" / "closed_loop.json").read_bytes()


def test_the_closed_loop_gives_route_models_the_route_from_the_driven_pose(setup):
  """With routes, every observation's ego state carries data/route.py's points ahead of the ego's actual pose; a
  drive without them carries none (what the tiny text-ego checkpoints get)."""
  from mvlad_jax.drive.tracker import TrackerConfig

  _, root, _, _ = setup
  world = open_world(root, "v1.0-synth")
  names = world.splits["val"]
  scenes = [load_scene(world, name) for name in names]
  routes = [world.route(name) for name in names]
  seen = []

  def veer_left(obs):  # drives off the log's line, so the route points are not the log's
    seen.append(obs)
    return np.stack([np.stack([np.arange(1.0, 7.0) * 4.0, 0.3 * np.arange(1.0, 7.0) ** 2], -1)] * len(obs.ego))

  for given in (routes, None):
    loop.run_closed_loop(scenes, [None] * len(scenes), veer_left, keyframes=3, past_steps=4, tracker=TrackerConfig(),
                         needs_images=False, timings={k: [] for k in ("render", "state", "track")}, routes=given)
  with_routes, without = seen[:3], seen[3:]
  for obs in with_routes:
    for i, ego in enumerate(obs.ego):
      points, valid = route_ahead(routes[i], obs.xy[i], float(obs.yaw[i]))
      np.testing.assert_array_equal(ego.route_points, points)
      np.testing.assert_array_equal(ego.route_valid, valid)
  assert abs(with_routes[-1].ego[0].route_points[0, 1]) > 0.2  # the car has left its lane: the route shows it
  assert all(ego.route_points is None for obs in without for ego in obs.ego)


@pytest.mark.parametrize("extra, message", [
    (["--scene", "TRAIN"], "is not a held-out scene"),
    (["--tracker", "max_sped=3"], "unknown tracker setting 'max_sped'"),
    (["--config.vision.cameras=CAM_FRONT,CAM_BACK"], "trained on cameras CAM_FRONT"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(setup, capsys, extra, message):
  tmp, root, _, common = setup
  if extra[:2] == ["--scene", "TRAIN"]:
    extra = ["--scene", json.loads((root / "v1.0-synth" / "splits.json").read_text())["train"][0]]
  out = tmp / "bad"
  assert cli.main(["drive", *common, *extra, "--scenes", "2", "--out", str(out)]) == 2
  err = capsys.readouterr().err.strip()
  assert message in err and len(err.splitlines()) == 1
  assert not out.exists()


def test_a_twin_trained_with_another_codebook_is_refused(setup, capsys):
  """The twin decodes with the config's codebook: one trained with other codes (another world) is a one-line error."""
  import dataclasses

  from mvlad_jax.actions.codebook import load_codebook

  tmp, _, config, common = setup
  save_codebook(Codebook(load_codebook(tmp / "CODEBOOK.npz").centroids + 1.0), tmp / "OTHER.npz")
  twin = blind_config(config)
  twin = dataclasses.replace(twin, action=dataclasses.replace(twin.action, codebook_path=str(tmp / "OTHER.npz")))
  save_checkpoint(tmp / "blind_other", twin, MVLAD(twin, rngs=nnx.Rngs(2)), kind="mvlad")
  out = tmp / "bad_twin"
  args = ["drive", *common, "--vision-blind-checkpoint", str(tmp / "blind_other"), "--scenes", "2", "--out", str(out)]
  assert cli.main(args) == 2
  err = capsys.readouterr().err.strip()
  assert "trained with action.codebook_path=" in err and len(err.splitlines()) == 1
  assert not out.exists()
