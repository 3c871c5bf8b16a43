"""Tests for ttsa3r_convert.pth_reader: torch-free checkpoint reading, bit-exact against torch.load, and refusal of
bad files."""

import argparse
import collections
import json
import os
import pickle
import re
import struct
import subprocess
import sys
import types
import zipfile
from pathlib import Path

import ml_dtypes
import numpy as np
import pytest

from ttsa3r_convert.pth_reader import Checkpoint, CheckpointError, PickledObject, read_checkpoint

FIXTURES = Path(__file__).parent / "fixtures"
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def torch():
    return pytest.importorskip("torch")


def _torch_np(t):
    """A torch tensor as numpy with the same dtype (bfloat16 via ml_dtypes)."""
    import torch

    t = t.detach()
    if t.dtype == torch.bfloat16:
        return t.contiguous().view(torch.int16).numpy().view(ml_dtypes.bfloat16)
    return t.contiguous().numpy()


def _assert_bit_equal(ours: np.ndarray, ref: np.ndarray, key: str):
    assert ours.dtype == ref.dtype, key
    assert ours.shape == ref.shape, key
    assert ours.tobytes() == ref.tobytes(), f"{key}: values differ"
    if ref.dtype != ml_dtypes.bfloat16:
        assert np.array_equal(ours, ref, equal_nan=ref.dtype.kind in "fc"), key
    # zero-copy: a read-only view of the memory-mapped record (or an own copy where bytes had to be swapped)
    assert not ours.flags.writeable or ours.flags.owndata, key


def _readme_configs() -> list[str]:
    text = (FIXTURES / "OFFICIAL_README.md").read_text()
    return re.findall(r"Model configuration \(exact string stored in the checkpoint\)\s*```\s*\n(.*?)\n```", text)


