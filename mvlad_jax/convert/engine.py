"""The one Hugging Face <-> ours conversion engine: a plan of tensor steps from mapping tables, then a streaming loop.

A converter (llada.py, siglip.py, llada_v.py) checks its folder or checkpoint, derives the config, and lists its
mapping tables (mapping.Table, each with its layer count); the engine does the rest, the same way for every kind:

- ``plan``: one ``Step`` per HF tensor (HF key, our path, layer of a stacked parameter, transform, our shape), every
  shape checked against the HF header or our model before anything is written.
- ``import_folder``: reads HF tensors one at a time into a reused scratch array (safetensors_io: positioned reads),
  transforms each into a second scratch array and writes it straight into its place in our checkpoint's parts
  (checkpoint.StateWriter), one layer of a stacked parameter at a time; a tensor whose bytes do not change is copied
  file to file. The working set is two arrays the size of the largest HF tensor, whatever the checkpoint size; reads,
  transposes and writes overlap on two threads (convert.pipeline).
- ``export_checkpoint``: reads our arrays one layer at a time (LoRA merged per layer), transforms them back and
  streams them into safetensors shards of at most ``max_shard_bytes`` (default ``DEFAULT_SHARD_BYTES``), with an
  index when there is more than one shard.

Extra (action) rows that HF stores appended to another tensor's rows (mapping.EXTRA_ROWS) are a step's ``extra``
parameter. Tensors our model does not hold are carried byte for byte in ``PASSTHROUGH_FILE`` inside our checkpoint.
Output folders appear only when complete (fileio.atomic_directory): a failure, a kill or a full disk leaves none.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from pathlib import Path
from typing import Any, Callable

import numpy as np
from tqdm import tqdm

from mvlad_jax import checkpoint
from mvlad_jax.config import Config
from mvlad_jax.convert import safetensors_io
from mvlad_jax.convert.mapping import TRANSFORMS, Table, Transform, llada_params
from mvlad_jax.convert.pipeline import Job, Scratch, run_jobs
from mvlad_jax.convert.safetensors_io import (Spec, TensorInfo, Writer, as_values, bits, cast, dtype_name,
                                              group_by_size, phase, read_header, read_tensor)
from mvlad_jax.errors import CheckpointError
from mvlad_jax.fileio import atomic_directory, atomic_write_json

DEFAULT_SHARD_BYTES = 5 * 1024 ** 3
INDEX_FILE = "model.safetensors.index.json"
SINGLE_FILE = "model.safetensors"
PASSTHROUGH_FILE = "hf_passthrough.safetensors"
SAFETENSORS_DTYPES = {"BF16": "bfloat16", "F32": "float32", "F16": "float16"}


# ---------------------------------------------------------------------------------------------------- reading HF
def hf_folder(hf_dir: str | Path) -> Path:
  hf_dir = Path(hf_dir)
  if not hf_dir.is_dir():
    raise CheckpointError(f"Hugging Face folder not found: {hf_dir}")
  return hf_dir


def weight_files(hf_dir: Path) -> dict[str, Path]:
  """HF key -> the safetensors file that holds it (from the index, or the single file)."""
  index_path = hf_dir / INDEX_FILE
  if index_path.is_file():
    try:
      weight_map = json.loads(index_path.read_text())["weight_map"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
      raise CheckpointError(f"{index_path}: malformed index ({type(e).__name__}: {e})") from None
    if not isinstance(weight_map, dict):
      raise CheckpointError(f"{index_path}: weight_map is not an object")
    files = {}
    for key, name in weight_map.items():
      path = hf_dir / str(name)
      if Path(str(name)).name != str(name) or not path.is_file():
        raise CheckpointError(f"{index_path}: {key!r} is in {name!r}, which is missing from {hf_dir}")
      files[key] = path
    return files
  single = hf_dir / SINGLE_FILE
  if single.is_file():
    return {key: single for key in read_header(single)}
  raise CheckpointError(f"{hf_dir}: no {INDEX_FILE} or {SINGLE_FILE}")


def tensor_table(hf_dir: Path) -> dict[str, TensorInfo]:
  """Every key's file, shape and dtype; the index and the files' headers must agree."""
  hf_dir = hf_folder(hf_dir)
  files = weight_files(hf_dir)
  headers: dict[Path, dict[str, TensorInfo]] = {}
  table = {}
  for key, path in files.items():
    if path not in headers:
      headers[path] = read_header(path)
    if key not in headers[path]:
      raise CheckpointError(f"{path}: key {key!r} named by {INDEX_FILE} is not in this file")
    table[key] = headers[path][key]
  for path, header in headers.items():
    stray = sorted(set(header) - set(files))
    if stray:
      raise CheckpointError(f"{path}: key {stray[0]!r} is not listed in {INDEX_FILE}")
  return table


def key_order(key: str) -> tuple:
  """Sorts "layers.10" after "layers.9"."""
  return tuple((0, int(p), "") if p.isdigit() else (1, 0, p) for p in key.split("."))


def check_keys(tensors: dict[str, TensorInfo], expected: set[str], where: str, known: set[str] = frozenset(),
               note: str = "") -> None:
  """Every ``expected`` key is present and every present key is expected or ``known`` (carried, optional)."""
  missing = sorted(expected - set(tensors), key=key_order)
  if missing:
    raise CheckpointError(f"{where}: missing tensor {missing[0]!r} ({len(missing)} missing{note})")
  unexpected = sorted(set(tensors) - expected - set(known), key=key_order)
  if unexpected:
    raise CheckpointError(f"{where}: unexpected tensor {unexpected[0]!r} ({len(unexpected)} unexpected{note})")


def check_dtypes(tensors: dict[str, TensorInfo], keys, want: str, source: str = "config.json") -> None:
  for key in sorted(keys, key=key_order):
    if SAFETENSORS_DTYPES.get(tensors[key].dtype) != want:
      raise CheckpointError(f"{tensors[key].file.name}: tensor {key!r} has dtype {tensors[key].dtype}, {source} "
                            f"says {want}")


# ---------------------------------------------------------------------------------------------------- the plan
@dataclasses.dataclass(frozen=True)
class Step:
  """One HF tensor <-> our parameter ``path`` (its ``layer`` when stacked), and the ``extra`` parameter that holds
  the HF rows past ours (extra vocabulary rows), if any."""

  key: str
  path: str
  layer: int | None
  transform: Transform
  shape: tuple[int, ...]  # our (per-layer) shape
  extra: str | None = None
  extra_shape: tuple[int, ...] = ()

  @property
  def hf_shape(self) -> tuple[int, ...]:
    shape = tuple(self.transform.hf_shape(self.shape))
    if self.extra is None:
      return shape
    return (shape[0] + self.transform.hf_shape(self.extra_shape)[0],) + shape[1:]


def abstract_params(config: Config, kind: str) -> dict[str, Any]:
  """Our parameters for ``config`` and checkpoint ``kind``: "/"-joined path -> ShapeDtypeStruct-like variable
  (a "llada" model's from mapping.llada_params, without jax; the others' from the abstract model)."""
  if kind == "llada":
    return llada_params(config.model, config.lora)
  from flax import nnx

  model = checkpoint.abstract_model(config, kind)
  return {"/".join(map(str, p)): v for p, v in nnx.to_flat_state(nnx.state(model, nnx.Param))}


def plan(tables: list[tuple[Table, int]], ours: dict[str, Any], where: str,
         tensors: dict[str, TensorInfo] | None = None, extra: dict[str, str] | None = None) -> list[Step]:
  """Every step of ``tables`` (each with its layer count); with ``tensors``, each HF shape is checked against its
  header. ``extra`` maps our path -> the parameter holding the HF rows past ours (mapping.EXTRA_ROWS)."""
  extra = extra or {}
  steps = []
  for table, num_layers in tables:
    for entry, layer, key in table.hf_keys(num_layers):
      path = f"{table.prefix}/{entry.ours}" if table.prefix else entry.ours
      if path not in ours:
        raise CheckpointError(f"mapping table {table.name!r}: {path!r} is not a parameter of the model")
      shape = tuple(ours[path].shape)[0 if layer is None else 1:]
      more = extra.get(path)
      step = Step(key, path, layer, TRANSFORMS[entry.transform], shape, more,
                  tuple(ours[more].shape) if more else ())
      if tensors is not None:
        if key not in tensors:
          raise CheckpointError(f"{where}: missing tensor {key!r} (table {table.name})")
        if tensors[key].shape != step.hf_shape:
          raise CheckpointError(f"{tensors[key].file.name}: tensor {key!r} has shape {tensors[key].shape}, "
                                f"config.json implies {step.hf_shape}")
      steps.append(step)
  return steps


def nbytes(info: TensorInfo) -> int:
  return info.end - info.begin


# ---------------------------------------------------------------------------------------------------- HF -> ours
@dataclasses.dataclass
class ImportPlan:
  """What ``import_folder`` writes: ``config`` (kind ``kind``), the ``steps`` from ``tensors``, parameters made
  here (``generated``: path -> fn(shape, dtype) -> array) and HF tensors carried through (``passthrough``: HF key
  -> its name in PASSTHROUGH_FILE)."""

  config: Config
  kind: str
  steps: list[Step]
  tensors: dict[str, TensorInfo]
  ours: dict[str, Any]
  generated: dict[str, Callable[[tuple[int, ...], np.dtype], np.ndarray]] = dataclasses.field(default_factory=dict)
  passthrough: dict[str, str] = dataclasses.field(default_factory=dict)


def import_folder(job: ImportPlan, out: str | Path, where: str, progress: bool = True) -> Config:
  """Writes ``job`` as our checkpoint at ``out`` (atomically), one tensor at a time; returns its config."""
  filled = {s.path for s in job.steps} | {s.extra for s in job.steps if s.extra} | set(job.generated)
  unfilled = sorted(set(job.ours) - filled)
  if unfilled:
    raise CheckpointError(f"{where}: the {job.kind} layout does not provide parameter {unfilled[0]!r}")
  specs = [(path, tuple(v.shape), v.dtype) for path, v in job.ours.items()]
  scratch = Scratch(max([nbytes(job.tensors[s.key]) for s in job.steps], default=0))
  with checkpoint.checkpoint_folder(out, job.config, job.kind) as tmp:
    with checkpoint.StateWriter(tmp / checkpoint.STATE_DIR, specs) as writer, \
         tqdm(total=len(job.steps), desc="hf-to-jax", unit="tensor", disable=not progress) as bar:
      run_jobs([import_job(step, job.tensors[step.key], job.ours, writer) for step in job.steps], scratch, bar)
      for path, make in job.generated.items():
        writer.write(path, make(tuple(job.ours[path].shape),
                                safetensors_io.numpy_dtype(dtype_name(job.ours[path].dtype))))
    if job.passthrough:  # byte for byte, renamed, file to file, into one safetensors file
      specs = [(new, job.tensors[key].shape, job.tensors[key].dtype) for key, new in job.passthrough.items()]
      with Writer([(tmp / PASSTHROUGH_FILE, specs)]) as writer:
        for key, new in job.passthrough.items():
          writer.copy(new, job.tensors[key])
  return job.config


def import_job(step: Step, info: TensorInfo, ours: dict[str, Any], writer: checkpoint.StateWriter) -> Job:
  """HF tensor ``info`` -> our parameter ``step.path`` (its layer) and, with ``step.extra``, the rows past ours
  (``ours``: our parameters' shapes and dtypes). Values move as their bits, cast only where the dtypes differ."""
  if step.transform.same_bytes and step.extra is None and info.dtype == dtype_name(ours[step.path].dtype):
    return Job(copy=functools.partial(writer.copy, step.path, info, step.layer))
  rows = step.transform.hf_shape(step.shape)[0] if step.extra else None

  def output(path, shape, part, layer=None):
    want, at = dtype_name(ours[path].dtype), phase(writer.offset(path, layer))

    def transform(value, buffer):
      out = step.transform.to_ours(value[part], shape, buffer(shape, value.dtype, at))
      return cast(out, want, info.dtype)

    return transform, functools.partial(writer.write, path, layer=layer)

  outputs = [output(step.path, step.shape, slice(rows), step.layer)]
  if step.extra:
    outputs.append(output(step.extra, step.extra_shape, slice(rows, None)))
  return Job(read=lambda buffer: read_tensor(info, buffer(info.shape, bits(info.dtype), phase(info.begin))),
             outputs=outputs)


# ---------------------------------------------------------------------------------------------------- ours -> HF
class Source:
  """Our checkpoint's arrays, read one (layer) at a time without loading the model; LoRA factors stored beside a
  kernel are merged into it per layer, as models.lora.Projection.merge does for the whole stack (fp32)."""

  def __init__(self, checkpoint_dir: Path, config: Config, kind: str):
    self.dir = Path(checkpoint_dir)
    self.config = config
    self.stored = checkpoint.open_state(self.dir / checkpoint.STATE_DIR)
    self.params = abstract_params(config, kind)
    checkpoint.check_tree_matches(self.stored, self.params, str(self.dir))
    carried = self.dir / PASSTHROUGH_FILE
    self.kept = read_header(carried) if carried.is_file() else {}  # HF tensors carried through, by HF key

  def info(self, path: str, layer: int | None = None) -> TensorInfo:
    if path not in self.stored:
      raise CheckpointError(f"{self.dir}: checkpoint has no parameter {path!r}")
    return self.stored[path] if layer is None else self.stored[path].layer(layer)

  def lora(self, path: str) -> tuple[str, str] | None:
    """The (lora_a, lora_b) paths stored beside kernel ``path``, or None."""
    base = path[:-len("kernel")]
    pair = (base + "lora_a", base + "lora_b")
    return pair if path.endswith("/kernel") and pair[0] in self.stored else None

  def read(self, path: str, layer: int | None = None, out: np.ndarray | None = None) -> np.ndarray:
    info = self.info(path, layer)
    value = read_tensor(info, out)
    pair = self.lora(path)
    if pair is None:
      return value
    a, b = (read_tensor(self.info(p, layer)).astype(np.float32) for p in pair)
    rank = a.shape[-1]
    delta = a.reshape(-1, rank) @ b.reshape(rank, -1)
    delta *= self.config.lora.alpha / rank
    delta += as_values(value, info.dtype).reshape(delta.shape)  # fp32: kernel + scale * (a @ b), in place
    return cast(delta.reshape(value.shape), info.dtype)


def export_folder(out: str | Path, specs: list[Spec], fill: Callable[[Writer], None], hf_config: dict,
                  max_shard_bytes: int = DEFAULT_SHARD_BYTES) -> None:
  """Writes ``out`` (atomically): safetensors shards of at most ``max_shard_bytes`` (``model.safetensors`` when one
  suffices, else ``model-0000i-of-0000n.safetensors`` + index) holding ``specs``, which ``fill(writer)`` writes
  (safetensors_io.Writer: by position, in any order), and config.json."""
  if max_shard_bytes <= 0:
    raise CheckpointError(f"the largest shard must be positive, not {max_shard_bytes} bytes")
  groups = group_by_size(specs, max_shard_bytes)
  names = ([f"model-{i + 1:05d}-of-{len(groups):05d}.safetensors" for i in range(len(groups))]
           if len(groups) > 1 else [SINGLE_FILE])
  try:
    with atomic_directory(out) as tmp:
      with Writer([(tmp / name, group) for name, group in zip(names, groups)], {"format": "pt"}) as writer:
        fill(writer)
      atomic_write_json(tmp / "config.json", hf_config)
      if len(groups) > 1:
        total = sum(math.prod(s[1]) * bits(dtype_name(s[2])).itemsize for s in specs)
        weight_map = {spec[0]: name for name, group in zip(names, groups) for spec in group}
        atomic_write_json(tmp / INDEX_FILE, {"metadata": {"total_size": total},
                                             "weight_map": dict(sorted(weight_map.items()))})
  except OSError as e:  # e.g. a full disk: one line, and atomic_directory has removed the temp folder
    raise CheckpointError(f"{out}: write failed ({e.strerror or e})") from None


def export_checkpoint(source: Source, out: str | Path, steps: list[Step], hf_config: dict, dtype: str,
                      max_shard_bytes: int = DEFAULT_SHARD_BYTES, progress: bool = True) -> None:
  """Writes ``steps`` from ``source`` (every tensor cast to ``dtype``) and the carried tensors as a HF folder."""
  dtype = dtype_name(dtype)
  kept = source.kept
  specs = [(step.key, step.hf_shape, dtype) for step in steps]
  specs += [(key, info.shape, info.dtype) for key, info in sorted(kept.items())]
  scratch = Scratch(max([nbytes(source.info(s.path, s.layer)) for s in steps] +
                         [nbytes(source.info(s.extra)) for s in steps if s.extra] + [0]))
  unused = sorted(set(source.stored) - {s.path for s in steps} - {s.extra for s in steps if s.extra}
                  - {p for s in steps for p in (source.lora(s.path) or ())})
  if unused:
    raise CheckpointError(f"{source.dir}: parameter {unused[0]!r} has no place in the Hugging Face layout")

  def fill(writer: Writer) -> None:
    jobs = [job for step in steps for job in export_jobs(source, step, dtype, writer)]
    jobs += [Job(copy=functools.partial(writer.copy, key, kept[key])) for key in sorted(kept)]
    with tqdm(total=len(jobs), desc="jax-to-hf", unit="tensor", disable=not progress) as bar:
      run_jobs(jobs, scratch, bar)

  export_folder(out, specs, fill, hf_config, max_shard_bytes)


def export_jobs(source: Source, step: Step, dtype: str, writer: Writer) -> list[Job]:
  """Our parameter ``step.path`` (its layer; LoRA merged) -> HF tensor ``step.key``, and the extra rows after it."""
  pieces = [(step.path, step.layer, step.shape, None if step.extra is None else 0)]
  if step.extra:
    pieces.append((step.extra, None, step.extra_shape, step.transform.hf_shape(step.shape)[0]))
  jobs = []
  for path, layer, shape, row in pieces:
    info = source.info(path, layer)
    if step.transform.same_bytes and source.lora(path) is None and info.dtype == dtype:
      jobs.append(Job(copy=functools.partial(writer.copy, step.key, info, row)))
      continue
    hf_shape = tuple(step.transform.hf_shape(shape))

    def read(buffer, path=path, layer=layer, info=info):
      return source.read(path, layer, buffer(info.shape, bits(info.dtype), phase(info.begin)))

    def to_hf(value, buffer, shape=shape, hf_shape=hf_shape, at=phase(writer.offset(step.key, row)), info=info):
      return cast(step.transform.to_hf(value, shape, buffer(hf_shape, value.dtype, at)), dtype, info.dtype)

    jobs.append(Job(read=read, outputs=[(to_hf, functools.partial(writer.write, step.key, row=row))]))
  return jobs
