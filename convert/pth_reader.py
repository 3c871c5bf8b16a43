"""Read PyTorch ``torch.save`` checkpoints (zip format) into numpy arrays without importing torch.

The pickle inside the archive is replayed by a restricted unpickler: tensors are rebuilt as numpy arrays
from the raw storage records, a few harmless containers are rebuilt for real, and every other class or
function becomes an inert :class:`PickledObject` that only stores the data it was given. Nothing named
in the file is imported or executed; globals from system modules (``os``, ``builtins.eval``, ...) are refused.

Memory: the file is memory-mapped and every tensor of the state dict is a read-only view of its stored record
(``torch.save`` writes records uncompressed), checked against its storage's size before any byte is touched;
a compressed record is inflated only up to the size its storage declares. :func:`release_pages` lets a consumer
drop a tensor's pages once it has copied it, so conversion holds one copy of the weights.
"""
from __future__ import annotations

import _compat_pickle
import argparse
import builtins
import collections
import dataclasses
import io
import mmap
import os
import pickle
import struct
import sys
import zipfile
import zlib

import ml_dtypes
import numpy as np

from convert.errors import CheckpointError

__all__ = ["Checkpoint", "CheckpointError", "PickledObject", "read_checkpoint", "release_pages"]

# torch storage class name -> element dtype of its raw record.
_STORAGE_DTYPES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "BFloat16Storage": ml_dtypes.bfloat16, "LongStorage": np.int64, "IntStorage": np.int32,
    "ShortStorage": np.int16, "CharStorage": np.int8, "ByteStorage": np.uint8, "BoolStorage": np.bool_,
    "ComplexFloatStorage": np.complex64, "ComplexDoubleStorage": np.complex128, "UntypedStorage": np.uint8,
}
# Data constructors that protocol-2 pickles use for sets, bytes, complex numbers and the like.
_SAFE_BUILTINS = {"set", "frozenset", "bytearray", "bytes", "complex", "slice", "range",
                  "int", "float", "str", "bool", "tuple", "list", "dict"}
# Top-level modules whose globals never belong in a checkpoint; naming one is treated as an attack.
_DENIED_MODULES = {"builtins", "os", "posix", "nt", "subprocess", "sys", "shutil", "importlib", "runpy",
                   "pickle", "_pickle", "marshal", "types", "code", "codeop", "ctypes", "socket", "pty",
                   "webbrowser", "io", "_io", "operator", "functools", "inspect", "pdb", "timeit",
                   "multiprocessing", "signal", "platform", "tempfile", "pathlib", "shlex", "asyncio"}


@dataclasses.dataclass
class Checkpoint:
    """Contents of a checkpoint: weights by key, the ``args.model`` constructor string, other entries."""

    state_dict: dict[str, np.ndarray]
    model_config: str | None
    extras: dict


class PickledObject:
    """Inert stand-in for an untrusted class or function: records what the pickle passed to it, runs nothing."""

    module = ""
    name = ""

    def __new__(cls, *args, **kwargs):
        obj = object.__new__(cls)
        obj.args, obj.kwargs, obj.state, obj.items, obj.list = args, kwargs, None, {}, []
        return obj

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        self.state = state

    def __setitem__(self, key, value):
        self.items[key] = value

    def append(self, value):
        self.list.append(value)

    def extend(self, values):
        self.list.extend(values)

    def __repr__(self):
        return f"PickledObject({self.module}.{self.name}, args={self.args!r:.60}, state={self.state!r:.60})"


@dataclasses.dataclass(frozen=True)
class _StorageType:
    """Marker for a torch storage class named in the pickle (not callable on purpose)."""

    name: str
    dtype: np.dtype


@dataclasses.dataclass
class _Storage:
    """One storage record: a byte buffer (a memory-mapped view of a stored record, or a bounded inflated copy)
    plus how to interpret it."""

    raw: object  # buffer of at least numel * itemsize bytes
    dtype: np.dtype
    numel: int
    swap: bool  # stored byte order differs from this machine's

    def array(self, dtype=None) -> np.ndarray:
        return np.frombuffer(self.raw, dtype=dtype or self.dtype, count=self.numel)


