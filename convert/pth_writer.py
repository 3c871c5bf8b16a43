"""Write a state dict in the ``torch.save`` zip format without importing torch (the reader's counterpart).

The file is what ``torch.save({"model": state_dict, "args": Namespace(...), "epoch": n}, path)`` writes for CPU
tensors: ``<root>/data.pkl`` (pickle protocol 2; every tensor a ``torch._utils._rebuild_tensor_v2`` call on a
persistent storage id ``("storage", torch.<Type>Storage, key, "cpu", numel)``), one stored record
``<root>/data/<key>`` per tensor (little-endian, C order), ``<root>/byteorder`` and ``<root>/version``. The official
``torch.load`` reads it (``weights_only`` needs ``argparse.Namespace`` among its safe globals, as for the released
checkpoints), and so does :func:`ttsa3r_convert.pth_reader.read_checkpoint`.
"""

from __future__ import annotations

import os
import pickle
import struct
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

# numpy dtype -> the legacy storage class torch.save names for it
_STORAGE_TYPES = {
    np.dtype(np.float32): "FloatStorage",
    np.dtype(np.float64): "DoubleStorage",
    np.dtype(np.float16): "HalfStorage",
    np.dtype(np.int64): "LongStorage",
    np.dtype(np.int32): "IntStorage",
    np.dtype(np.int16): "ShortStorage",
    np.dtype(np.int8): "CharStorage",
    np.dtype(np.uint8): "ByteStorage",
    np.dtype(np.bool_): "BoolStorage",
}


class _Pickle:
    """A protocol-2 opcode writer for the few kinds of object a checkpoint holds."""

    def __init__(self):
        self.out = bytearray(pickle.PROTO + b"\x02")

    def op(self, code: bytes, arg: bytes = b"") -> None:
        self.out += code + arg

    def global_(self, module: str, name: str) -> None:
        self.op(pickle.GLOBAL, f"{module}\n{name}\n".encode())

    def obj(self, value) -> None:
        if value is None:
            self.op(pickle.NONE)
        elif isinstance(value, bool):
            self.op(pickle.NEWTRUE if value else pickle.NEWFALSE)
        elif isinstance(value, int):
            if -(1 << 31) <= value < (1 << 31):
                self.op(pickle.BININT, struct.pack("<i", value))
            else:
                raw = value.to_bytes((value.bit_length() + 8) // 8, "little", signed=True)
                self.op(pickle.LONG1, bytes([len(raw)]) + raw)
        elif isinstance(value, float):
            self.op(pickle.BINFLOAT, struct.pack(">d", value))
        elif isinstance(value, str):
            raw = value.encode("utf-8")
            self.op(pickle.BINUNICODE, struct.pack("<I", len(raw)) + raw)
        elif isinstance(value, tuple):
            self.op(pickle.MARK)
            for item in value:
                self.obj(item)
            self.op(pickle.TUPLE)
        else:
            raise TypeError(f"cannot write a {type(value).__name__} into a checkpoint pickle")

    def ordered_dict(self) -> None:
        self.global_("collections", "OrderedDict")
        self.op(pickle.EMPTY_TUPLE)
        self.op(pickle.REDUCE)

    def tensor(self, key: str, array: np.ndarray) -> None:
        self.global_("torch._utils", "_rebuild_tensor_v2")
        self.op(pickle.MARK)
        self.op(pickle.MARK)
        self.obj("storage")
        self.global_("torch", _STORAGE_TYPES[array.dtype])
        self.obj(key)
        self.obj("cpu")
        self.obj(int(array.size))
        self.op(pickle.TUPLE)
        self.op(pickle.BINPERSID)
        self.obj(0)  # storage offset
        self.obj(tuple(int(n) for n in array.shape))
        self.obj(tuple(int(s) // array.itemsize for s in array.strides) if array.size else (1,) * array.ndim)
        self.obj(False)  # requires_grad
        self.ordered_dict()  # backward hooks
        self.op(pickle.TUPLE)
        self.op(pickle.REDUCE)


def write_checkpoint(
    path: str | os.PathLike,
    state_dict: Mapping[str, np.ndarray],
    model: str,
    exp_name: str = "ttsa3r_jax",
    epoch: int = 0,
    seed: int = 0,
) -> None:
    """Write ``{"model": state_dict, "args": Namespace(model=..., exp_name=..., seed=...), "epoch": epoch}``
    (the layout of the released CUT3R checkpoints) to ``path``; the tensors are stored C-contiguous."""
    arrays = {}
    for key, value in state_dict.items():
        arr = np.ascontiguousarray(value)
        if arr.dtype.newbyteorder("=") not in _STORAGE_TYPES:
            raise TypeError(f"{key}: dtype {arr.dtype} has no torch storage type")
        arrays[key] = arr.astype(arr.dtype.newbyteorder("<"), copy=False)
    p = _Pickle()
    p.op(pickle.EMPTY_DICT)
    p.op(pickle.MARK)
    p.obj("model")
    p.ordered_dict()
    records = {}
    p.op(pickle.MARK)
    for i, (key, arr) in enumerate(arrays.items()):
        records[str(i)] = arr
        p.obj(key)
        p.tensor(str(i), arr)
    p.op(pickle.SETITEMS)
    p.obj("args")
    p.global_("argparse", "Namespace")
    p.op(pickle.EMPTY_TUPLE)
    p.op(pickle.NEWOBJ)
    p.op(pickle.EMPTY_DICT)
    p.op(pickle.MARK)
    for name, value in (("model", model), ("exp_name", exp_name), ("seed", int(seed))):
        p.obj(name)
        p.obj(value)
    p.op(pickle.SETITEMS)
    p.op(pickle.BUILD)
    p.obj("epoch")
    p.obj(int(epoch))
    p.op(pickle.SETITEMS)
    p.op(pickle.STOP)

    path = Path(path)
    root = path.stem
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
            zf.writestr(f"{root}/data.pkl", bytes(p.out))
            zf.writestr(f"{root}/byteorder", "little")
            for key, arr in records.items():
                zf.writestr(f"{root}/data/{key}", arr.tobytes())
            zf.writestr(f"{root}/version", "3\n")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