def _rewrite_zip(src, dst, transform):
    """Copy a zip record by record; transform(name, data) returns new bytes or None to drop the record."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w", zipfile.ZIP_STORED) as zout:
        for name in zin.namelist():
            data = transform(name, zin.read(name))
            if data is not None:
                zout.writestr(name, data)


def _write_archive(path, records: dict[str, bytes]):
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        for name, data in records.items():
            zf.writestr(name, data)


# ---------------------------------------------------------------- official fixtures


@pytest.mark.parametrize("name, config_index", [("tiny_dpt", 0), ("tiny_linear", 1)])
def test_fixture_matches_torch_load(torch, name, config_index):
    path = FIXTURES / f"{name}.pth"
    with torch.serialization.safe_globals([argparse.Namespace]):
        ref = torch.load(path, map_location="cpu", weights_only=True)
    ckpt = read_checkpoint(path)
    assert isinstance(ckpt, Checkpoint)
    assert list(ckpt.state_dict) == list(ref["model"])
    for key, tensor in ref["model"].items():
        _assert_bit_equal(ckpt.state_dict[key], _torch_np(tensor), key)
    configs = _readme_configs()
    assert len(configs) == 2
    assert ckpt.model_config == configs[config_index] == ref["args"].model
    assert ckpt.extras["epoch"] == 0
    assert ckpt.extras["args"] == vars(ref["args"])


def test_tiny_dpt_matches_manifest():
    manifest = json.loads((FIXTURES / "tiny_dpt_weights_manifest.json").read_text())
    ckpt = read_checkpoint(FIXTURES / "tiny_dpt.pth")
    assert ckpt.model_config == manifest["config"]
    assert list(ckpt.state_dict) == list(manifest["keys"])
    assert len(ckpt.state_dict) == manifest["n_state_dict_keys"] == 600
    distinct = [ckpt.state_dict[k] for k, v in manifest["keys"].items() if not v["alias_of"]]
    assert sum(a.size for a in distinct) == manifest["n_params"]
    worst_rel = 0.0
    for key, info in manifest["keys"].items():
        arr = ckpt.state_dict[key]
        assert list(arr.shape) == info["shape"] and str(arr.dtype) == info["dtype"], key
        values = arr.astype(np.float64)
        for got, want in ((values.sum(), info["sum"]), (np.square(values).sum(), info["sumsq"])):
            rel = abs(got - want) / max(abs(want), 1e-12)
            worst_rel = max(worst_rel, rel)
            assert rel < 1e-9, (key, got, want)
        if info["alias_of"]:
            assert np.array_equal(arr, ckpt.state_dict[info["alias_of"]]), key
    assert worst_rel < 1e-9


def test_aliased_and_overlapping_tensors_are_read_only_views():
    """Tensors are zero-copy views of the mapped file, so aliases share memory; none of them can be written."""
    manifest = json.loads((FIXTURES / "tiny_dpt_weights_manifest.json").read_text())
    ckpt = read_checkpoint(FIXTURES / "tiny_dpt.pth")
    key, other = next((k, v["alias_of"]) for k, v in manifest["keys"].items() if v["alias_of"])
    a, b = ckpt.state_dict[key], ckpt.state_dict[other]
    assert np.array_equal(a, b)
    before = b.copy()
    with pytest.raises(ValueError, match="read-only"):
        a += 1.0
    assert np.array_equal(b, before)
    # Strided pool windows overlap their own rows: row 1 starts stride0 elements after row 0.
    strided = next(k for k, v in manifest["layout"].items() if v["stride0"])
    w = ckpt.state_dict[strided].reshape(ckpt.state_dict[strided].shape[0], -1)
    s0 = manifest["layout"][strided]["stride0"]
    assert s0 < w.shape[1] and np.array_equal(w[0, s0:], w[1, : w.shape[1] - s0])


# ---------------------------------------------------------------- synthetic checkpoints


def _synthetic_tensors(torch):
    base = torch.arange(24, dtype=torch.float32).reshape(4, 6) * 0.37 - 2.0
    g = torch.Generator().manual_seed(0)
    tensors = {
        "module.base": base,
        "module.transposed": base.t(),
        "module.offset_view": base.reshape(-1)[5:17].reshape(3, 4),
        "module.overlap": torch.as_strided(base, (3, 4), (2, 1), 3),
        "module.half": torch.randn(3, 5, generator=g).half(),
        "module.bf16": torch.randn(7, generator=g).to(torch.bfloat16),
        "module.int64": torch.tensor([0, -3, 2**40, -(2**62), 2**63 - 1], dtype=torch.int64),
        "module.int32": torch.tensor([[1, -2], [3, 2**31 - 1]], dtype=torch.int32),
        "module.uint8": torch.tensor([0, 7, 255], dtype=torch.uint8),
        "module.bool": torch.tensor([[True, False, True]]),
        "module.float64": torch.randn(2, 3, generator=g, dtype=torch.float64),
        "module.scalar": torch.tensor(3.5),
        "module.empty": torch.zeros(0, 3),
        "module.param": torch.nn.Parameter(torch.randn(2, 2, generator=g)),
    }
    assert not tensors["module.transposed"].is_contiguous()
    assert tensors["module.offset_view"].storage_offset() == 5
    assert tensors["module.scalar"].dim() == 0
    return tensors


def test_synthetic_module_prefix_dtypes_and_views(torch, tmp_path):
    tensors = _synthetic_tensors(torch)
    path = tmp_path / "synthetic.pth"
    torch.save({"model": tensors, "args": {"model": "Net(width=3)"}, "epoch": 7, "best": 0.25}, path)
    ckpt = read_checkpoint(path)
    assert list(ckpt.state_dict) == [k[len("module.") :] for k in tensors]
    for key, tensor in tensors.items():
        _assert_bit_equal(ckpt.state_dict[key[len("module.") :]], _torch_np(tensor), key)
    assert ckpt.state_dict["bf16"].dtype == ml_dtypes.bfloat16
    assert ckpt.state_dict["scalar"].shape == () and ckpt.state_dict["scalar"] == 3.5
    assert ckpt.model_config == "Net(width=3)"
    assert ckpt.extras == {"args": {"model": "Net(width=3)"}, "epoch": 7, "best": 0.25}


def test_top_level_state_dict(torch, tmp_path):
    tensors = {"module.w": torch.ones(2, 3), "b": torch.arange(3)}
    path = tmp_path / "bare.pth"
    torch.save(collections.OrderedDict(tensors), path)
    ckpt = read_checkpoint(path)
    assert list(ckpt.state_dict) == ["w", "b"]
    assert ckpt.model_config is None and ckpt.extras == {}
    _assert_bit_equal(ckpt.state_dict["b"], np.arange(3, dtype=np.int64), "b")


def test_extras_plain_data_and_inert_records(torch, tmp_path):
    path = tmp_path / "extras.pth"
    torch.save(
        {
            "model": {"w": torch.zeros(1)},
            "tags": {"a", "b"},
            "blob": b"\x00\xffab",
            "z": 1 + 2j,
            "device": torch.device("cpu"),
            "ns": argparse.Namespace(lr=0.5, steps=[1, 2]),
        },
        path,
    )
    extras = read_checkpoint(path).extras
    assert extras["tags"] == {"a", "b"} and extras["blob"] == b"\x00\xffab" and extras["z"] == 1 + 2j
    assert extras["ns"] == {"lr": 0.5, "steps": [1, 2]}
    device = extras["device"]
    assert isinstance(device, PickledObject)
    assert (device.module, device.name, device.args) == ("torch", "device", ("cpu",))


def _fake_class(module: str, qualname: str) -> type:
    cls = type(qualname, (), {})
    cls.__module__, cls.__qualname__ = module, qualname
    return cls


def test_hydra_dictconfig_args_without_omegaconf(torch, tmp_path, monkeypatch):
    dict_config = _fake_class("omegaconf.dictconfig", "DictConfig")
    any_node = _fake_class("omegaconf.nodes", "AnyNode")
    metadata = _fake_class("omegaconf.base", "ContainerMetadata")
    config_string = "ARCroco3DStereo(ARCroco3DStereoConfig(state_size=8, head_type='linear'))"

    def node(value, parent):
        n = any_node()
        n._val, n._parent, n._metadata = value, parent, metadata()
        return n

    cfg, train = dict_config(), dict_config()
    train.__dict__.update(_content={"lr": node(1e-4, train)}, _parent=cfg, _metadata=metadata())
    cfg.__dict__.update(
        _content={"model": node(config_string, cfg), "seed": node(5, cfg), "train": train},
        _parent=None,
        _metadata=metadata(),
    )
    path = tmp_path / "hydra.pth"
    with monkeypatch.context() as m:  # the fake omegaconf exists only while saving
        for mod_name, cls in (
            ("omegaconf.dictconfig", dict_config),
            ("omegaconf.nodes", any_node),
            ("omegaconf.base", metadata),
        ):
            m.setitem(sys.modules, mod_name, types.SimpleNamespace(**{cls.__qualname__: cls}))
        m.setitem(sys.modules, "omegaconf", types.ModuleType("omegaconf"))
        torch.save({"model": {"w": torch.ones(2)}, "args": cfg, "epoch": 3}, path)
    assert not any(name.startswith("omegaconf") for name in sys.modules)
    ckpt = read_checkpoint(path)
    assert ckpt.model_config == config_string
    assert ckpt.extras["args"] == {"model": config_string, "seed": 5, "train": {"lr": 1e-4}}
    assert ckpt.extras["epoch"] == 3
    assert not any(name.startswith("omegaconf") for name in sys.modules)


@pytest.mark.parametrize("itemsize", [2, 4])
def test_big_endian_byteorder_record(torch, tmp_path, itemsize):
    if itemsize == 2:
        tensors = {
            "h": torch.randn(4, 3).half().t(),
            "bf": torch.randn(5).to(torch.bfloat16),
            "s": torch.tensor(-1.25, dtype=torch.float16),
        }
    else:
        tensors = {
            "f": torch.randn(3, 4).t(),
            "i": torch.tensor([1, -2, 2**30], dtype=torch.int32),
            "c": torch.tensor([1 + 2j, -3.5j], dtype=torch.complex64),
            "s": torch.tensor(2.5),
        }
    little, big = tmp_path / "little.pth", tmp_path / "big.pth"
    torch.save(tensors, little)

    def to_big(name, data):
        if name.endswith("/byteorder"):
            return b"big"
        if "/data/" in name:
            return np.frombuffer(data, dtype=f"<u{itemsize}").astype(f">u{itemsize}").tobytes()
        return data

    _rewrite_zip(little, big, to_big)
    ckpt = read_checkpoint(big)
    for key, tensor in tensors.items():
        _assert_bit_equal(ckpt.state_dict[key], _torch_np(tensor), key)


# ---------------------------------------------------------------- bad inputs


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="not found.*nope.pth"):
        read_checkpoint(tmp_path / "nope.pth")


def test_random_bytes(tmp_path):
    path = tmp_path / "random.pth"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(CheckpointError, match="random.pth: not a zip archive"):
        read_checkpoint(path)


def test_truncated_checkpoint(tmp_path):
    data = (FIXTURES / "tiny_dpt.pth").read_bytes()
    path = tmp_path / "truncated.pth"
    path.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.raises(CheckpointError, match="truncated.pth: truncated or corrupt zip"):
        read_checkpoint(path)


def test_corrupted_storage_bytes(tmp_path):
    src = FIXTURES / "tiny_linear.pth"
    with zipfile.ZipFile(src) as zf:
        info = max(zf.infolist(), key=lambda i: i.file_size)
    data = bytearray(src.read_bytes())
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra) + 64
    data[start : start + 16] = bytes(16)  # central directory intact, CRC of that record now wrong
    path = tmp_path / "corrupt.pth"
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupt.pth: corrupt checkpoint.*CRC"):
        read_checkpoint(path)


def test_zip_without_data_pkl(tmp_path):
    path = tmp_path / "nopkl.pth"
    _rewrite_zip(FIXTURES / "tiny_linear.pth", path, lambda n, d: None if n.endswith("data.pkl") else d)
    with pytest.raises(CheckpointError, match="nopkl.pth: zip archive has no data.pkl"):
        read_checkpoint(path)


def test_missing_storage_record(tmp_path):
    path = tmp_path / "nostorage.pth"
    _rewrite_zip(FIXTURES / "tiny_linear.pth", path, lambda n, d: None if n.endswith("/data/3") else d)
    with pytest.raises(CheckpointError, match=r"nostorage.pth: missing storage record 'tiny_linear/data/3'"):
        read_checkpoint(path)


def _crafted_tensor_pickle(torch, size, stride, offset=0, numel=4):
    """A hand-built checkpoint pickle: one tensor over storage '0' with the given geometry."""

    class StorageRef:
        pass

    class Tensor:
        def __reduce__(self):
            return (
                torch._utils._rebuild_tensor_v2,
                (StorageRef(), offset, size, stride, False, collections.OrderedDict()),
            )

    class Pickler(pickle.Pickler):
        def persistent_id(self, obj):
            return ("storage", torch.FloatStorage, "0", "cpu", numel) if isinstance(obj, StorageRef) else None

    import io

    buf = io.BytesIO()
    Pickler(buf, protocol=2).dump({"model": {"t": Tensor()}})
    return buf.getvalue()


def test_crafted_view_geometry(torch, tmp_path):
    storage = np.arange(4, dtype="<f4").tobytes()
    good, bad = tmp_path / "good.pth", tmp_path / "bad.pth"
    _write_archive(good, {"x/data.pkl": _crafted_tensor_pickle(torch, (2, 2), (1, 2)), "x/data/0": storage})
    assert np.array_equal(read_checkpoint(good).state_dict["t"], np.array([[0, 2], [1, 3]], np.float32))
    _write_archive(bad, {"x/data.pkl": _crafted_tensor_pickle(torch, (3, 2), (2, 1)), "x/data/0": storage})
    with pytest.raises(
        CheckpointError, match="bad.pth: tensor 't': tensor view needs 6 elements but its storage holds 4"
    ):
        read_checkpoint(bad)
    short = tmp_path / "short.pth"
    _write_archive(short, {"x/data.pkl": _crafted_tensor_pickle(torch, (2,), (1,)), "x/data/0": storage[:8]})
    with pytest.raises(CheckpointError, match="short.pth: storage record '0' has 8 bytes, expected 16"):
        read_checkpoint(short)


class _Evil:
    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


@pytest.mark.parametrize("kind", ["os.system", "builtins.eval", "builtins.exec", "subprocess.call", "builtins.getattr"])
def test_malicious_pickle_is_refused(tmp_path, kind):
    target = tmp_path / "pwned"
    code = f"open({str(target)!r}, 'w').close()"
    evil = {
        "os.system": _Evil(os.system, f"touch {target}"),
        "builtins.eval": _Evil(eval, code),
        "builtins.exec": _Evil(exec, code),
        "subprocess.call": _Evil(subprocess.call, ["touch", str(target)]),
        "builtins.getattr": _Evil(getattr, _Evil(__import__, "os"), "system"),
    }[kind]
    path = tmp_path / "evil.pth"
    _write_archive(
        path,
        {
            "archive/data.pkl": pickle.dumps({"model": {"w": evil}, "epoch": 1}, protocol=2),
            "archive/byteorder": b"little",
        },
    )
    with pytest.raises(CheckpointError, match="evil.pth: refusing to load: the pickle references"):
        read_checkpoint(path)
    assert not target.exists()


def test_unknown_global_becomes_inert_record(tmp_path):
    def unicode(s):
        return b"X" + struct.pack("<I", len(s)) + s.encode()

    # {'model': {}, 'extra': shady_pkg.payload.run('rm -rf /')} written opcode by opcode.
    body = (
        b"\x80\x02}("
        + unicode("model")
        + b"}"
        + unicode("extra")
        + b"cshady_pkg.payload\nrun\n"
        + unicode("rm -rf /")
        + b"\x85R"
        + b"u."
    )
    path = tmp_path / "shady.pth"
    _write_archive(path, {"archive/data.pkl": body})
    ckpt = read_checkpoint(path)
    record = ckpt.extras["extra"]
    assert isinstance(record, PickledObject)
    assert (record.module, record.name, record.args) == ("shady_pkg.payload", "run", ("rm -rf /",))
    assert ckpt.state_dict == {} and ckpt.model_config is None
    assert "shady_pkg" not in sys.modules and "shady_pkg.payload" not in sys.modules


def test_reader_never_imports_torch():
    code = (
        "import sys; from ttsa3r_convert.pth_reader import read_checkpoint; "
        f"c = read_checkpoint({str(FIXTURES / 'tiny_linear.pth')!r}); "
        "assert len(c.state_dict) == 408; assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=120)


class _Alloc:
    """Pickles as ``builtins.<name>(arg)``: what a hostile checkpoint would put inside its args."""

    def __init__(self, name, arg):
        self.name, self.arg = name, arg

    def __reduce__(self):
        import builtins

        return (getattr(builtins, self.name), (self.arg,))


class _ListOfRange:
    def __reduce__(self):
        return (list, (range(2**28),))


@pytest.mark.parametrize(
    "obj,needle",
    [
        (_Alloc("bytearray", 2**31), "bytearray"),
        (_Alloc("bytes", 2**31), "bytes"),
        (_ListOfRange(), "range"),
        (_Alloc("range", 2**40), "range"),
    ],
)
def test_pickled_allocations_are_bounded(tmp_path, obj, needle):
    import resource
    import time

    path = tmp_path / "alloc.pth"
    data = pickle.dumps({"model": {}, "args": obj}, protocol=2)
    _write_archive(path, {"x/data.pkl": data})
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    with pytest.raises(CheckpointError, match=f"refusing to load: the pickle builds {needle}"):
        read_checkpoint(path)
    assert time.perf_counter() - t0 < 2.0
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100 * 1024  # < 100 MiB more


def test_small_pickled_containers_still_load(tmp_path):
    path = tmp_path / "small.pth"
    data = pickle.dumps({"model": {}, "args": {"tags": list(range(10)), "blob": bytearray(8)}}, protocol=2)
    _write_archive(path, {"x/data.pkl": data})
    ckpt = read_checkpoint(path)
    assert ckpt.extras["args"]["tags"] == list(range(10)) and ckpt.extras["args"]["blob"] == bytearray(8)


# ---------------------------------------------------------------- one budget for everything the pickle builds


class _ManyBuffers:
    """``[bytearray(2**20)] * n`` spelled as n separate calls: each under MAX_PICKLED_ITEMS, together past the cap."""

    def __init__(self, n):
        self.n = n

    def __reduce__(self):
        return (tuple, ([_Alloc("bytearray", 2**20) for _ in range(self.n)],))


def _memo_bomb() -> bytes:
    # PROTO 2, EMPTY_LIST, LONG_BINPUT 2**31 - 1 (the C unpickler would grow its memo array to 16 GiB), STOP
    return b"\x80\x02]r" + struct.pack("<I", 2**31 - 1) + b"."


def _dup_bomb(n) -> bytes:
    # a list of n references to one string: 1 byte of pickle ('2' = DUP) per 8-byte slot, then APPENDS
    return b"\x80\x02]X\x01\x00\x00\x00a(" + b"2" * n + b"e."


@pytest.mark.parametrize("case", ["many_buffers", "memo_bomb", "dup_bomb", "str_of_list"])
def test_total_pickle_allocation_is_capped(tmp_path, case):
    import resource
    import time

    from ttsa3r_convert.pth_reader import MAX_PICKLE_ALLOCATION, MAX_PICKLED_ITEMS

    if case == "many_buffers":
        n = MAX_PICKLE_ALLOCATION // MAX_PICKLED_ITEMS + 8  # every single buffer is allowed, their sum is not
        data = pickle.dumps({"model": {}, "args": _ManyBuffers(n)}, protocol=2)
    elif case == "memo_bomb":
        data = _memo_bomb()
    elif case == "dup_bomb":
        data = _dup_bomb(MAX_PICKLE_ALLOCATION // 128 + 1000)  # one more DUP than the budget's opcodes
    else:  # str() of a list of 2**19 references to a 2**19-character string would be 2**38 characters
        big = "x" * 2**19
        body = pickle.dumps([big] * 2**19, protocol=2)[2:-1]  # the list, memoised string referenced by BINGET
        data = b"\x80\x02}(X\x05\x00\x00\x00modelN" + b"X\x04\x00\x00\x00argsc__builtin__\nstr\n" + body + b"\x85Ru."
    path = tmp_path / "bomb.pth"
    _write_archive(path, {"x/data.pkl": data})
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    with pytest.raises(CheckpointError) as err:
        read_checkpoint(path)
    elapsed = time.perf_counter() - t0
    msg = str(err.value)
    if case == "str_of_list":
        assert "refusing to load: the pickle builds str() of a list" in msg
    else:
        assert (
            f"refusing to load: the pickle allocates more than {MAX_PICKLE_ALLOCATION >> 20} MiB "
            "(MAX_PICKLE_ALLOCATION" in msg
        ), msg
    assert "MemoryError" not in msg and not isinstance(err.value.__cause__, MemoryError)
    assert elapsed < 15.0, elapsed
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 400 * 1024  # < 400 MiB more (KiB units)


def test_pickle_allocation_of_a_released_checkpoint_is_small():
    """The budget is three orders of magnitude above what a real checkpoint's pickle costs."""
    from ttsa3r_convert.pth_reader import MAX_PICKLE_ALLOCATION, _Budget, _charge_opcodes

    with zipfile.ZipFile(FIXTURES / "tiny_dpt.pth") as zf:
        data = zf.read("tiny_dpt/data.pkl")
    budget = _Budget()
    _charge_opcodes(data, budget)
    assert 0 < budget.used < MAX_PICKLE_ALLOCATION / 50, budget.used