@dataclasses.dataclass
class _TensorView:
    """A tensor as the pickle declared it (storage, offset, size, stride); checked and viewed by :meth:`resolve`."""

    storage: object
    offset: object
    size: object
    stride: object

    def resolve(self, what: str) -> np.ndarray:
        """Check the view's byte extent against its storage before touching any data, then return it: a read-only
        view of the memory-mapped record (no copy) unless the byte order must be swapped."""
        if not isinstance(self.storage, _Storage):
            raise CheckpointError(f"{what}: tensor rebuilt from a non-storage object {self.storage!r:.80}")
        storage = self.storage
        (offset,) = _as_int_tuple(self.offset, f"{what}: storage offset")
        size, stride = _as_int_tuple(self.size, f"{what}: sizes"), _as_int_tuple(self.stride, f"{what}: strides")
        if len(size) != len(stride):
            raise CheckpointError(f"{what}: tensor has {len(size)} sizes but {len(stride)} strides")
        if 0 in size:
            return np.zeros(size, dtype=storage.dtype)
        if any(s == 0 and n > 1 for n, s in zip(size, stride)):
            raise CheckpointError(f"{what}: zero stride (a broadcast view); checkpoint weights are never broadcast")
        extent = offset + sum((n - 1) * s for n, s in zip(size, stride)) + 1
        if extent > storage.numel:
            raise CheckpointError(f"{what}: tensor view needs {extent} elements but its storage holds "
                                  f"{storage.numel}")
        flat = storage.array()
        view = np.lib.stride_tricks.as_strided(flat[offset:], shape=size,
                                               strides=[s * flat.itemsize for s in stride], writeable=False)
        if storage.swap and flat.itemsize > 1:
            return _to_native(np.array(view, copy=True, order="C"), True)
        return view


