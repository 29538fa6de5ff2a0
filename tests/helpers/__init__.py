"""The tests' shared helpers, importable as ``tests.helpers.*`` from the tests, their child processes and the
benchmarks (the repository root is on sys.path: pyproject.toml's pytest ``pythonpath``, and each benchmark's own
``sys.path`` entry).

  train             tiny_config (configs/tiny.py + fast overrides), make_batch, SyntheticBatches
  hf                tiny Hugging Face LLaDA folders written with transformers, and their PyTorch reference
  llama             a random transformers Llama with LLaDA's shapes and the weight copy into our LLaDA
  nuscenes          tiny nuScenes-format datasets written table by table (scenes, keyframes, agents, images)
  nuscenes_gt       ground-truth futures and a planner's predictions from the real v1.0-mini tables (shared data)
  reference_decode  a NumPy transcription of the paper's decoding policies, the decoder tests' reference
  tokenizer         the driving-text corpus the tiny tokenizer is trained on
"""
