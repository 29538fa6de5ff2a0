"""`mvlad demo`: configs/tiny.py with the demo's budget (15 minutes on 2 CPU cores for everything).

Differences from tiny.py: a 100-scene world (tiny.py's 40 scenes are too few to learn what the images add), and,
for the budget, only CAM_FRONT feeds the model (16 vision tokens instead of 96; the
synthetic world's deciding cues, traffic lights, lead vehicles and crossing pedestrians, are ahead of the ego), and
the step counts of the embedding pre-training and of both stages, and one decoding step per action token. Stage 2
mixes in at most one nuScenes-QA question per keyframe so the drive samples keep most of the batch. Beyond the paper:
the ego state through the ego encoder, per-modality loss balance, soft action targets, and the vision warm-up with
the tower frozen after it. The demo runs this config as stage 1, then as stage 2 initialised from stage 1, and once
more without images (vision.enabled=False) for the vision-blind baseline.

Variants: `configs/demo.py` (the demo), `configs/demo.py:quick` (the world and step counts of `mvlad demo --quick`:
a smoke test of the plumbing) and `configs/demo.py:drive` (the closed-loop recipe, beyond the paper: displacement
codes, the route ahead as input, and in training past-motion dropout, route perturbation and more samples of the
keyframes constant velocity misses; it drives better in `mvlad drive` and plans worse open loop, docs/benchmarks.md
"Closed loop").
"""

import dataclasses
from pathlib import Path

from mvlad_jax import config as C
from mvlad_jax.errors import ConfigError


def get_config(arg: str = "") -> C.Config:
  if arg not in ("", "quick", "drive"):
    raise ConfigError(f"configs/demo.py: unknown variant {arg!r} (quick, drive)")
  base = C.config_from_file(Path(__file__).with_name("tiny.py"))
  config = dataclasses.replace(
      base, name="demo",
      vision=dataclasses.replace(base.vision, cameras=("CAM_FRONT",)),
      # embedding_scale="none": E's rows as trained, the setting every demo figure in docs/benchmarks.md was measured
      # with (the text_rows default, meant for a pre-trained backbone, has not been measured on the demo yet).
      action=dataclasses.replace(base.action, embed_steps=300, embedding_scale="none"),
      # 100 scenes (~40 s CPU to synthesise): from about 100 scenes on, a model can learn what the front camera
      # adds to the ego history (docs/benchmarks.md, "Synthetic world"); a separate cache folder from tiny.py's.
      # The ego state as numbers through the ego encoder (data.ego_state="embed", beyond the paper): the tiny
      # random-init backbone needs >1000 steps to learn to read BPE digits (docs/benchmarks.md, "Demo"); the
      # instruction is then the command (+ the QA question), 60 tokens instead of 136.
      data=dataclasses.replace(base.data, max_qa_per_keyframe=1, synth_scenes=100, ego_state="embed", ego_slots=4,
                               max_instruction_tokens=60),
      # per_modality: the action loss keeps its stage-1 weight in stage 2 (with "joint" it gets N_a / (N_a + R)
      # of each sample's weight and stage 2 cost the plan 21-26%; docs/benchmarks.md "Demo").
      # The vision warm-up (beyond the paper, mvlad_jax/train/vision_warmup.py): the random-init tower is first trained
      # 3000 steps as a regressor of the future from CAM_FRONT and the ego state, then kept frozen ("vision" is not
      # trainable; the projector and camera embedding are). Trained end to end from random init the tower's tokens
      # stayed noise and the model was 3% better than its blind twin; warmed up 1500 steps, 10% (9-13% over seeds
      # 0-2); 3000 steps, 16% (13-21% over seeds 0-4), and stage 2 keeps stage 1's plan on every seed
      # (docs/benchmarks.md "Demo", eighth and ninth rounds).
      train=dataclasses.replace(base.train, steps=300, warmup_steps=20, learning_rate=3e-3, checkpoint_every=1000,
                                log_every=5, tensorboard=False, loss_balance="per_modality", action_soft_tau=1.0,
                                vision_warmup_steps=3000,
                                trainable=tuple(g for g in base.train.trainable if g != "vision") + ("ego_encoder",)),
      # One action token per step (action_steps = N_a): each waypoint is decoded seeing the ones already fixed. The
      # proportional share (8 steps x 6 / 46 targets = 1 step) unmasks all six at once, independently, and measured
      # 3.98 m at 3 s against 3.48 m for the same weights (docs/benchmarks.md, "Demo").
      decode=dataclasses.replace(base.decode, steps=8, action_steps=6, batch_size=16),  # 6 = the default now (0)
  )
  if arg == "drive":  # the closed-loop recipe (docs/benchmarks.md "Closed loop", its last subsection: five seeds)
    # Displacement codes: a 64-code waypoint codebook has no code that steers sideways near the car (a perfect planner
    # speaking it drives at 56.8; displacement codes 97.0). Route perturbation: training futures bent back to the
    # route from a moved car. Oversampling: the move-off frames a stopped car must start from are among the hard ones;
    # two extra samples each (one: 49.8 +- 6.7 over seeds 0-4; two: 50.1 +- 3.8, above constant velocity on all five).
    # Soft targets at 0.25 m: the displacement codes lie 0.27 m apart, and at the demo's 1 m the true code kept 7% of
    # its own target (55.3 +- 2.2 over seeds 0-3, fewer red lights than the twin on each).
    config = dataclasses.replace(
        config, action=dataclasses.replace(config.action, mode="displacement"),
        data=dataclasses.replace(config.data, route_input=True, ego_history_dropout=0.5, route_perturbation=0.5,
                                 oversample_hard=2),
        train=dataclasses.replace(config.train, action_soft_tau=0.25))
  if arg == "quick":  # the world and step counts of `mvlad demo --quick` (mvlad_jax/demo.py)
    from mvlad_jax.demo import QUICK, QUICK_SCENES

    config = dataclasses.replace(
        config, data=dataclasses.replace(config.data, synth_scenes=QUICK_SCENES),
        action=dataclasses.replace(config.action, embed_steps=QUICK.embed_steps),
        train=dataclasses.replace(config.train, steps=QUICK.stage1_steps,
                                  vision_warmup_steps=QUICK.vision_warmup_steps))
  return config