def test_oversized_or_inflating_pickle_record_is_refused_unread(tmp_path):
    from ttsa3r_convert.pth_reader import MAX_PICKLE_BYTES

    path = tmp_path / "deflated.pth"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:  # inflates to 65 MiB from ~65 KB
        zf.writestr("x/data.pkl", b"\x80\x02N" + b"0" * (MAX_PICKLE_BYTES + 2) + b".")
    with pytest.raises(CheckpointError, match="record 'x/data.pkl' declares .* bytes"):
        read_checkpoint(path)


def test_overlapping_and_duplicated_records_are_refused(tmp_path, torch):
    storage = np.arange(4, dtype="<f4").tobytes()
    dup = tmp_path / "dup.pth"
    with zipfile.ZipFile(dup, "w") as zf:
        zf.writestr("x/data.pkl", _crafted_tensor_pickle(torch, (2, 2), (1, 2)))
        zf.writestr("x/data/0", storage)
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            zf.writestr("x/data/0", storage[::-1])
    with pytest.raises(CheckpointError, match="record 'x/data/0' appears twice"):
        read_checkpoint(dup)


def test_extras_tensors_are_views_not_copies(torch, tmp_path):
    """A tensor outside the state dict is a read-only view too: an amplifying view is never materialised."""
    path = tmp_path / "extras_view.pth"
    base = torch.arange(8192, dtype=torch.float32)  # viewed as 4096 x 4096 (64 MiB) over 32 KiB
    torch.save({"model": {"w": base}, "optimizer": {"m": torch.as_strided(base, (4096, 4096), (1, 1))}}, path)
    ckpt = read_checkpoint(path)
    m = ckpt.extras["optimizer"]["m"]
    assert m.shape == (4096, 4096) and not m.flags.writeable and not m.flags.owndata
    assert m[3, 4] == 7.0 and m[4095, 4095] == 8190.0


