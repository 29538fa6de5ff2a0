"""The synthetic world: scenes in the real nuScenes format (tables, cameras, lidar, map, Nu-X text, QA), and the
cache of a config's world with its prepared splits, tokenizer and codebook.

Modules, each used from outside this package only through the names exported here:
  road.py      route geometry (curvature segments), lanes, junctions, crosswalks;
  drive.py     the ego driver (kinematic bicycle, pure pursuit, IDM) and the simulation constants;
  world.py     scenarios: a theme whose cause is visible before the ego reacts, and the traffic;
  cameras.py   the nuScenes sensor rig (six cameras, the top lidar);
  render.py    camera images by projection and the painter's algorithm;
  text.py      narration, reasoning and QA from the scene's facts;
  tables.py    the 13 nuScenes tables, lidar files and the map;
  generate.py  ``synthesize`` (the world on disk) and `mvlad data synth`;
  setup_data.py  ``ensure_data``: a config's world, prepared splits, tokenizer and codebook in the cache folder.
"""

from mvlad_jax.data.synth import road, tables
from mvlad_jax.data.synth.cameras import FULL_WIDTH, Camera, image_size, rig, yaw_quaternion
from mvlad_jax.data.synth.drive import (EGO_FRONT, EGO_SIZE, KEYFRAME_STEPS, MAX_STEER, SIM_DT, STEER_RATE, WHEELBASE,
                                        DriverParams, EgoPath, Track)
from mvlad_jax.data.synth.generate import (FACTS_FILE, GENERATOR_VERSION, TABLES, add_arguments_synth, main_synth,
                                           synthesize)
from mvlad_jax.data.synth.render import GRASS, GREEN, RED, ground_quads, prepare_cuboids, render, scene_cuboids
from mvlad_jax.data.synth.setup_data import cache_root, ensure_data, synth_folder
from mvlad_jax.data.synth.world import Scene, build_scene
