"""Read PyTorch ``torch.save`` checkpoints (zip format) into numpy arrays without importing torch.

The pickle inside the archive is replayed by a restricted unpickler: tensors are rebuilt as numpy arrays
from the raw storage records, a few harmless containers are rebuilt for real, and every other class or
function becomes an inert :class:`PickledObject` that only stores the data it was given. Nothing named
in the file is imported or executed; globals from system modules (``os``, ``builtins.eval``, ...) are refused.

Memory: the file is memory-mapped and every tensor is a read-only view of its stored record (``torch.save``
writes records uncompressed), checked against its storage's size before any byte is touched; a compressed
record is inflated only up to the size its storage declares. :func:`release_pages` lets a consumer drop a
tensor's pages once it has copied it, so conversion holds one copy of the weights.

Everything the pickle itself builds is charged to one budget, :data:`MAX_PICKLE_ALLOCATION` bytes: before the
pickle runs, every opcode is costed from the bytes alone (its argument, one object or slot, the memo table it
grows); while it runs, every container, string or buffer a permitted callable would build is costed from its
arguments before it is built. Past the budget, loading stops with a :class:`CheckpointError`.
"""

from __future__ import annotations

import _compat_pickle
import argparse
import bisect
import builtins
import collections
import dataclasses
import io
import itertools
import mmap
import os
import pickle
import pickletools
import struct
import sys
import zipfile
import zlib

import ml_dtypes
import numpy as np

from .errors import CheckpointError

__all__ = [
    "Checkpoint",
    "CheckpointError",
    "MAX_DIRECTORY_BYTES",
    "MAX_PICKLE_ALLOCATION",
    "MAX_PICKLE_BYTES",
    "MAX_PICKLED_ITEMS",
    "MAX_RECORDS",
    "PickledObject",
    "read_checkpoint",
    "release_pages",
]

# torch storage class name -> element dtype of its raw record.
_STORAGE_DTYPES = {
    "FloatStorage": np.float32,
    "DoubleStorage": np.float64,
    "HalfStorage": np.float16,
    "BFloat16Storage": ml_dtypes.bfloat16,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "ShortStorage": np.int16,
    "CharStorage": np.int8,
    "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
    "ComplexFloatStorage": np.complex64,
    "ComplexDoubleStorage": np.complex128,
    "UntypedStorage": np.uint8,
}
# Data constructors that protocol-2 pickles use for sets, bytes, complex numbers and the like.
_SAFE_BUILTINS = {
    "set",
    "frozenset",
    "bytearray",
    "bytes",
    "complex",
    "slice",
    "range",
    "int",
    "float",
    "str",
    "bool",
    "tuple",
    "list",
    "dict",
}
# Top-level modules whose globals never belong in a checkpoint; naming one is treated as an attack.
_DENIED_MODULES = {
    "builtins",
    "os",
    "posix",
    "nt",
    "subprocess",
    "sys",
    "shutil",
    "importlib",
    "runpy",
    "pickle",
    "_pickle",
    "marshal",
    "types",
    "code",
    "codeop",
    "ctypes",
    "socket",
    "pty",
    "webbrowser",
    "io",
    "_io",
    "operator",
    "functools",
    "inspect",
    "pdb",
    "timeit",
    "multiprocessing",
    "signal",
    "platform",
    "tempfile",
    "pathlib",
    "shlex",
    "asyncio",
}

# Containers and buffers that a pickle can make allocate from a number (``bytearray(2**31)``, ``list(range(2**28))``)
# are built only up to this many elements; a checkpoint's own containers (keys, args) are far smaller.
MAX_PICKLED_ITEMS = 1 << 20
# The pickle record (``data.pkl``) of a released checkpoint is ~150 KB; a larger one than this is refused unread.
MAX_PICKLE_BYTES = 64 << 20
# Total of what the pickle may build: ~2.5 MB for a released checkpoint. Also bounds the time spent replaying it
# (at most ~1M opcodes are looked at).
MAX_PICKLE_ALLOCATION = 128 << 20
# Charge per opcode besides its argument: at most one new small object plus a stack, memo or container slot
# (an empty set is 216 bytes, a dict or set slot up to ~100 with the table's slack).
# The zip central directory is parsed whole by ``zipfile`` (~0.5 KB per record): a released checkpoint has ~1250
# records in ~120 KB of directory; more than this is refused before parsing.
MAX_RECORDS = 1 << 17
MAX_DIRECTORY_BYTES = 16 << 20
_OPCODE_COST = 128
_ITEM_COST = 64  # per element of a container a callable builds (a slot of a list, dict or set)
_TYPE_COST = 16384  # a new inert record class (one per distinct global the pickle names; a checkpoint names ~10)
_MAX_NDIM = 32
_MAX_CONFIG_CHARS = 1 << 16
_PUT_OPS = {"PUT", "BINPUT", "LONG_BINPUT"}


