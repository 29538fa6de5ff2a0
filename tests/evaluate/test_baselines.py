import numpy as np
from sklearn.linear_model import Ridge

from benchmarks import lightemma
from benchmarks.real_trajectories import RidgeBaseline, history_features
from mvlad_jax.evaluate import baselines


def test_constant_velocity_hand_case():
  past = np.array([[[-2.0, 0.0], [-1.0, 0.5], [0.0, 0.0]]])
  np.testing.assert_allclose(baselines.constant_velocity(past, 3)[0], [[1, -0.5], [2, -1.0], [3, -1.5]])


def test_ridge_matches_sklearn():
  rng = np.random.default_rng(0)
  x, y = rng.normal(size=(200, 7)) * [1, 2, 3, 4, 5, 6, 7], rng.normal(size=(200, 6, 2))
  ours = RidgeBaseline(alpha=3.0).fit(x, y).predict(x[:20])
  xs = (x - x.mean(0)) / (x.std(0) + 1e-8)
  ref = Ridge(alpha=3.0).fit(xs, y.reshape(200, -1)).predict(xs[:20]).reshape(20, 6, 2)
  np.testing.assert_allclose(ours, ref, atol=1e-8)


def test_real_trajectory_baseline_scale(shared_data):
  """The issue's figures for scale: constant velocity ~0.49 / 1.37 / 2.63 m at-t on 30 held-out scenes."""
  data = lightemma.load_lightemma(shared_data / "LightEMMA/results/gpt-4o/output")
  train, test = lightemma.scene_split(data, 30, seed=0)
  err_cv = np.linalg.norm(baselines.constant_velocity(test.past_positions) - test.future_positions, axis=-1).mean(0)
  ridge = RidgeBaseline(1.0).fit(history_features(train.past_positions, train.past_actions),
                                 train.future_positions)
  pred = ridge.predict(history_features(test.past_positions, test.past_actions))
  err_ridge = np.linalg.norm(pred - test.future_positions, axis=-1).mean(0)
  assert 1.5 < err_cv[5] < 4.0 and err_ridge[5] < err_cv[5]
