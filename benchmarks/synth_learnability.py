"""Do the synthetic world's images carry information that the ego history and command cannot?

Trains two small PyTorch regressors of the 3 s future (6 waypoints) on the same keyframes: one on the ego history +
command only, one that also sees the CAM_FRONT image at the demo's resolution (64x64), and compares their L2 at 3 s
on held-out scenes with a constant-velocity baseline. A quick proxy for the demo's requirement (the tiny MVLAD with
images must beat both the constant-velocity planner and itself without images by >= 15% L2 at 3 s).

  .venv/bin/python benchmarks/synth_learnability.py [--scenes 60] [--seed 0] [--epochs 60]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from PIL import Image

from mvlad_jax.data.synth import build_scene, ground_quads, render, rig, scene_cuboids

PAST, FUTURE, SIZE = 4, 6, 64


def keyframe_samples(scene, image_fn) -> list[dict]:
  xy, yaw = scene.ego.xy[::10], scene.ego.yaw[::10]
  out = []
  for k in range(PAST, len(xy) - FUTURE):
    c, s = np.cos(yaw[k]), np.sin(yaw[k])
    to_ego = lambda p: np.stack([c * (p[:, 0] - xy[k, 0]) + s * (p[:, 1] - xy[k, 1]),  # noqa: E731
                                 -s * (p[:, 0] - xy[k, 0]) + c * (p[:, 1] - xy[k, 1])], axis=-1)
    past, future = to_ego(xy[k - PAST:k]), to_ego(xy[k + 1:k + 1 + FUTURE])
    speed = np.linalg.norm(xy[k] - xy[k - 1]) / 0.5
    accel = (speed - np.linalg.norm(xy[k - 1] - xy[k - 2]) / 0.5) / 0.5
    lateral = future[-1, 1]
    command = np.eye(3)[0 if lateral >= 2.0 else 1 if lateral <= -2.0 else 2]
    out.append({"history": np.concatenate([past.ravel(), [speed, accel], command]).astype(np.float32),
                "future": future.astype(np.float32), "image": image_fn(k), "speed": speed})
  return out


class Planner(torch.nn.Module):
  def __init__(self, history_dim: int, use_image: bool):
    super().__init__()
    self.use_image = use_image
    if use_image:
      self.cnn = torch.nn.Sequential(
          torch.nn.Conv2d(3, 16, 5, stride=2, padding=2), torch.nn.ReLU(),
          torch.nn.Conv2d(16, 32, 3, stride=2, padding=1), torch.nn.ReLU(),
          torch.nn.Conv2d(32, 32, 3, stride=2, padding=1), torch.nn.ReLU(),
          torch.nn.AdaptiveAvgPool2d((4, 4)), torch.nn.Flatten(), torch.nn.Linear(512, 64), torch.nn.ReLU())
    self.head = torch.nn.Sequential(torch.nn.Linear(history_dim + (64 if use_image else 0), 128), torch.nn.ReLU(),
                                    torch.nn.Linear(128, 128), torch.nn.ReLU(), torch.nn.Linear(128, FUTURE * 2))

  def forward(self, history, image):
    features = [history]
    if self.use_image:
      features.append(self.cnn(image))
    return self.head(torch.cat(features, dim=1)).view(-1, FUTURE, 2)


def fit_and_score(train, test, use_image: bool, epochs: int, seed: int) -> float:
  torch.manual_seed(seed)
  stack = lambda rows, key: torch.from_numpy(np.stack([r[key] for r in rows]))  # noqa: E731
  h_train, h_test = stack(train, "history"), stack(test, "history")
  mean, std = h_train.mean(0), h_train.std(0) + 1e-3
  h_train, h_test = (h_train - mean) / std, (h_test - mean) / std
  y_train, y_test = stack(train, "future"), stack(test, "future")
  i_train = stack(train, "image").permute(0, 3, 1, 2).float() / 127.5 - 1.0
  i_test = stack(test, "image").permute(0, 3, 1, 2).float() / 127.5 - 1.0
  model = Planner(h_train.shape[1], use_image)
  optimiser = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
  for _ in range(epochs):
    order = torch.randperm(len(h_train))
    for batch in order.split(64):
      loss = (model(h_train[batch], i_train[batch]) - y_train[batch]).norm(dim=-1).mean()
      optimiser.zero_grad()
      loss.backward()
      optimiser.step()
  with torch.no_grad():
    return float((model(h_test, i_test) - y_test)[:, -1].norm(dim=-1).mean())


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--scenes", type=int, default=60)
  parser.add_argument("--seed", type=int, default=0)
  parser.add_argument("--epochs", type=int, default=60)
  args = parser.parse_args()
  torch.set_num_threads(1)
  front = rig(0.125)[0]
  start = time.perf_counter()
  by_scene = []
  for i in range(args.scenes):
    scene = build_scene(np.random.default_rng([args.seed, i]), 40)
    ground = ground_quads(scene)
    image_fn = lambda k: np.asarray(render(front, scene.ego.xy[10 * k], float(scene.ego.yaw[10 * k]), ground,  # noqa
                                           scene_cuboids(scene, 10 * k)).resize((SIZE, SIZE), Image.BILINEAR))
    by_scene.append((scene.theme, keyframe_samples(scene, image_fn)))
  print(f"{args.scenes} scenes rendered (CAM_FRONT only) in {time.perf_counter() - start:.1f} s")
  held_out = set(np.random.default_rng(args.seed).permutation(args.scenes)[:max(1, args.scenes // 5)].tolist())
  train = [r for i, (_, rows) in enumerate(by_scene) if i not in held_out for r in rows]
  test = [r for i, (_, rows) in enumerate(by_scene) if i in held_out for r in rows]
  cv = float(np.mean([np.linalg.norm(r["future"][-1] - np.array([3.0 * r["speed"], 0.0])) for r in test]))
  history_only = fit_and_score(train, test, False, args.epochs, args.seed)
  with_image = fit_and_score(train, test, True, args.epochs, args.seed)
  print(f"{len(train)} train / {len(test)} held-out keyframes ({len(held_out)} scenes)")
  print(f"L2 at 3 s: constant velocity {cv:.2f} m, history + command {history_only:.2f} m, "
        f"+ CAM_FRONT 64x64 {with_image:.2f} m ({100 * (1 - with_image / history_only):.0f}% below history-only)")


if __name__ == "__main__":
  main()