def _describe(obj, depth: int = 2) -> str:
    """A short repr that never formats more than a few items (a hostile object's full repr can be terabytes)."""
    if isinstance(obj, (str, bytes, bytearray)):  # long enough for any state-dict key
        return repr(obj[:160]) + (f"...({len(obj)} long)" if len(obj) > 160 else "")
    if obj is None or isinstance(obj, (bool, float, complex)):
        return repr(obj)
    if isinstance(obj, int):
        return repr(obj) if obj.bit_length() <= 64 else f"<int of {obj.bit_length()} bits>"
    if isinstance(obj, (list, tuple, set, frozenset, dict)):
        name = type(obj).__name__
        if depth <= 0:
            return f"<{name} of {len(obj)} items>"
        if isinstance(obj, dict):
            shown = [
                f"{_describe(k, depth - 1)}: {_describe(v, depth - 1)}" for k, v in itertools.islice(obj.items(), 4)
            ]
        else:
            shown = [_describe(v, depth - 1) for v in itertools.islice(obj, 4)]
        more = f", ...({len(obj)} items)" if len(obj) > 4 else ""
        return f"{name}({', '.join(shown)}{more})"
    if isinstance(obj, np.ndarray):
        return f"<array {obj.dtype} {obj.shape}>"
    if isinstance(obj, (PickledObject, _TensorView, _Storage, _StorageType)):
        return repr(obj)
    return f"<{type(obj).__name__}>"


class _Budget:
    """What the pickle may still allocate, in bytes."""

    def __init__(self, limit: int = MAX_PICKLE_ALLOCATION):
        self.limit, self.used = limit, 0

    def charge(self, nbytes: int, what: str) -> None:
        self.used += max(int(nbytes), 0)
        if self.used > self.limit:
            raise CheckpointError(
                f"refusing to load: the pickle allocates more than {self.limit >> 20} MiB "
                f"(MAX_PICKLE_ALLOCATION; reached at {what})"
            )


def _charge_opcodes(data: bytes, budget: _Budget) -> None:
    """Cost every opcode of the pickle from its bytes alone, before any of it runs: its argument's size, one
    object or slot, and the memo table (indexed by number) that a PUT grows."""
    memo_top = 0
    for op, arg, pos in pickletools.genops(data):
        cost = _OPCODE_COST
        if isinstance(arg, (str, bytes, bytearray)):
            cost += len(arg)
        elif isinstance(arg, int) and not isinstance(arg, bool):
            cost += arg.bit_length() // 8
        if op.name in _PUT_OPS and isinstance(arg, int) and arg >= memo_top:
            cost += 16 * (arg + 1 - memo_top)  # the memo is an array: PUT n makes room for n entries
            memo_top = arg + 1
        elif op.name == "MEMOIZE":
            memo_top += 1
        budget.charge(cost, f"opcode {op.name} at byte {pos}")
        if op.name == "STOP":
            break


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
    _budget = None  # the reading unpickler's budget (set on the per-global subclasses)

    def __new__(cls, *args, **kwargs):
        if cls._budget is not None:
            cls._budget.charge(_OPCODE_COST + _ITEM_COST * (len(args) + len(kwargs)), f"{cls.module}.{cls.name}()")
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
        values = list(values)
        if self._budget is not None:
            self._budget.charge(_ITEM_COST * len(values), f"{self.module}.{self.name}.extend")
        self.list.extend(values)

    def __repr__(self):
        return (
            f"PickledObject({self.module[:100]}.{self.name[:100]}, args={_describe(self.args)}, "
            f"state={_describe(self.state)})"
        )


