"""The conversion mapping, as data: our parameter paths <-> Hugging Face keys, read by both directions.

A ``Table`` is one component of a checkpoint layout (the LLaDA backbone here; the SigLIP tower and LLaDA-V projector
are in siglip.py). Each ``Entry`` says:

  ours       our nnx state path, "/"-joined, relative to the table's ``prefix`` (e.g. "layers/q_proj/kernel");
  hf         the HF key; "{layer}" marks a per-layer key whose tensors stack on our leading "layers" axis;
  transform  the name of a reversible ``Transform`` in TRANSFORMS (HF array <-> our array, given the target shape).

TRANSFORMS is closed: every array layout any table uses is listed here, none is added at import time. A layout is a
list of tables (``LAYOUTS[name]``), recognised by its first table's ``detect`` key. mvlad_jax.convert.engine reads
and writes a list of tables one tensor at a time.
"""

from __future__ import annotations

import dataclasses
import math
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterator, NamedTuple

import numpy as np

LAYER = "{layer}"
_BLOCK = 256  # rows/columns per tile of a 2-D transpose: a tile pair stays in cache (3-5x np.ascontiguousarray(w.T))
_PARALLEL_BYTES = 4 * 1024 ** 2  # a transpose this large is split between two threads
_helper: list[ThreadPoolExecutor] = []  # the second thread, started at the first large transpose


def _as_bits(a: np.ndarray) -> np.ndarray:
  """``a`` viewed as unsigned integers of its item size: numpy copies those in plain loops that release the GIL
  (a custom dtype such as ml_dtypes.bfloat16 may not), and a transpose only moves bits."""
  return a.view(f"u{a.itemsize}") if a.itemsize in (1, 2, 4, 8) else a


def _tiles(w: np.ndarray, out: np.ndarray, begin: int, end: int) -> None:
  """out[begin:end] = w[:, begin:end].T, tile by tile."""
  for j in range(begin, end, _BLOCK):
    stop = min(j + _BLOCK, end)
    for i in range(0, w.shape[0], _BLOCK):
      out[j:stop, i:i + _BLOCK] = w[i:i + _BLOCK, j:stop].T


