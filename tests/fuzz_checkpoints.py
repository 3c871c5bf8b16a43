"""Deterministic generator of hostile and damaged checkpoints, built from ``tests/fixtures/tiny_dpt.pth``.

:func:`generate` returns a list of :class:`Case` (name, class, file bytes, what is expected). Targeted classes
re-emit the fixture's pickle opcode by opcode (:class:`Emitter`, independent of the reader under test) with one
hostile change each; mutation classes damage the fixture's bytes with a seeded generator. Every case is plain
bytes, built on demand: the test's workers write them one at a time under pytest's ``tmp_path`` and replay them
(``python tests/fuzz_checkpoints.py worker SPEC.json RESULTS.jsonl AS_BYTES SECONDS``, see :func:`worker`) under an
address-space limit, each case timed and its peak RSS taken from the kernel's high-water mark.

Expectations: ``"error"``: the case must end in a clear error (``CheckpointError``, a config ``ValueError`` or the
converter's ``ConversionError``); ``"ok"``: it must load (a harmless rewrite); ``"any"``: either, and a load is
then checked to be a complete, well-formed parameter tree (mutation fuzzing can hit bytes that do not matter).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import json
import pickle
import pickletools
import random
import struct
import sys
import zipfile
import zlib
from pathlib import Path

FIXTURE = Path(__file__).parent / "fixtures" / "tiny_dpt.pth"


@dataclasses.dataclass
class Case:
    name: str
    cls: str
    make: object  # () -> bytes: the file, built when needed (274 files of ~7 MB are never all held at once)
    expect: str = "error"  # "error" | "ok" | "any"

    @property
    def data(self) -> bytes:
        return self.make()


# ---------------------------------------------------------------- reading the fixture's structure (not via the reader)


@dataclasses.dataclass
class TensorSpec:
    stype: str
    key: str
    numel: int
    offset: int
    size: tuple
    stride: tuple


class _Spy(pickle.Unpickler):
    """Replays the fixture's pickle into plain records (only for building cases; never given hostile data)."""

    def find_class(self, module, name):
        if (module, name) == ("torch._utils", "_rebuild_tensor_v2"):
            return lambda st, off, size, stride, *a: TensorSpec(st[1], st[2], st[4], off, tuple(size), tuple(stride))
        if module == "torch" and name.endswith("Storage"):
            return name
        if (module, name) == ("collections", "OrderedDict"):
            return dict
        if (module, name) == ("argparse", "Namespace"):
            return argparse.Namespace
        raise pickle.UnpicklingError(f"fixture names {module}.{name}")

    def persistent_load(self, pid):
        return pid


def fixture_structure(path=FIXTURE):
    """``(prefix, records, state, extras)``: the archive's records by name, the state dict as TensorSpecs, the rest."""
    with zipfile.ZipFile(path) as zf:
        records = {n: zf.read(n) for n in zf.namelist()}
    pkl = next(n for n in records if n.endswith("/data.pkl"))
    prefix = pkl[: -len("data.pkl")]
    top = _Spy(io.BytesIO(records[pkl])).load()
    extras = {k: (vars(v) if isinstance(v, argparse.Namespace) else v) for k, v in top.items() if k != "model"}
    return prefix, records, dict(top["model"]), extras


# ---------------------------------------------------------------- a protocol-2 pickle emitter


@dataclasses.dataclass(frozen=True)
class Global:
    module: str
    name: str


@dataclasses.dataclass
class Call:
    func: object
    args: tuple


@dataclasses.dataclass
class NewObj:
    cls: object
    args: tuple
    state: object = None


@dataclasses.dataclass
class PersId:
    pid: tuple


@dataclasses.dataclass
class Raw:
    ops: bytes  # opcodes that push exactly one object


