"""Large reads and writes take O_DIRECT for their aligned middle (safetensors_io._transfer) when the array sits at
its file position's in-page offset; the bytes are the same as through the page cache, whichever way each piece went."""

import numpy as np

from mvlad_jax.convert import safetensors_io as sio
from mvlad_jax.convert.pipeline import Scratch


def test_direct_and_page_cache_io_give_the_same_bytes(tmp_path, monkeypatch):
  data = np.random.default_rng(0).integers(0, 2 ** 16, 3 * 1024 ** 2 // 2 + 7, dtype=np.uint16)  # not 4 KiB whole
  specs = [("small", (3,), "BF16"), ("big", data.shape, "BF16")]  # "big" starts mid-page
  used = []
  pieces = sio._pieces
  monkeypatch.setattr(sio, "_pieces", lambda *a: used.extend(p[2] for p in pieces(*a)) or pieces(*a))
  scratch = Scratch(data.nbytes)

  def write(path):
    with sio.Writer([(path, specs)]) as writer:
      writer.write("small", data[:3])
      placed = scratch.array(0, data.shape, data.dtype, sio.phase(writer.offset("big")))
      placed[...] = data
      writer.write("big", placed)
    return sio.read_header(path)["big"]

  info = write(tmp_path / "direct.safetensors")
  assert any(used) and sio.phase(info.begin) != 0  # the middle went direct, the ends did not
  placed = scratch.array(1, data.shape, data.dtype, sio.phase(info.begin))
  np.testing.assert_array_equal(sio.read_tensor(info, placed), data)
  np.testing.assert_array_equal(sio.read_tensor(info, np.empty(data.shape, np.uint16)), data)  # other phase

  monkeypatch.setattr(sio, "open_direct", lambda *a: None)  # a file system without O_DIRECT
  used.clear()
  write(tmp_path / "cached.safetensors")
  assert not any(used)
  assert (tmp_path / "direct.safetensors").read_bytes() == (tmp_path / "cached.safetensors").read_bytes()