def test_zip_directory_bomb_is_refused_before_parsing(tmp_path, monkeypatch):
    """A directory of more records than any checkpoint has (zipfile would build an object for each) is refused from
    its end record; here with the limit lowered to 1000 so the archive is quick to write."""
    import ttsa3r_convert.pth_reader as reader

    path = tmp_path / "dirbomb.pth"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("x/data.pkl", pickle.dumps({"model": {}}, protocol=2))
        for i in range(1010):
            zf.writestr(f"x/data/{i}", b"")
    assert read_checkpoint(path).state_dict == {}
    monkeypatch.setattr(reader, "MAX_RECORDS", 1000)
    with pytest.raises(CheckpointError, match=r"dirbomb.pth: zip directory declares 1011 records"):
        read_checkpoint(path)
    data = bytearray(path.read_bytes())  # a directory size beyond MAX_DIRECTORY_BYTES in the end record
    data[-10:-6] = struct.pack("<I", reader.MAX_DIRECTORY_BYTES + 1)
    path.write_bytes(bytes(data))
    monkeypatch.setattr(reader, "MAX_RECORDS", 1 << 17)
    with pytest.raises(CheckpointError, match=r"records in 16777217 bytes"):
        read_checkpoint(path)


def test_compressed_record_must_declare_its_storage_size(torch, tmp_path):
    storage = np.arange(4, dtype="<f4").tobytes()
    pkl = _crafted_tensor_pickle(torch, (2, 2), (1, 2))
    ok, bad = tmp_path / "deflated_ok.pth", tmp_path / "deflated_bad.pth"
    with zipfile.ZipFile(ok, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("x/data.pkl", pkl)
        zf.writestr("x/data/0", storage)
    assert np.array_equal(read_checkpoint(ok).state_dict["t"], np.array([[0, 2], [1, 3]], np.float32))
    with zipfile.ZipFile(bad, "w", zipfile.ZIP_DEFLATED) as zf:  # inflates to 1 MiB for a 16-byte storage
        zf.writestr("x/data.pkl", pkl)
        zf.writestr("x/data/0", storage + bytes(1 << 20))
    with pytest.raises(
        CheckpointError, match="compressed storage record '0' declares 1048592 bytes but its storage holds 16"
    ):
        read_checkpoint(bad)