def transpose(w: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
  """``w.T`` of a 2-D array as a C-contiguous array (into ``out`` when given), copied tile by tile; a large one in
  two halves of ``out``'s rows at once, on this thread and a helper thread."""
  rows, cols = w.shape
  out = np.empty((cols, rows), w.dtype) if out is None else out
  src, dst = _as_bits(w), _as_bits(out)
  half = cols // 2 // _BLOCK * _BLOCK
  if w.nbytes < _PARALLEL_BYTES or half == 0:
    _tiles(src, dst, 0, cols)
    return out
  if not _helper:
    _helper.append(ThreadPoolExecutor(1, thread_name_prefix="mvlad-transpose"))
  first = _helper[0].submit(_tiles, src, dst, 0, half)
  _tiles(src, dst, half, cols)
  first.result()
  return out


@dataclasses.dataclass(frozen=True)
class Transform:
  """A reversible array transform, given our (per-layer) shape.

  hf_shape(our_shape) is the HF tensor shape we expect; to_ours(hf_array, our_shape, out) and to_hf(our_array,
  our_shape, out) convert, into ``out`` (a C-contiguous scratch array of the result's size and dtype) or a fresh
  array when it is None, or return the input itself when no data moves; to_hf(to_ours(w)) == w exactly (pure data
  movement, no arithmetic).
  """

  hf_shape: Callable[[tuple[int, ...]], tuple[int, ...]]
  to_ours: Callable[[np.ndarray, tuple[int, ...], np.ndarray | None], np.ndarray]
  to_hf: Callable[[np.ndarray, tuple[int, ...], np.ndarray | None], np.ndarray]
  same_bytes: bool = False  # both layouts hold the same bytes (only the shape differs): copied file to file


def linear(num_in_dims: int) -> Transform:
  """torch nn.Linear weight [out, in] <-> our kernel [*in_dims, *out_dims] with ``num_in_dims`` input dims."""

  def hf_shape(shape):
    return (math.prod(shape[num_in_dims:]), math.prod(shape[:num_in_dims]))

  def to_ours(w, shape, out=None):
    return transpose(w, None if out is None else out.reshape(w.shape[::-1])).reshape(shape)

  def to_hf(w, shape, out=None):
    flat = w.reshape(hf_shape(shape)[::-1])
    return transpose(flat, None if out is None else out.reshape(flat.shape[::-1]))

  return Transform(hf_shape=hf_shape, to_ours=to_ours, to_hf=to_hf)


SAME = Transform(hf_shape=tuple, to_ours=lambda w, shape, out=None: np.ascontiguousarray(w).reshape(shape),
                 to_hf=lambda w, shape, out=None: np.ascontiguousarray(w), same_bytes=True)

# torch Conv2d weight [out, channels, patch, patch] <-> our patch kernel [patch, patch, channels, out].
CONV_HWIO = Transform(
    hf_shape=lambda shape: (shape[3], shape[2], shape[0], shape[1]),
    to_ours=lambda w, shape, out=None: np.ascontiguousarray(w.transpose(2, 3, 1, 0)),
    to_hf=lambda w, shape, out=None: np.ascontiguousarray(w.transpose(3, 2, 0, 1)))

TRANSFORMS: dict[str, Transform] = {"linear": linear(1), "linear_in2": linear(2), "same": SAME,
                                    "conv_hwio": CONV_HWIO}


@dataclasses.dataclass(frozen=True)
class Entry:
  ours: str
  hf: str
  transform: str = "linear"

  @property
  def per_layer(self) -> bool:
    return LAYER in self.hf

  def hf_key(self, layer: int | None = None) -> str:
    return self.hf.replace(LAYER, str(layer)) if self.per_layer else self.hf


@dataclasses.dataclass(frozen=True)
class Table:
  """One component of a layout. ``prefix`` is prepended to every ``ours`` path ("" = the model root)."""

  name: str
  detect: str  # an HF key whose presence identifies this table
  entries: tuple[Entry, ...]
  prefix: str = ""

  def hf_keys(self, num_layers: int) -> Iterator[tuple[Entry, int | None, str]]:
    """Every (entry, layer or None, HF key) this table expects for a model of ``num_layers`` layers."""
    for entry in self.entries:
      if entry.per_layer:
        for layer in range(num_layers):
          yield entry, layer, entry.hf_key(layer)
      else:
        yield entry, None, entry.hf_key()


def _backbone(embed: str, block: str, names: dict[str, str], final_norm: str, head: str, name: str) -> Table:
  entries = [Entry("text_embed", embed, "same")]
  def transform(ours: str) -> str:
    if ours.endswith("scale"):
      return "same"
    return "linear_in2" if ours == "layers/attn_out/kernel" else "linear"  # attn_out kernel [heads, head_dim, d]

  entries += [Entry(ours, f"{block}.{hf}", transform(ours)) for ours, hf in names.items()]
  entries += [Entry("final_norm/scale", final_norm, "same"), Entry("lm_head", head, "linear")]
  return Table(name=name, detect=embed, entries=tuple(entries))


# The original LLaDA layout (GSAI-ML/LLaDA-8B-Instruct: model.transformer.blocks.*).
LLADA_BACKBONE = _backbone(
    "model.transformer.wte.weight", "model.transformer.blocks.{layer}",
    {
        "layers/attn_norm/scale": "attn_norm.weight",
        "layers/q_proj/kernel": "q_proj.weight",
        "layers/k_proj/kernel": "k_proj.weight",
        "layers/v_proj/kernel": "v_proj.weight",
        "layers/attn_out/kernel": "attn_out.weight",
        "layers/ff_norm/scale": "ff_norm.weight",
        "layers/ff_proj/kernel": "ff_proj.weight",
        "layers/up_proj/kernel": "up_proj.weight",
        "layers/ff_out/kernel": "ff_out.weight",
    },
    "model.transformer.ln_f.weight", "model.transformer.ff_out.weight", "llada")

# LLaDA-V's llama-style renaming of the same weights (model.layers.*); also what LlamaForCausalLM saves.
LLAMA_BACKBONE = _backbone(
    "model.embed_tokens.weight", "model.layers.{layer}",
    {
        "layers/attn_norm/scale": "input_layernorm.weight",
        "layers/q_proj/kernel": "self_attn.q_proj.weight",
        "layers/k_proj/kernel": "self_attn.k_proj.weight",
        "layers/v_proj/kernel": "self_attn.v_proj.weight",
        "layers/attn_out/kernel": "self_attn.o_proj.weight",
        "layers/ff_norm/scale": "post_attention_layernorm.weight",
        "layers/ff_proj/kernel": "mlp.gate_proj.weight",
        "layers/up_proj/kernel": "mlp.up_proj.weight",
        "layers/ff_out/kernel": "mlp.down_proj.weight",
    },
    "model.norm.weight", "lm_head.weight", "llama")

# layout name -> its component tables. llada.jax_to_hf writes the "llada" layout (loadable by LLaDA's own code).
LAYOUTS: dict[str, tuple[Table, ...]] = {"llada": (LLADA_BACKBONE,), "llama": (LLAMA_BACKBONE,)}

# Our parameters that hold extra (action) rows HF stores appended to another tensor's rows (HF axis 0).
EXTRA_ROWS = {"text_embed": "extra_embed", "lm_head": "extra_head"}


class Param(NamedTuple):
  shape: tuple[int, ...]
  dtype: str  # numpy's name, e.g. "bfloat16"


def llada_params(model, lora) -> dict[str, Param]:
  """Every parameter of models.llada.LLaDA(model, lora) (a LLaDAConfig and a LoRAConfig), "/"-joined path -> Param,
  as the model builds them (tests/convert/test_param_table.py checks it against nnx.eval_shape) but without jax:
  `mvlad convert` of a "llada" checkpoint never imports it (~1 CPU second at start-up)."""
  d, h, kv, m, n, base = (model.d_model, model.num_heads, model.num_kv_heads, model.mlp_hidden_size,
                          model.num_layers, model.param_dtype)
  hd = d // h
  out = {"text_embed": Param((model.vocab_size, d), base), "final_norm/scale": Param((d,), base),
         "lm_head": Param((d, model.vocab_size), base), "layers/attn_norm/scale": Param((n, d), base),
         "layers/ff_norm/scale": Param((n, d), base)}
  if model.extra_vocab_size:  # the action rows train in fp32
    out["extra_embed"] = Param((model.extra_vocab_size, d), "float32")
    out["extra_head"] = Param((d, model.extra_vocab_size), "float32")
  for name, ins, outs in (("q_proj", (d,), (h, hd)), ("k_proj", (d,), (kv, hd)), ("v_proj", (d,), (kv, hd)),
                          ("attn_out", (h, hd), (d,)), ("ff_proj", (d,), (m,)), ("up_proj", (d,), (m,)),
                          ("ff_out", (m,), (d,))):
    out[f"layers/{name}/kernel"] = Param((n, *ins, *outs), base)
    if lora.enabled and name in lora.targets:
      out[f"layers/{name}/lora_a"] = Param((n, *ins, lora.rank), lora.dtype)
      out[f"layers/{name}/lora_b"] = Param((n, lora.rank, *outs), lora.dtype)
  return dict(sorted(out.items()))


def detect_layout(keys: set[str]) -> str | None:
  """The layout whose first table's ``detect`` key is among ``keys``, or None."""
  for name, tables in LAYOUTS.items():
    if tables and tables[0].detect in keys:
      return name
  return None