@dataclasses.dataclass(frozen=True)
class _StorageType:
    """Marker for a torch storage class named in the pickle (not callable on purpose)."""

    name: str
    dtype: np.dtype

    def __setstate__(self, state):
        raise CheckpointError("the pickle sets state on a storage type")


@dataclasses.dataclass(repr=False)
class _Storage:
    """One storage record: a byte buffer (a memory-mapped view of a stored record, or a bounded inflated copy)
    plus how to interpret it."""

    raw: object  # buffer of at least numel * itemsize bytes
    dtype: np.dtype
    numel: int
    swap: bool  # stored byte order differs from this machine's
    _native: object = None  # byte-swapped copy of the whole storage, made once when first needed

    def array(self) -> np.ndarray:
        """The storage's elements in this machine's byte order (read-only; a copy only when swapped)."""
        flat = np.frombuffer(self.raw, dtype=self.dtype, count=self.numel)
        if not self.swap or flat.itemsize == 1:
            return flat
        if self._native is None:
            native = _to_native(flat.copy(), True)
            native.flags.writeable = False
            self._native = native
        return self._native

    def __setstate__(self, state):
        raise CheckpointError("the pickle sets state on a storage")

    def __repr__(self):
        return f"<storage {np.dtype(self.dtype).name} x {self.numel}>"


@dataclasses.dataclass(repr=False)
class _TensorView:
    """A tensor as the pickle declared it (storage, offset, size, stride); checked and viewed by :meth:`resolve`."""

    storage: object
    offset: object
    size: object
    stride: object

    def __setstate__(self, state):
        raise CheckpointError("the pickle sets state on a tensor")

    def __repr__(self):
        return f"<tensor view size={_describe(self.size)} stride={_describe(self.stride)}>"

    def resolve(self, what: str) -> np.ndarray:
        """Check the view's byte extent against its storage before touching any data, then return it: a read-only
        view of the memory-mapped record (no copy; when the byte order must be swapped, a view of a swapped copy
        of the storage, never of more elements than the storage holds)."""
        if not isinstance(self.storage, _Storage):
            raise CheckpointError(f"{what}: tensor rebuilt from a non-storage object {_describe(self.storage)}")
        storage = self.storage
        (offset,) = _as_int_tuple(self.offset, f"{what}: storage offset")
        size, stride = _as_int_tuple(self.size, f"{what}: sizes"), _as_int_tuple(self.stride, f"{what}: strides")
        if len(size) != len(stride):
            raise CheckpointError(f"{what}: tensor has {len(size)} sizes but {len(stride)} strides")
        if len(size) > _MAX_NDIM:
            raise CheckpointError(f"{what}: tensor has {len(size)} dimensions (at most {_MAX_NDIM})")
        if 0 in size:
            if any(n > 1 << 40 for n in size):
                raise CheckpointError(f"{what}: empty tensor with an absurd size {_describe(size)}")
            return np.zeros(size, dtype=storage.dtype)
        if any(s == 0 and n > 1 for n, s in zip(size, stride)):
            raise CheckpointError(f"{what}: zero stride (a broadcast view); checkpoint weights are never broadcast")
        extent = offset + sum((n - 1) * s for n, s in zip(size, stride)) + 1
        if extent > storage.numel:
            raise CheckpointError(f"{what}: tensor view needs {extent} elements but its storage holds {storage.numel}")
        flat = storage.array()
        return np.lib.stride_tricks.as_strided(
            flat[offset:], shape=size, strides=[s * flat.itemsize for s in stride], writeable=False
        )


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
    if not isinstance(value, (tuple, list)) or not all(
        isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value
    ):
        raise CheckpointError(f"tensor {what} must be non-negative integers, got {_describe(value)}")
    return tuple(value)


def _rebuild_tensor(storage, storage_offset, size, stride, *_ignored) -> _TensorView:
    """Record the tensor's view; nothing is read or allocated until :meth:`_TensorView.resolve` checks it."""
    return _TensorView(storage, storage_offset, size, stride)


def _rebuild_parameter(data, *_ignored):
    """A saved ``nn.Parameter`` is just its data here."""
    return data