def _release_range(mm: mmap.mmap, start: int, length: int) -> None:
    if not hasattr(mm, "madvise") or not hasattr(mmap, "MADV_DONTNEED"):
        return
    page = mmap.PAGESIZE
    lo = (start // page) * page
    hi = min(len(mm), -(-(start + length) // page) * page)
    if 0 <= lo < hi:
        mm.madvise(mmap.MADV_DONTNEED, lo, hi - lo)


def _check_crc(mm: mmap.mmap, start: int, size: int, crc: int, key: str, block: int = 1 << 26) -> None:
    """The zip CRC-32 of a stored record, read in blocks whose pages are released as it goes (a damaged file is
    caught here, as ``zipfile`` would, without holding the record resident)."""
    value = 0
    for lo in range(start, start + size, block):
        hi = min(lo + block, start + size)
        value = zlib.crc32(mm[lo:hi], value)
        _release_range(mm, lo, hi - lo)
    if value != crc:
        raise CheckpointError(f"corrupt checkpoint: bad CRC-32 for storage record {key!r}")


def release_pages(arr) -> None:
    """Let the OS drop the resident pages of the memory-mapped record behind ``arr`` (no-op for other arrays).

    Called once a tensor has been copied into the converted tree, so reading a checkpoint never holds two
    resident copies of the weights; the data stay readable (pages fault back in from the file).
    """
    base = arr
    for _ in range(16):  # views, as_strided's DummyArray and frombuffer's memoryview lead back to the mmap
        if isinstance(base, memoryview):
            base = base.obj
        if isinstance(base, mmap.mmap) or getattr(base, "base", None) is None:
            break
        base = base.base
    if not isinstance(base, mmap.mmap):
        return
    start = arr.__array_interface__["data"][0] - np.frombuffer(base, np.uint8, count=1).__array_interface__["data"][0]
    _release_range(base, start, arr.nbytes)


def _to_native(arr: np.ndarray, swap: bool) -> np.ndarray:
    """Byte-swap a freshly copied contiguous array in place when the file's byte order is foreign."""
    if swap and arr.dtype.itemsize > 1:
        unit = arr.dtype.itemsize // (2 if arr.dtype.kind == "c" else 1)
        arr.reshape(-1).view(f"u{unit}").byteswap(inplace=True)
    return arr


def _as_int_tuple(value, what: str) -> tuple[int, ...]:
    if isinstance(value, int):
        value = (value,)
    if not isinstance(value, (tuple, list)) or not all(isinstance(v, int) and v >= 0 for v in value):
        raise CheckpointError(f"tensor {what} must be non-negative integers, got {value!r:.80}")
    return tuple(value)


def _rebuild_tensor(storage, storage_offset, size, stride, *_ignored) -> _TensorView:
    """Record the tensor's view; nothing is read or allocated until :meth:`_TensorView.resolve` checks it."""
    return _TensorView(storage, storage_offset, size, stride)


def _rebuild_parameter(data, *_ignored):
    """A saved ``nn.Parameter`` is just its data here."""
    return data


_ALLOWED = {
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("argparse", "Namespace"): argparse.Namespace,
    ("_codecs", "encode"): lambda text, encoding="latin1": text.encode(encoding),
}


# Containers and buffers that a pickle can make allocate from a number (``bytearray(2**31)``, ``list(range(2**28))``)
# are built only up to this many elements; a checkpoint's own containers (keys, args) are far smaller.
MAX_PICKLED_ITEMS = 1 << 20


def _bounded(name: str):
    """The builtin ``name``, refusing arguments that would allocate more than MAX_PICKLED_ITEMS elements."""
    real = getattr(builtins, name)

    def size_of(arg):
        if isinstance(arg, int) and not isinstance(arg, bool):
            return arg if name in ("bytearray", "bytes") else 0
        try:
            return len(arg)
        except TypeError:
            return MAX_PICKLED_ITEMS + 1 if name in ("list", "tuple", "set", "frozenset", "dict", "bytearray",
                                                     "bytes") else 0  # an iterator of unknown length

    def build(*args, **kwargs):
        if name == "range":
            made = real(*args)
            if len(made) > MAX_PICKLED_ITEMS:
                raise CheckpointError(f"refusing to load: the pickle builds range() of {len(made)} items")
            return made
        for arg in args[:1]:
            n = size_of(arg)
            if n > MAX_PICKLED_ITEMS:
                raise CheckpointError(f"refusing to load: the pickle builds {name}() of {n} items "
                                      f"(more than {MAX_PICKLED_ITEMS})")
        return real(*args, **kwargs)

    build.__name__ = name
    return build


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only allow-listed globals and reads storages lazily from the archive."""

    def __init__(self, data: bytes, zf: zipfile.ZipFile, prefix: str, swap: bool, mm=None):
        super().__init__(io.BytesIO(data), encoding="utf-8")
        self._zf, self._prefix, self._swap, self._mm = zf, prefix, swap, mm
        self._raw: dict[str, object] = {}
        self._record_types: dict[tuple[str, str], type] = {}

    def find_class(self, module, name):
        # Undo protocol-2 Python 2 renames (``__builtin__``, ``commands``, ...) exactly as pickle itself would.
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if module in ("torch", "torch.storage") and name in _STORAGE_DTYPES:
            return _StorageType(name, np.dtype(_STORAGE_DTYPES[name]))
        if module == "builtins" and name in _SAFE_BUILTINS:
            return _bounded(name)
        if module.split(".")[0] in _DENIED_MODULES:
            raise CheckpointError(f"refusing to load: the pickle references {module}.{name}")
        key = (module, name)
        if key not in self._record_types:
            self._record_types[key] = type("PickledObject", (PickledObject,), {"module": module, "name": name})
        return self._record_types[key]

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"
                and isinstance(pid[1], _StorageType) and isinstance(pid[4], int)):
            raise CheckpointError(f"unsupported persistent id {pid!r:.80}")
        _, stype, key, _location, numel = pid
        key = str(key)
        need = numel * stype.dtype.itemsize
        if key not in self._raw:  # each storage record is mapped once, however many tensors alias it
            self._raw[key] = self._record(f"{self._prefix}data/{key}", key, need)
        raw = self._raw[key]
        if len(raw) < need:
            raise CheckpointError(f"storage record {key!r} has {len(raw)} bytes, expected {need}")
        return _Storage(raw, stype.dtype, numel, self._swap)

    def _record(self, record: str, key: str, need: int):
        """The record's bytes: a zero-copy view of the file for a stored record (``torch.save`` writes those),
        else inflated only up to the ``need`` bytes the storage declares."""
        try:
            info = self._zf.getinfo(record)
        except KeyError:
            raise CheckpointError(f"missing storage record {record!r}") from None
        if info.file_size < need:
            raise CheckpointError(f"storage record {key!r} has {info.file_size} bytes, expected {need}")
        if info.compress_type == zipfile.ZIP_STORED and self._mm is not None:
            header = self._mm[info.header_offset: info.header_offset + 30]
            if len(header) < 30 or header[:4] != b"PK\x03\x04":
                raise CheckpointError(f"storage record {key!r}: bad local zip header")
            name_len, extra_len = struct.unpack("<HH", header[26:30])
            start = info.header_offset + 30 + name_len + extra_len
            if start + info.file_size > len(self._mm):  # file_size >= need was checked above
                raise CheckpointError(f"storage record {key!r} runs past the end of the file")
            _check_crc(self._mm, start, info.file_size, info.CRC, key)
            return np.frombuffer(self._mm, np.uint8, count=need, offset=start)
        with self._zf.open(info) as f:
            return f.read(need)


def _load_archive(zf: zipfile.ZipFile, mm=None):
    """Find the pickle record and byte order of a torch zip archive and replay the pickle."""
    names = zf.namelist()
    pkls = [n for n in names if n == "data.pkl" or (n.endswith("/data.pkl") and n.count("/") == 1)]
    if not pkls:
        raise CheckpointError("zip archive has no data.pkl record, so it is not a torch checkpoint")
    prefix = pkls[0][: -len("data.pkl")]
    order = "little"
    if prefix + "byteorder" in names:
        order = zf.read(prefix + "byteorder").decode("ascii", "replace").strip()
        if order not in ("little", "big"):
            raise CheckpointError(f"unknown byteorder record {order!r}")
    unpickler = _RestrictedUnpickler(zf.read(pkls[0]), zf, prefix, swap=order != sys.byteorder, mm=mm)
    return unpickler.load()


def _plain(obj):
    """Turn containers, Namespaces and omegaconf records into dicts/lists; other values pass through."""
    if isinstance(obj, argparse.Namespace):
        return {k: _plain(v) for k, v in vars(obj).items()}
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_plain(v) for v in obj)
    if isinstance(obj, _Storage):
        return _to_native(obj.array().copy(), obj.swap)
    if isinstance(obj, _TensorView):
        return np.array(obj.resolve("tensor outside the state dict"))
    if isinstance(obj, PickledObject) and obj.module.startswith("omegaconf") and isinstance(obj.state, dict):
        if "_val" in obj.state:  # a value node (AnyNode, StringNode, ...)
            return _plain(obj.state["_val"])
        if "_content" in obj.state:  # a DictConfig / ListConfig
            return _plain(obj.state["_content"])
    return obj


def _model_config(args) -> str | None:
    """The ``args.model`` constructor string from a Namespace, a DictConfig record or a plain dict."""
    args = _plain(args)
    if isinstance(args, PickledObject) and isinstance(args.state, dict):
        args = _plain(args.state)
    model = args.get("model") if isinstance(args, dict) else None
    return model if isinstance(model, str) else None


def _tensor_dict(obj, what: str) -> dict[str, np.ndarray]:
    bad = [k for k, v in obj.items() if not (isinstance(k, str) and isinstance(v, _TensorView))]
    if bad:
        raise CheckpointError(f"{what} entry {bad[0]!r:.80} is not a tensor")
    out: dict[str, np.ndarray] = {}
    for key, value in obj.items():
        key = key[len("module."):] if key.startswith("module.") else key
        if key in out:
            raise CheckpointError(f"{what} has key {key!r} both with and without the 'module.' prefix")
        out[key] = value.resolve(f"tensor {key!r}")  # tied weights: each key gets its own (read-only) view
    return out


def read_checkpoint(path) -> Checkpoint:
    """Read a ``torch.save`` zip checkpoint into numpy without torch; raises CheckpointError on bad input."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint file not found: {path}")
    if not zipfile.is_zipfile(path):
        with open(path, "rb") as f:
            head = f.read(4)
        if head.startswith(b"PK\x03\x04"):
            raise CheckpointError(f"{path}: truncated or corrupt zip archive (no central directory)")
        raise CheckpointError(f"{path}: not a zip archive, so not a PyTorch (>= 1.6) checkpoint")
    try:
        with open(path, "rb") as f:
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        with zipfile.ZipFile(path) as zf:
            top = _load_archive(zf, mm)
        if isinstance(top, dict) and isinstance(top.get("model"), dict):
            state_dict = _tensor_dict(top["model"], "state dict 'model'")
            extras = {k: _plain(v) for k, v in top.items() if k != "model"}
            return Checkpoint(state_dict, _model_config(top.get("args")), extras)
        if isinstance(top, dict) and top and all(isinstance(v, _TensorView) for v in top.values()):
            return Checkpoint(_tensor_dict(top, "state dict"), None, {})
        raise CheckpointError("no state dict found (expected a 'model' entry or a top-level dict of tensors)")
    except CheckpointError as err:
        raise CheckpointError(f"{path}: {err}") from None
    except Exception as err:  # corrupt records, bad pickle opcodes, CRC errors, ...
        raise CheckpointError(f"{path}: corrupt checkpoint ({type(err).__name__}: {err})") from err