class Emitter:
    def __init__(self):
        self.out = io.BytesIO()

    def emit(self, obj) -> Emitter:
        w = self.out.write
        if obj is None:
            w(b"N")
        elif obj is True or obj is False:
            w(b"\x88" if obj else b"\x89")
        elif isinstance(obj, int):
            if 0 <= obj < 256:
                w(b"K" + bytes([obj]))
            elif -(2**31) <= obj < 2**31:
                w(b"J" + struct.pack("<i", obj))
            else:
                raw = obj.to_bytes((obj.bit_length() + 8) // 8, "little", signed=True)
                w(b"\x8a" + bytes([len(raw)]) + raw)
        elif isinstance(obj, float):
            w(b"G" + struct.pack(">d", obj))
        elif isinstance(obj, str):
            raw = obj.encode("utf-8", "surrogatepass")
            w(b"X" + struct.pack("<I", len(raw)) + raw)
        elif isinstance(obj, bytes):  # protocol 2 spells bytes as _codecs.encode(latin-1 text)
            self.emit(Call(Global("_codecs", "encode"), (obj.decode("latin-1"), "latin1")))
        elif isinstance(obj, tuple):
            w(b"(")
            for v in obj:
                self.emit(v)
            w(b"t")
        elif isinstance(obj, list):
            w(b"]")
            if obj:
                w(b"(")
                for v in obj:
                    self.emit(v)
                w(b"e")
        elif isinstance(obj, dict):
            w(b"}")
            if obj:
                w(b"(")
                for k, v in obj.items():
                    self.emit(k)
                    self.emit(v)
                w(b"u")
        elif isinstance(obj, Global):
            w(b"c" + obj.module.encode() + b"\n" + obj.name.encode() + b"\n")
        elif isinstance(obj, Call):
            self.emit(obj.func)
            self.emit(tuple(obj.args))
            w(b"R")
        elif isinstance(obj, NewObj):
            self.emit(obj.cls)
            self.emit(tuple(obj.args))
            w(b"\x81")
            if obj.state is not None:
                self.emit(obj.state)
                w(b"b")
        elif isinstance(obj, PersId):
            self.emit(obj.pid)
            w(b"Q")
        elif isinstance(obj, Raw):
            w(obj.ops)
        elif isinstance(obj, TensorSpec):
            self.emit(tensor_call(obj))
        else:
            raise TypeError(f"cannot emit {type(obj).__name__}")
        return self

    def pickle(self, top) -> bytes:
        self.out.write(b"\x80\x02")
        self.emit(top)
        self.out.write(b".")
        return self.out.getvalue()


def tensor_call(t: TensorSpec, stype_module="torch"):
    storage = PersId(("storage", Global(stype_module, t.stype), t.key, "cpu", t.numel))
    return Call(
        Global("torch._utils", "_rebuild_tensor_v2"),
        (storage, t.offset, t.size, t.stride, False, Call(Global("collections", "OrderedDict"), ())),
    )


def namespace(d: dict):
    return NewObj(Global("argparse", "Namespace"), (), d)


def archive(records: dict[str, bytes], compress: dict[str, int] | None = None) -> bytes:
    """A zip of ``records`` in order (stored unless ``compress`` names a method for a record)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for name, data in records.items():
            zf.writestr(
                zipfile.ZipInfo(name, (1980, 1, 1, 0, 0, 0)),
                data,
                compress_type=(compress or {}).get(name, zipfile.ZIP_STORED),
            )
    return buf.getvalue()


# ---------------------------------------------------------------- the cases


class _Builder:
    def __init__(self, path=FIXTURE):
        self.prefix, self.records, self.state, self.extras = fixture_structure(path)
        self.pkl_name = self.prefix + "data.pkl"
        self.config = self.extras["args"]["model"]
        self.cases: list[Case] = []

    def top(self, state=None, args=None, **extra):
        top = {
            "model": dict(self.state if state is None else state),
            "args": namespace(dict(self.extras["args"] if args is None else args)),
            "epoch": self.extras.get("epoch", 0),
        }
        top.update(extra)
        return top

    def with_pickle(self, pkl: bytes, records=None, compress=None) -> bytes:
        recs = dict(self.records if records is None else records)
        recs[self.pkl_name] = pkl
        return archive(recs, compress)

    def add(self, cls, name, make, expect="error"):
        """Register a case; ``make`` builds its bytes (a zero-argument function, or bytes already built)."""
        thunk = make if callable(make) else (lambda data=make: data)
        self.cases.append(Case(f"{len(self.cases):03d}_{cls}_{name}", cls, thunk, expect))

    def add_top(self, cls, name, top, expect="error", **kw):
        self.add(cls, name, lambda: self.with_pickle(Emitter().pickle(top), **kw), expect)

    def biggest(self, n=1):
        return sorted(self.state, key=lambda k: -self.state[k].numel)[:n]

    def replace_tensor(self, which, **changes):
        state = dict(self.state)
        state[which] = dataclasses.replace(state[which], **changes)
        return state


def _targeted(b: _Builder) -> None:
    big, second = b.biggest(2)
    n = b.state[big].numel
    keys = list(b.state)

    # the fixture re-emitted by our emitter, and with its records shuffled: harmless rewrites that must load
    b.add_top("baseline", "reemitted", b.top(), expect="ok")
    recs = list(b.records.items())
    random.Random(1).shuffle(recs)
    b.add("baseline", "records_shuffled", lambda: archive(dict(recs)), expect="ok")
    b.add_top(
        "baseline",
        "storage_deflated",
        b.top(),
        expect="ok",
        compress={b.prefix + f"data/{b.state[big].key}": zipfile.ZIP_DEFLATED},
    )

    # amplification through strides: a small storage viewed as a huge tensor (valid extent, absurd size)
    side = (n + 1) // 2
    for i, (size, stride) in enumerate(
        [
            ((side, side), (1, 1)),
            ((32768, 32768), (1, 1)),
            ((1024, 1024, 1024), (1, 1, 1)),
            ((2**20, 2**20), (0, 1)),
            ((2**16, 2**16, 2**16, 2**16), (1, 1, 1, 1)),
            ((2**31, 1), (0, 1)),
            ((side, 2), (1, 1)),
            ((4,) * 30, (1,) * 30),
        ]
    ):
        key = big if i % 2 == 0 else second
        b.add_top("stride_amplification", f"{i}", b.top(b.replace_tensor(key, size=size, stride=stride, offset=0)))
    one = next(k for k in keys if b.state[k].numel >= 1)
    b.add_top(
        "stride_amplification",
        "one_element_32768sq",
        b.top(b.replace_tensor(one, size=(32768, 32768), stride=(0, 0), offset=0)),
    )
    b.add_top(
        "stride_amplification",
        "same_storage_every_key",
        b.top({k: dataclasses.replace(b.state[big], size=(side, side), stride=(1, 1), offset=0) for k in keys}),
    )

    # negative, zero and nonsensical geometry
    t = b.state[big]
    for i, ch in enumerate(
        [
            dict(stride=(-1,) + t.stride[1:]),
            dict(stride=(0,) * len(t.stride)),
            dict(offset=-1),
            dict(size=(-4,) + t.size[1:]),
            dict(size=(2.5,) + t.size[1:]),
            dict(size=("64",) + t.size[1:]),
            dict(size=(2**70,) + t.size[1:]),
            dict(stride=(2**70,) + t.stride[1:]),
            dict(size=(1,) * 100, stride=(1,) * 100),
            dict(size=t.size + (1,)),
            dict(offset=(0, 0)),
            dict(size=(True,) + t.size[1:]),
            dict(size=(0, 2**62, 2**62), stride=(1, 1, 1)),
        ]
    ):
        b.add_top("bad_strides", f"{i}", b.top(b.replace_tensor(big, **ch)))

    # views past their storage, storages past their records
    for i, ch in enumerate(
        [
            dict(offset=t.numel),
            dict(offset=t.numel - 1),
            dict(numel=t.numel * 2),
            dict(numel=2**62),
            dict(numel=-1),
            dict(key="no_such_record"),
            dict(key="../../etc/passwd"),
            dict(stride=tuple(s * 7 for s in t.stride)),
            dict(size=(t.size[0] + 1,) + t.size[1:]),
            dict(key=("tuple", "key")),
            dict(key="x" * 100_000),
        ]
    ):
        b.add_top("view_past_storage", f"{i}", b.top(b.replace_tensor(big, **ch)))

    # pickled containers and buffers that allocate from a number
    B = Global("builtins", "bytearray")
    bombs = {
        "bytearray_2e31": Call(B, (2**31,)),
        "bytes_2e31": Call(Global("builtins", "bytes"), (2**31,)),
        "range_2e40": Call(Global("builtins", "range"), (2**40,)),
        "list_range_2e28": Call(Global("builtins", "list"), (Call(Global("builtins", "range"), (2**28,)),)),
        "set_range_2e28": Call(Global("builtins", "set"), (Call(Global("builtins", "range"), (2**28,)),)),
        "tuple_range_2e20": Call(Global("builtins", "tuple"), (Call(Global("builtins", "range"), (2**20 + 1,)),)),
        "dict_zip": Call(Global("builtins", "dict"), (Call(Global("builtins", "zip"), ((), ())),)),
        "many_bytearrays": [Call(B, (2**20,)) for _ in range(300)],
        "bytearray_of_text": Call(B, ("x" * 2**20, "utf-32")),
        "ordered_dict_range": Call(
            Global("collections", "OrderedDict"), (Call(Global("builtins", "range"), (2**20,)),)
        ),
        "str_of_huge_list": Call(
            Global("builtins", "str"),
            (Raw(b"X\x00\x00\x01\x00" + b"x" * 2**16 + b"q\x000](" + b"h\x00" * 2**16 + b"e"),),
        ),
        "codecs_utf32": Call(Global("_codecs", "encode"), ("x" * 2**16, "utf-32")),
        "int_of_huge_text": Call(Global("builtins", "int"), ("1" * 2**20, 16)),
        "os_system": Call(Global("os", "system"), ("true",)),
        "builtins_eval": Call(Global("builtins", "eval"), ("1",)),
        "subprocess_popen": Call(Global("subprocess", "Popen"), (["true"],)),
        "compat_builtin_eval": Call(Global("__builtin__", "eval"), ("1",)),
        "getattr_chain": Call(Global("builtins", "getattr"), (Global("os", "path"), "join")),
        "record_kwargs_amplified": Raw(
            b"(cshady.module\nThing\nq\x01}q\x00("
            + b"".join(b"X" + struct.pack("<I", 6) + f"k{i:05d}".encode() + b"N" for i in range(50000))
            + b"u"
            + b"h\x01)h\x00\x92" * 200
            + b"t"
        ),
        "dup_bomb": Raw(b"]X\x01\x00\x00\x00a(" + b"2" * 1_100_000 + b"e"),
        "memo_bomb": Raw(b"]r\xff\xff\xff\x7f"),
        "nested_lists": Raw(b"]" * 50_000 + b"a" * 49_999),
        "unicode8_length": Raw(b"\x8d" + struct.pack("<Q", 2**40) + b"abc"),
        "namespace_state_amplified": Raw(
            b"}q\x00("
            + b"".join(b"X" + struct.pack("<I", 6) + f"k{i:05d}".encode() + b"N" for i in range(20000))
            + b"u"
            + b"("
            + b"cargparse\nNamespace\n)\x81h\x00b" * 2000
            + b"t"
        ),
        "many_globals": Raw(b"(" + b"".join(f"cpkg{i}\nname\n".encode() for i in range(20000)) + b"t"),
    }
    harmless = {"int_of_huge_text"}  # bounded by the pickle's own size: may load
    for name, bomb in bombs.items():
        b.add_top(
            "container_bombs",
            name,
            b.top(args={**b.extras["args"], "payload": bomb}),
            expect="any" if name in harmless else "error",
        )

    # compressed storage records: inflating past the declared size, lying sizes, broken streams
    skey = b.prefix + f"data/{t.key}"
    real = b.records[skey]

    def zeros(n_mib, cut=1.0):  # a raw DEFLATE stream of n MiB of zeros
        z = zlib.compressobj(9, zlib.DEFLATED, -15)
        blob = b"".join(z.compress(bytes(1 << 20)) for _ in range(n_mib)) + z.flush()
        return blob[: int(len(blob) * cut)]

    for i, (payload, declared) in enumerate(
        [
            (lambda: zeros(64), 64 << 20),
            (lambda: zeros(64), len(real)),
            (lambda: zeros(64, 0.5), 64 << 20),
            (lambda: b"\x00garbage" * 64, len(real)),
            (lambda: zlib.compress(real)[2:-4], len(real) * 3),
        ]
    ):
        b.add(
            "inflating_records",
            f"{i}",
            lambda payload=payload, declared=declared: _patch_deflated(
                b.with_pickle(Emitter().pickle(b.top())), skey, payload(), declared, real
            ),
            expect="error" if i != 1 else "any",
        )
    b.add(
        "inflating_records",
        "pickle_record_deflated",
        lambda: archive(
            {**b.records, b.pkl_name: b"\x80\x02N" + b"0" * (65 << 20) + b"."},
            compress={b.pkl_name: zipfile.ZIP_DEFLATED},
        ),
    )

    # config bombs and nonsense in the constructor string
    cfg = b.config

    def sub(field, value):
        import re

        if re.search(rf"\b{field}=", cfg):
            return re.sub(rf"\b{field}=[^,)]*", f"{field}={value}", cfg, count=1)
        return cfg.replace("ARCroco3DStereoConfig(", f"ARCroco3DStereoConfig({field}={value}, ", 1)

    configs = {
        "enc_depth_1e6": sub("enc_depth", "1000000"),
        "dec_depth_1e6": sub("dec_depth", "1000000"),
        "dec_embed_dim_neg": sub("dec_embed_dim", "-64"),
        "enc_embed_dim_0": sub("enc_embed_dim", "0"),
        "enc_num_heads_0": sub("enc_num_heads", "0"),
        "heads_not_dividing": sub("enc_num_heads", "7"),
        "state_size_1e9": sub("state_size", "1000000000"),
        "patch_size_0": sub("patch_size", "0"),
        "img_size_huge": sub("img_size", "(1000000, 1000000)"),
        "depth_float": sub("enc_depth", "2.5"),
        "depth_string": sub("enc_depth", "'24'"),
        "depth_bool": sub("enc_depth", "True"),
        "depth_huge_int": sub("enc_depth", "9" * 5000),
        "mlp_ratio_nan": sub("mlp_ratio", "float('nan')"),
        "depth_mode_int": sub("depth_mode", "5"),
        "head_type_unknown": sub("head_type", "'resnet'"),
        "unknown_field": sub("wormhole", "1"),
        "call_injection": sub("enc_depth", "__import__('os').getpid()"),
        "lambda": sub("enc_depth", "(lambda: 1)()"),
        "attribute": sub("enc_depth", "os.sep"),
        "syntax_error": cfg[:-3],
        "empty": "",
        "other_model": "ResNet50()",
        "unary_chain": sub("enc_depth", "-" * 20000 + "1"),
        "nested_parens": sub("enc_depth", "(" * 5000 + "1" + ")" * 5000),
        "huge_tuple": sub("img_size", "(" + "1," * 30000 + ")"),
        "oversized_string": cfg + " " * (1 << 20),
        "ray_depth_neg": sub("ray_enc_depth", "-1"),
        "local_mem_0": sub("local_mem_size", "0"),
    }
    for name, text in configs.items():
        b.add_top("config_bombs", name, b.top(args={**b.extras["args"], "model": text}))
    b.add_top("config_bombs", "model_not_a_string", b.top(args={**b.extras["args"], "model": 12345}))
    b.add_top("config_bombs", "no_args", {"model": dict(b.state), "epoch": 0})

    # wrong dtypes: storage classes swapped, unknown ones
    for i, stype in enumerate(
        [
            "HalfStorage",
            "DoubleStorage",
            "LongStorage",
            "BoolStorage",
            "BFloat16Storage",
            "ComplexFloatStorage",
            "ByteStorage",
            "QuantizedStorage",
            "UntypedStorage",
        ]
    ):
        b.add_top("wrong_dtypes", stype, b.top(b.replace_tensor(big if i % 2 else second, stype=stype)))
    b.add_top(
        "wrong_dtypes", "all_half", b.top({k: dataclasses.replace(v, stype="HalfStorage") for k, v in b.state.items()})
    )

    # structure: not a state dict, entries that are not tensors, keys twice
    b.add_top("structure", "model_is_list", {"model": list(b.state), "args": namespace(b.extras["args"])})
    b.add_top("structure", "tensor_is_int", b.top({**b.state, big: 5}))
    b.add_top("structure", "key_not_str", b.top({**b.state, 7: b.state[big]}))
    b.add_top("structure", "module_prefix_twice", b.top({**b.state, "module." + big: b.state[big]}))
    b.add_top("structure", "missing_key", b.top({k: v for k, v in b.state.items() if k != second}))
    b.add_top("structure", "extra_key", b.top({**b.state, "wormhole.weight": b.state[big]}))
    b.add_top("structure", "top_is_int", 42)
    b.add("structure", "no_pickle", lambda: archive({k: v for k, v in b.records.items() if k != b.pkl_name}))
    b.add("structure", "byteorder_weird", lambda: archive({**b.records, b.prefix + "byteorder": b"middle"}))
    b.add("structure", "byteorder_big", lambda: archive({**b.records, b.prefix + "byteorder": b"big"}), expect="any")


def _patch_deflated(zip_bytes: bytes, name: str, payload: bytes, declared: int, real: bytes) -> bytes:
    """Rewrite one record of a zip as a raw DEFLATE stream ``payload`` that the directory says inflates to
    ``declared`` bytes (CRC of the real record, as a forger who keeps the old directory entry would)."""
    with zipfile.ZipFile(io.BytesIO(zip_bytes)) as zin:
        entries = [(i, zin.read(i.filename)) for i in zin.infolist()]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zout:
        for info, data in entries:
            if info.filename != name:
                zout.writestr(info, data)
                continue
            zi = zipfile.ZipInfo(name, (1980, 1, 1, 0, 0, 0))
            zi.compress_type = zipfile.ZIP_DEFLATED
            zout.writestr(zi, b"")  # placeholder, patched below
    out = bytearray(buf.getvalue())
    # splice: rebuild by hand to control sizes (local header + payload + directory entry)
    with zipfile.ZipFile(io.BytesIO(bytes(out))) as z2:
        info = z2.getinfo(name)
    crc = zlib.crc32(real)
    hdr = info.header_offset
    name_len, extra_len = struct.unpack("<HH", out[hdr + 26 : hdr + 30])
    start = hdr + 30 + name_len + extra_len
    # the placeholder's compressed data is 2 bytes ("\x03\x00"); replace it by the payload
    old_len = info.compress_size
    out[start : start + old_len] = payload
    shift = len(payload) - old_len
    struct.pack_into("<III", out, hdr + 14, crc, len(payload), declared)
    # fix the central directory: every later local header moved by `shift`
    eocd = out.rfind(b"PK\x05\x06")
    cd_size, cd_off = struct.unpack("<II", out[eocd + 12 : eocd + 20])
    cd_off += shift
    struct.pack_into("<I", out, eocd + 16, cd_off)
    pos = cd_off
    while out[pos : pos + 4] == b"PK\x01\x02":
        n_len, e_len, c_len = struct.unpack("<HHH", out[pos + 28 : pos + 34])
        (local,) = struct.unpack("<I", out[pos + 42 : pos + 46])
        entry_name = out[pos + 46 : pos + 46 + n_len].decode()
        if entry_name == name:
            struct.pack_into("<III", out, pos + 16, crc, len(payload), declared)
        elif local > hdr:
            struct.pack_into("<I", out, pos + 42, local + shift)
        pos += 46 + n_len + e_len + c_len
    return bytes(out)


def _mutations(b: _Builder, rng: random.Random) -> None:
    base = FIXTURE.read_bytes()
    pkl = b.records[b.pkl_name]
    eocd = base.rfind(b"PK\x05\x06")
    cd_size, cd_off = struct.unpack("<II", base[eocd + 12 : eocd + 20])

    # random byte flips in the pickle (the archive rewritten around it, so only the pickle is damaged)
    def flipped(data: bytes, flips) -> bytes:
        out = bytearray(data)
        for where, mask in flips:
            out[where] ^= mask
        return bytes(out)

    for i in range(40):
        flips = [(rng.randrange(len(pkl)), rng.randrange(1, 256)) for _ in range(rng.choice((1, 1, 2, 4, 16)))]
        b.add("pickle_flips", f"{i}", lambda flips=flips: b.with_pickle(flipped(pkl, flips)), expect="any")

    # random byte flips in the zip central directory (and its end record)
    for i in range(30):
        flips = [(rng.randrange(cd_off, len(base)), rng.randrange(1, 256)) for _ in range(rng.choice((1, 1, 2, 8)))]
        b.add("zip_directory_flips", f"{i}", lambda flips=flips: flipped(base, flips), expect="any")

    # flips in local headers and storage bytes (CRC must catch data damage)
    with zipfile.ZipFile(FIXTURE) as zf:
        infos = zf.infolist()
    for i in range(10):
        info = rng.choice(infos)
        flips = [
            (
                info.header_offset + rng.randrange(30 + len(info.filename) + max(info.compress_size, 1)),
                rng.randrange(1, 256),
            )
        ]
        b.add("local_record_flips", f"{i}", lambda flips=flips: flipped(base, flips), expect="any")

    # truncation at random offsets
    for i in range(20):
        cut = rng.randrange(1, len(base)) if i else len(base) - 1
        b.add("truncation", f"{i}", lambda cut=cut: base[:cut])

    # shuffled, duplicated, dropped and renamed records
    items = list(b.records.items())
    for i in range(4):
        rng.shuffle(items)
        b.add("record_shuffles", f"shuffled_{i}", lambda order=list(items): archive(dict(order)), expect="ok")

    def duplicated(order, name, data) -> bytes:
        import warnings

        buf = io.BytesIO()
        with warnings.catch_warnings(), zipfile.ZipFile(buf, "w") as zf:
            warnings.simplefilter("ignore")
            for n, d in order:
                zf.writestr(n, d)
            zf.writestr(name, data)
        return buf.getvalue()

    for i in range(6):
        name, data = rng.choice(items) if i else (b.pkl_name, pkl)
        b.add(
            "record_shuffles",
            f"duplicated_{i}",
            lambda order=list(items), name=name, data=(data[::-1] if i % 2 else data): duplicated(order, name, data),
        )
    for i in range(4):
        name = rng.choice([n for n in b.records if "/data/" in n])
        b.add("record_shuffles", f"dropped_{i}", lambda name=name: archive({n: d for n, d in items if n != name}))
    b.add(
        "record_shuffles",
        "renamed_prefix",
        lambda: archive({n.replace(b.prefix, "other/", 1): d for n, d in items}),
        expect="ok",
    )

    # pickle opcode mutations: delete, duplicate, swap, replace an opcode, change an integer argument
    ops = list(pickletools.genops(pkl))
    bounds = [(pos, (ops[j + 1][2] if j + 1 < len(ops) else len(pkl))) for j, (_, _, pos) in enumerate(ops)]
    codes = [bytes([c]) for c in range(256) if chr(c) in {o.code for o in pickletools.opcodes}]
    for i in range(40):
        j = rng.randrange(1, len(ops) - 1)
        lo, hi = bounds[j]
        kind = i % 5
        if kind == 0:
            data = pkl[:lo] + pkl[hi:]
        elif kind == 1:
            data = pkl[:hi] + pkl[lo:hi] + pkl[hi:]
        elif kind == 2:
            k = rng.randrange(1, len(ops) - 1)
            (a, ah), (c, ch) = sorted([bounds[j], bounds[k]])
            data = pkl[:a] + pkl[c:ch] + pkl[ah:c] + pkl[a:ah] + pkl[ch:] if ah <= c else pkl
        elif kind == 3:
            data = pkl[:lo] + rng.choice(codes) + pkl[lo + 1 :]
        else:
            ints = [j for j, (op, arg, _) in enumerate(ops) if op.name in ("BININT1", "BININT2", "BININT")]
            j = rng.choice(ints)
            lo, hi = bounds[j]
            ops[j][0]
            value = rng.choice([0, 1, 255, 65535, 2**31 - 1, rng.randrange(1 << (8 * (hi - lo - 1)))])
            value &= (1 << (8 * (hi - lo - 1))) - 1
            data = pkl[: lo + 1] + value.to_bytes(hi - lo - 1, "little") + pkl[hi:]
        b.add(
            "opcode_mutations",
            f"{i}_{['delete', 'duplicate', 'swap', 'replace', 'int'][kind]}",
            lambda data=data: b.with_pickle(data),
            expect="any",
        )


def generate(path=FIXTURE, seed=0) -> list[Case]:
    """All cases, deterministic for a given seed."""
    b = _Builder(path)
    _targeted(b)
    _mutations(b, random.Random(seed))
    return b.cases


# ---------------------------------------------------------------- the worker (runs in a subprocess)


def _status(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    return 0


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # resets VmHWM to the current RSS
        return True
    except OSError:
        return False


class CaseTimeout(BaseException):  # not an Exception: the reader's catch-all must not turn it into an error
    pass


def _classify(err: BaseException) -> str:
    from ttsa3r_convert.converter import ConversionError
    from ttsa3r_convert.errors import CheckpointError

    if isinstance(err, CheckpointError):
        return "checkpoint_error"
    if isinstance(err, ConversionError):
        return "conversion_error"
    try:
        from ttsa3r_jax.model.config import ConfigError
    except ImportError:  # before config errors had their own class
        ConfigError = ()
    if (ConfigError and isinstance(err, ConfigError)) or (not ConfigError and type(err) is ValueError):
        return "config_error"
    return "other"  # a plain ValueError from deep inside is a finding too


def worker(spec_json: str, results_jsonl: str, address_space: int, case_timeout: float) -> None:
    """Replay this worker's share of the cases (``spec["worker"]::spec["workers"]``), one file at a time under
    ``spec["tmp"]`` (written, run, deleted), then ``ttsa3r convert`` on the ``spec["cli"]`` cases."""
    import contextlib
    import gc
    import resource
    import signal
    import time
    import traceback

    resource.setrlimit(resource.RLIMIT_AS, (address_space, address_space))

    def on_alarm(*_):
        raise CaseTimeout()

    signal.signal(signal.SIGALRM, on_alarm)
    import numpy as np
    from flax.traverse_util import flatten_dict

    from ttsa3r_convert.converter import read_official, state_dict_to_params
    from ttsa3r_jax.app.cli import main as cli_main

    spec = json.loads(Path(spec_json).read_text())
    tmp = Path(spec["tmp"])
    cfg0, sd0, _ = read_official(FIXTURE)
    ref = flatten_dict(state_dict_to_params(sd0, cfg0)[0])  # also warms the abstract-tree cache
    del sd0
    cases = generate(seed=spec.get("seed", 0))
    by_name = {c.name: c for c in cases}
    with open(results_jsonl, "w") as out:
        for case in cases[spec["worker"] :: spec["workers"]]:
            path = tmp / f"{case.name}.pth"
            path.write_bytes(case.data)
            gc.collect()
            rss0 = _status("VmRSS")
            exact_peak = _reset_peak()
            t0 = time.perf_counter()
            result = {"name": case.name, "cls": case.cls, "expect": case.expect}
            signal.setitimer(signal.ITIMER_REAL, case_timeout)
            try:
                cfg, sd, _ = read_official(path)
                params, _ = state_dict_to_params(sd, cfg)
                flat = flatten_dict(params)
                well_formed = set(flat) == set(ref) and all(
                    flat[k].shape == ref[k].shape and flat[k].dtype == ref[k].dtype for k in ref
                )
                result.update(
                    outcome="ok",
                    well_formed=bool(well_formed),
                    identical=bool(well_formed and cfg == cfg0 and all(np.array_equal(flat[k], ref[k]) for k in ref)),
                )
                del params, flat, sd
            except CaseTimeout:
                result.update(outcome="timeout", message="")
            except BaseException as err:  # every other exception is a finding
                chain, e = [], err
                while e is not None and len(chain) < 8:
                    chain.append(type(e).__name__)
                    e = e.__cause__ if (e.__cause__ is not None or e.__suppress_context__) else e.__context__
                result.update(outcome=_classify(err), type=type(err).__name__, message=str(err)[:500], chain=chain)
                if result["outcome"] == "other":
                    result["traceback"] = traceback.format_exc()[-2000:]
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
            result["seconds"] = time.perf_counter() - t0
            result["peak_over_start"] = (_status("VmHWM") - rss0) if exact_peak else None
            path.unlink()
            out.write(json.dumps(result) + "\n")
            out.flush()
        # the command line on a few hostile files: one error line, exit 2, no output directory
        for name in spec.get("cli", []):
            path, dst = tmp / f"{name}.pth", tmp / f"out_{name}"
            path.write_bytes(by_name[name].data)
            err = io.StringIO()
            t0 = time.perf_counter()
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                rc = cli_main(["convert", str(path), str(dst), "--quiet"])
            out.write(
                json.dumps(
                    {
                        "cli": name,
                        "rc": rc,
                        "stderr": err.getvalue(),
                        "dst_exists": dst.exists(),
                        "seconds": time.perf_counter() - t0,
                    }
                )
                + "\n"
            )
            out.flush()
            path.unlink()


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "worker":
        worker(sys.argv[2], sys.argv[3], int(sys.argv[4]), float(sys.argv[5]))
    else:
        cases = generate()
        by_class: dict[str, int] = {}
        for c in cases:
            by_class[c.cls] = by_class.get(c.cls, 0) + 1
        print(len(cases), by_class)