def _length(arg) -> int | None:
    try:
        return len(arg)
    except TypeError:
        return None


class _Namespace(argparse.Namespace):
    """``argparse.Namespace`` whose pickled state (a dict copied into the instance) is charged to the budget."""

    _budget = None

    def __setstate__(self, state):
        if not isinstance(state, dict):
            raise CheckpointError(f"Namespace state is not a dict: {_describe(state)}")
        if self._budget is not None:
            self._budget.charge(_ITEM_COST * len(state), "argparse.Namespace state")
        if not all(type(key) is str for key in state):
            raise CheckpointError("Namespace attribute names are not all strings")
        self.__dict__.update(state)


class _OrderedDict(collections.OrderedDict):
    """``OrderedDict`` whose pickled instance state is charged to the budget (plain entries come by SETITEMS)."""

    _budget = None

    def __setstate__(self, state):
        if self._budget is not None:
            self._budget.charge(_ITEM_COST * (_length(state) or 0), "OrderedDict state")
        self.__dict__.update(state if isinstance(state, dict) else {})


class _RestrictedUnpickler(pickle.Unpickler):
    """Unpickler that resolves only allow-listed globals and reads storages lazily from the archive."""

    def __init__(self, data: bytes, zf: zipfile.ZipFile, prefix: str, swap: bool, mm=None, budget=None):
        super().__init__(io.BytesIO(data), encoding="utf-8")
        self._zf, self._prefix, self._swap, self._mm = zf, prefix, swap, mm
        self._budget = budget or _Budget()
        self._raw: dict[str, object] = {}
        self._storages: dict[tuple, _Storage] = {}  # one object per (record, dtype, numel): a swapped copy is made once
        self._extents: list[tuple[int, int, str]] = []  # (start, end, key) of the records mapped so far, sorted
        self._globals: dict[tuple[str, str], object] = {}
        self._namespace = type("Namespace", (_Namespace,), {"_budget": self._budget})
        self._ordered_dict = type("OrderedDict", (_OrderedDict,), {"_budget": self._budget})

    # -- what the pickle may call; every result is costed from its arguments before it is built

    def _bounded_builtin(self, name: str):
        """The builtin ``name``, refusing arguments that would allocate more than MAX_PICKLED_ITEMS elements and
        charging what it builds to the budget."""
        real, budget = getattr(builtins, name), self._budget

        def cost(args) -> int:
            if not args:
                return 0
            arg = args[0]
            if name == "range":
                made = real(*args)
                if len(made) > MAX_PICKLED_ITEMS:
                    raise CheckpointError(f"refusing to load: the pickle builds range() of {len(made)} items")
                return 0
            if name in ("bytearray", "bytes"):
                if isinstance(arg, int) and not isinstance(arg, bool):
                    n = arg
                elif isinstance(arg, str):
                    n = 4 * len(arg)
                else:
                    n = _length(arg)
                    n = MAX_PICKLED_ITEMS + 1 if n is None else n  # an iterator of unknown length
                if n > MAX_PICKLED_ITEMS:
                    raise CheckpointError(
                        f"refusing to load: the pickle builds {name}() of {n} items (more than {MAX_PICKLED_ITEMS})"
                    )
                return n
            if name in ("list", "tuple", "set", "frozenset", "dict"):
                n = _length(arg)
                n = MAX_PICKLED_ITEMS + 1 if n is None else n
                if n > MAX_PICKLED_ITEMS:
                    raise CheckpointError(
                        f"refusing to load: the pickle builds {name}() of {n} items (more than {MAX_PICKLED_ITEMS})"
                    )
                return _ITEM_COST * n
            if name in ("str", "int"):
                if isinstance(arg, (str, bytes, bytearray)):
                    return 4 * len(arg)
                if arg is None or isinstance(arg, (int, float, complex)):
                    return 0
                raise CheckpointError(f"refusing to load: the pickle builds {name}() of a {type(arg).__name__}")
            return 0

        def build(*args, **kwargs):
            budget.charge(_OPCODE_COST + cost(args), f"{name}()")
            return real(*args, **kwargs)

        build.__name__ = name
        return build

    def _ordered_dict_factory(self, *args):
        n = _length(args[0]) if args else 0
        if n is None or n > MAX_PICKLED_ITEMS:
            raise CheckpointError("refusing to load: the pickle builds an OrderedDict from an unbounded iterable")
        self._budget.charge(_OPCODE_COST + _ITEM_COST * n, "OrderedDict()")
        return self._ordered_dict(*args)

    def _encode(self, text, encoding="latin1"):
        """``_codecs.encode`` as protocol-2 pickles use it for bytes: text to latin-1 (or utf-8/ascii) only."""
        if (
            not isinstance(text, str)
            or not isinstance(encoding, str)
            or encoding.lower().replace("_", "-") not in ("latin1", "latin-1", "iso-8859-1", "utf-8", "utf8", "ascii")
        ):
            raise CheckpointError(f"refusing to load: the pickle encodes {_describe(text)} as {_describe(encoding)}")
        self._budget.charge(_OPCODE_COST + 4 * len(text), "_codecs.encode")
        return text.encode(encoding)

    def find_class(self, module, name):
        key = (module, name)
        if key in self._globals:
            return self._globals[key]
        found = self._find_class(module, name)
        self._globals[key] = found
        return found

    def _find_class(self, module, name):
        if not isinstance(module, str) or not isinstance(name, str) or len(module) + len(name) > 512:
            raise CheckpointError(f"refusing to load: the pickle names a global {_describe(module)}.{_describe(name)}")
        # Undo protocol-2 Python 2 renames (``__builtin__``, ``commands``, ...) exactly as pickle itself would.
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if (module, name) == ("collections", "OrderedDict"):
            return self._ordered_dict_factory
        if (module, name) == ("argparse", "Namespace"):
            return self._namespace
        if (module, name) == ("_codecs", "encode"):
            return self._encode
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return _rebuild_tensor
        if (module, name) in (
            ("torch._utils", "_rebuild_parameter"),
            ("torch._utils", "_rebuild_parameter_with_state"),
        ):
            return _rebuild_parameter
        if module in ("torch", "torch.storage") and name in _STORAGE_DTYPES:
            return _StorageType(name, np.dtype(_STORAGE_DTYPES[name]))
        if module == "builtins" and name in _SAFE_BUILTINS:
            return self._bounded_builtin(name)
        if module.split(".")[0] in _DENIED_MODULES:
            raise CheckpointError(f"refusing to load: the pickle references {module}.{name}")
        self._budget.charge(_TYPE_COST, f"global {module}.{name}")
        return type("PickledObject", (PickledObject,), {"module": module, "name": name, "_budget": self._budget})

    def persistent_load(self, pid):
        if not (
            isinstance(pid, tuple)
            and len(pid) == 5
            and pid[0] == "storage"
            and isinstance(pid[1], _StorageType)
            and isinstance(pid[2], (str, int))
            and isinstance(pid[4], int)
            and not isinstance(pid[4], bool)
            and pid[4] >= 0
        ):
            raise CheckpointError(f"unsupported persistent id {_describe(pid)}")
        _, stype, key, _location, numel = pid
        key = str(key)
        if len(key) > 256:
            raise CheckpointError(f"storage key {_describe(key)} is too long")
        need = numel * stype.dtype.itemsize
        if key not in self._raw:  # each storage record is mapped once, however many tensors alias it
            self._raw[key] = self._record(f"{self._prefix}data/{key}", key, need)
        raw = self._raw[key]
        if len(raw) < need:
            raise CheckpointError(f"storage record {key!r} has {len(raw)} bytes, expected {need}")
        ident = (key, stype.dtype.str, numel)
        if ident not in self._storages:
            self._storages[ident] = _Storage(raw, stype.dtype, numel, self._swap)
        return self._storages[ident]

    def _claim_extent(self, start: int, end: int, key: str) -> None:
        """Refuse a record whose bytes overlap another record's (zip bombs reuse one region for many entries)."""
        i = bisect.bisect_left(self._extents, (start, end, key))
        for j in (i - 1, i):
            if 0 <= j < len(self._extents):
                lo, hi, other = self._extents[j]
                if lo < end and start < hi:
                    raise CheckpointError(f"storage records {other!r} and {key!r} overlap in the file")
        self._extents.insert(i, (start, end, key))

    def _record(self, record: str, key: str, need: int):
        """The record's bytes: a zero-copy view of the file for a stored record (``torch.save`` writes those),
        else inflated only up to the ``need`` bytes the storage declares."""
        try:
            info = self._zf.getinfo(record)
        except KeyError:
            raise CheckpointError(f"missing storage record {record!r}") from None
        if info.file_size < need:
            raise CheckpointError(f"storage record {key!r} has {info.file_size} bytes, expected {need}")
        if self._mm is not None:
            header = self._mm[info.header_offset : info.header_offset + 30]
            if len(header) < 30 or header[:4] != b"PK\x03\x04":
                raise CheckpointError(f"storage record {key!r}: bad local zip header")
            name_len, extra_len = struct.unpack("<HH", header[26:30])
            start = info.header_offset + 30 + name_len + extra_len
            if start + info.compress_size > len(self._mm):
                raise CheckpointError(f"storage record {key!r} runs past the end of the file")
            self._claim_extent(info.header_offset, start + info.compress_size, key)
            if info.compress_type == zipfile.ZIP_STORED:
                if info.compress_size != info.file_size:
                    raise CheckpointError(
                        f"storage record {key!r}: stored record with {info.compress_size} bytes "
                        f"on disk but {info.file_size} declared"
                    )
                _check_crc(self._mm, start, info.file_size, info.CRC, key)
                return np.frombuffer(self._mm, np.uint8, count=need, offset=start)
        if info.file_size != need:  # torch writes a storage's exact bytes; a longer stream is never inflated
            raise CheckpointError(
                f"compressed storage record {key!r} declares {info.file_size} bytes but its storage holds {need}"
            )
        with self._zf.open(info) as f:
            data = f.read(need)  # zipfile checks the CRC once the declared size is read
        if len(data) < need:
            raise CheckpointError(f"storage record {key!r} inflates to {len(data)} bytes, expected {need}")
        return data


def _check_directory(path: str) -> None:
    """Refuse a zip whose central directory declares more records or bytes than any checkpoint has, from the
    end-of-directory records alone (``zipfile`` would build an object for every entry first)."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        f.seek(max(0, size - (1 << 16) - 22))
        tail = f.read()
        at = tail.rfind(b"PK\x05\x06")
        if at < 0 or len(tail) < at + 22:
            return  # zipfile reports it
        count, cd_size = struct.unpack("<HI", tail[at + 10 : at + 16])
        locator = tail.rfind(b"PK\x06\x07", 0, at)
        if locator >= 0 and len(tail) >= locator + 20:  # zip64: the real numbers are in the zip64 end record
            (offset,) = struct.unpack("<Q", tail[locator + 8 : locator + 16])
            if offset + 56 <= size:
                f.seek(offset)
                rec = f.read(56)
                if rec[:4] == b"PK\x06\x06":
                    count, cd_size = struct.unpack("<QQ", rec[32:48])
    if count > MAX_RECORDS or cd_size > MAX_DIRECTORY_BYTES:
        raise CheckpointError(
            f"zip directory declares {count} records in {cd_size} bytes (at most {MAX_RECORDS} "
            f"records, {MAX_DIRECTORY_BYTES >> 20} MiB): not a checkpoint"
        )


def _read_bounded(zf: zipfile.ZipFile, name: str, limit: int) -> bytes:
    """A small record (the pickle, the byte order), refused past ``limit`` bytes and never inflated further."""
    info = zf.getinfo(name)
    if info.file_size > limit:
        raise CheckpointError(f"record {name!r} declares {info.file_size} bytes (at most {limit} read)")
    with zf.open(info) as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise CheckpointError(f"record {name!r} inflates past {limit} bytes")
    return data


def _load_archive(zf: zipfile.ZipFile, mm=None):
    """Find the pickle record and byte order of a torch zip archive and replay the pickle."""
    names = zf.namelist()
    if len(set(names)) != len(names):
        twice = next(n for n, c in collections.Counter(names).items() if c > 1)
        raise CheckpointError(f"corrupt checkpoint: record {_describe(twice)} appears twice in the archive")
    pkls = [n for n in names if n == "data.pkl" or (n.endswith("/data.pkl") and n.count("/") == 1)]
    if not pkls:
        raise CheckpointError("zip archive has no data.pkl record, so it is not a torch checkpoint")
    prefix = pkls[0][: -len("data.pkl")]
    order = "little"
    if prefix + "byteorder" in names:
        order = _read_bounded(zf, prefix + "byteorder", 16).decode("ascii", "replace").strip()
        if order not in ("little", "big"):
            raise CheckpointError(f"unknown byteorder record {order!r}")
    data = _read_bounded(zf, pkls[0], MAX_PICKLE_BYTES)
    budget = _Budget()
    budget.charge(len(data), "the pickle record")
    _charge_opcodes(data, budget)
    unpickler = _RestrictedUnpickler(data, zf, prefix, swap=order != sys.byteorder, mm=mm, budget=budget)
    return unpickler.load()


def _plain(obj, depth: int = 0):
    """Turn containers, Namespaces and omegaconf records into dicts/lists; tensors stay read-only views."""
    if depth > 200:
        raise CheckpointError("checkpoint entries are nested more than 200 deep")
    if isinstance(obj, argparse.Namespace):
        return {k: _plain(v, depth + 1) for k, v in vars(obj).items()}
    if isinstance(obj, dict):
        return {k: _plain(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_plain(v, depth + 1) for v in obj)
    if isinstance(obj, _Storage):
        return obj.array()
    if isinstance(obj, _TensorView):
        return obj.resolve("tensor outside the state dict")
    if isinstance(obj, PickledObject) and obj.module.startswith("omegaconf") and isinstance(obj.state, dict):
        if "_val" in obj.state:  # a value node (AnyNode, StringNode, ...)
            return _plain(obj.state["_val"], depth + 1)
        if "_content" in obj.state:  # a DictConfig / ListConfig
            return _plain(obj.state["_content"], depth + 1)
    return obj


def _model_config(args) -> str | None:
    """The ``args.model`` constructor string from a Namespace, a DictConfig record or a plain dict."""
    args = _plain(args)
    if isinstance(args, PickledObject) and isinstance(args.state, dict):
        args = _plain(args.state)
    model = args.get("model") if isinstance(args, dict) else None
    if isinstance(model, str) and len(model) > _MAX_CONFIG_CHARS:
        raise CheckpointError(
            f"model configuration string is {len(model)} characters long (at most {_MAX_CONFIG_CHARS})"
        )
    return model if isinstance(model, str) else None


def _tensor_dict(obj, what: str) -> dict[str, np.ndarray]:
    bad = [k for k, v in obj.items() if not (isinstance(k, str) and isinstance(v, _TensorView))]
    if bad:
        raise CheckpointError(f"{what} entry {_describe(bad[0])} is not a tensor")
    out: dict[str, np.ndarray] = {}
    for key, value in obj.items():
        key = key[len("module.") :] if key.startswith("module.") else key
        if key in out:
            raise CheckpointError(f"{what} has key {_describe(key)} both with and without the 'module.' prefix")
        out[key] = value.resolve(f"tensor {_describe(key)}")  # tied weights: each key gets its own (read-only) view
    return out


def read_checkpoint(path) -> Checkpoint:
    """Read a ``torch.save`` zip checkpoint into numpy without torch; raises CheckpointError on bad input."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CheckpointError(f"checkpoint file not found: {path}")
    try:
        is_zip = zipfile.is_zipfile(path)
    except OSError as err:
        raise CheckpointError(f"{path}: cannot be read ({err})") from None
    if not is_zip:
        with open(path, "rb") as f:
            head = f.read(4)
        if head.startswith(b"PK\x03\x04"):
            raise CheckpointError(f"{path}: truncated or corrupt zip archive (no central directory)")
        raise CheckpointError(f"{path}: not a zip archive, so not a PyTorch (>= 1.6) checkpoint")
    try:
        _check_directory(path)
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
        detail = " ".join(str(err).split())
        detail = detail if len(detail) <= 300 else detail[:300] + "..."
        raise CheckpointError(f"{path}: corrupt checkpoint ({type(err).__name__}: {detail})") from err
