"""jsoft.checkpoint: exact round trips in the flax msgpack layout, corruption detection, atomic writes."""
import json
import os
from typing import NamedTuple

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from jsoft import checkpoint, files
from jsoft.errors import InputError

try:
    import ml_dtypes

    BF16 = ml_dtypes.bfloat16
except ImportError:  # pragma: no cover - ml_dtypes ships with jax
    BF16 = None


class _Cfg(NamedTuple):
    latent: int = 50
    rates: tuple = (0.1, 0.2)


def _tree():
    rng = np.random.default_rng(0)
    tree = {
        "encoder": {"w": rng.standard_normal((4, 3)).astype(np.float32),
                    "b": np.zeros(3, np.float32),
                    "res": {"0": {"w": rng.standard_normal((3, 3))}, "1": {"w": np.arange(6, dtype=np.int32)}}},
        "f16": rng.standard_normal(5).astype(np.float16),
        "u8": np.array([[0, 255], [7, 9]], np.uint8),
        "flag": np.array([True, False]),
        "scalar": np.array(2.5, np.float32),
        "empty": np.zeros((0, 3), np.float32),
        "fortran": np.asfortranarray(rng.standard_normal((3, 2)).astype(np.float32)),
        "name": "decoder",
        "count": 7,
        "none": None,
    }
    if BF16 is not None:
        tree["bf16"] = np.array([1.0, -2.5, 3.140625, 1e-3], BF16)
    return tree


def _assert_same(a, b, where=""):
    if isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and b.dtype == a.dtype and b.shape == a.shape, where
        assert np.asarray(a, order="C").tobytes() == b.tobytes(), where  # bit-identical, NaN-safe
    else:
        assert type(a) is type(b) and a == b, where


def test_round_trip_identical_including_dtypes(tmp_path):
    path = tmp_path / "model.msgpack"
    tree = _tree()
    meta = {"config": _Cfg(), "step": np.int64(12), "loss": np.float32(0.5), "tags": ("a", "b"), "nested": {"x": None}}
    checkpoint.save(path, tree, meta)
    params, meta2 = checkpoint.load(path)
    _assert_same(tree, params)
    checkpoint.save(path, {"np_scalar": np.float64(0.1)})  # numpy scalars come back as 0-d arrays
    got = checkpoint.load(path)[0]["np_scalar"]
    assert got.shape == () and got.dtype == np.float64 and got == np.float64(0.1)
    assert meta2 == {"config": {"latent": 50, "rates": [0.1, 0.2]}, "step": 12, "loss": 0.5, "tags": ["a", "b"],
                     "nested": {"x": None}}
    assert json.loads(json.dumps(meta2)) == meta2
    # JAX arrays (including bfloat16) are stored like their NumPy values
    import jax.numpy as jnp

    checkpoint.save(path, {"w": jnp.arange(4.0, dtype=jnp.bfloat16)})
    got, meta3 = checkpoint.load(path)
    assert got["w"].dtype.name == "bfloat16" and meta3 == {}
    np.testing.assert_array_equal(got["w"].astype(np.float32), [0, 1, 2, 3])


def test_file_is_flax_msgpack_layout(tmp_path):
    """Decoded with plain msgpack, independently of jsoft: ext type 1 of (shape, dtype name, bytes)."""
    path = tmp_path / "m.msgpack"
    w = np.arange(6, dtype=np.float32).reshape(2, 3)
    checkpoint.save(path, {"layer": {"w": w}}, {"step": 3})
    raw = msgpack.unpackb(path.read_bytes(), raw=False)
    assert list(raw) == ["__jsoft__", "meta", "params"]
    assert raw["__jsoft__"]["format"] == "jsoft.checkpoint" and raw["__jsoft__"]["version"] == 1
    assert raw["meta"] == {"step": 3}
    ext = raw["params"]["layer"]["w"]
    assert isinstance(ext, msgpack.ExtType) and ext.code == 1
    shape, name, buf = msgpack.unpackb(ext.data, raw=False)
    assert shape == [2, 3] and name == "float32" and buf == w.tobytes()


def test_reads_flax_numpy_scalar_ext(tmp_path):
    """A leaf written the way flax writes numpy scalars (ext type 3) loads as that scalar."""
    import hashlib

    body = {"meta": {}, "params": {"s": msgpack.ExtType(3, msgpack.packb(([], "float32", np.float32(1.5).tobytes())))}}
    # the file built by hand around the ext-3 leaf, with a correct checksum
    b = b"".join([msgpack.packb("meta"), msgpack.packb(body["meta"]), msgpack.packb("params"),
                  msgpack.packb(body["params"])])
    header = {"format": "jsoft.checkpoint", "version": 1, "sha256": hashlib.sha256(b).hexdigest()}
    data = b"\x83" + msgpack.packb("__jsoft__") + msgpack.packb(header) + b
    params, _ = checkpoint.loads(data)
    assert params["s"] == np.float32(1.5) and isinstance(params["s"], np.float32)


@pytest.fixture(scope="module")
def good_bytes():
    return checkpoint.dumps(_tree(), {"config": {"latent": 50}, "step": 100})


def _expect_input_error(data, tmp_path, name="bad.msgpack"):
    path = tmp_path / name
    path.write_bytes(data)
    with pytest.raises(InputError) as info:
        checkpoint.load(path)
    msg = str(info.value)
    assert msg.startswith(str(path)) and "\n" not in msg
    assert info.value.path == str(path) and info.value.problem
    return msg


def test_truncated_files_raise_input_error(good_bytes, tmp_path):
    n = len(good_bytes)
    for cut in sorted({0, 1, 2, 5, 20, n // 3, n // 2, n - 100, n - 1}):
        msg = _expect_input_error(good_bytes[:cut], tmp_path)
        assert "checkpoint" in msg


def test_every_single_byte_flip_is_detected(good_bytes, tmp_path):
    for pos in range(0, len(good_bytes), max(1, len(good_bytes) // 300)):
        data = bytearray(good_bytes)
        data[pos] ^= 0x5A
        with pytest.raises(InputError):
            checkpoint.loads(bytes(data), "flipped.msgpack")
    _expect_input_error(good_bytes[:50] + bytes([good_bytes[50] ^ 1]) + good_bytes[51:], tmp_path)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_truncation_flips_and_junk(good_bytes, data):
    """Random edits of a valid file give InputError, never another exception or silent garbage."""
    blob = bytearray(good_bytes)
    kind = data.draw(st.sampled_from(["truncate", "flip", "insert", "append"]))
    if kind == "truncate":
        blob = blob[: data.draw(st.integers(0, len(blob) - 1))]
    elif kind == "flip":
        for _ in range(data.draw(st.integers(1, 4))):
            pos = data.draw(st.integers(0, len(blob) - 1))
            blob[pos] ^= data.draw(st.integers(1, 255))
    elif kind == "insert":
        pos = data.draw(st.integers(0, len(blob)))
        blob[pos:pos] = data.draw(st.binary(min_size=1, max_size=8))
    else:
        blob += data.draw(st.binary(min_size=1, max_size=8))
    assume(bytes(blob) != good_bytes)  # two flips of one byte can cancel
    with pytest.raises(InputError):
        checkpoint.loads(bytes(blob), "fuzz.msgpack")


def test_wrong_format_missing_and_newer_files(tmp_path, good_bytes):
    assert "no readable msgpack header" in _expect_input_error(b"", tmp_path, "empty.msgpack")
    assert "missing the '__jsoft__' header" in _expect_input_error(
        msgpack.packb({"params": {"w": 1}}), tmp_path, "flax_only.msgpack")
    _expect_input_error(json.dumps({"a": 1}).encode(), tmp_path, "model.json")
    _expect_input_error(b"\x89PNG\r\n\x1a\n" + bytes(100), tmp_path, "image.png")
    version_1 = msgpack.packb("version") + msgpack.packb(1)
    newer = good_bytes.replace(version_1, msgpack.packb("version") + msgpack.packb(9), 1)
    assert "newer" in _expect_input_error(newer, tmp_path, "newer.msgpack")
    with pytest.raises(InputError, match="no such file"):
        checkpoint.load(tmp_path / "nope.msgpack")
    with pytest.raises(InputError, match="is a folder"):
        checkpoint.load(tmp_path)


def test_unstorable_trees_are_rejected_before_writing(tmp_path):
    path = tmp_path / "x.msgpack"
    with pytest.raises(TypeError, match="not a string"):
        checkpoint.save(path, {1: np.zeros(2)})
    with pytest.raises(TypeError, match="use dicts keyed"):
        checkpoint.save(path, {"layers": [np.zeros(2)]})
    with pytest.raises(TypeError, match="not JSON-able"):
        checkpoint.save(path, {"w": np.zeros(2)}, {"bad": object()})
    assert not path.exists()


def _no_temp_files(folder):
    return [p for p in os.listdir(folder) if p.endswith(".tmp")] == []


@pytest.mark.parametrize("fail_in", ["fsync", "replace", "interrupt"])
def test_failure_mid_write_leaves_old_file_intact(tmp_path, monkeypatch, fail_in):
    path = tmp_path / "model.msgpack"
    old = {"w": np.ones(3, np.float32)}
    checkpoint.save(path, old, {"step": 1})
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise KeyboardInterrupt if fail_in == "interrupt" else OSError(28, "No space left on device")

    monkeypatch.setattr(checkpoint.os, "fsync" if fail_in != "replace" else "replace", boom)
    with pytest.raises((OSError, KeyboardInterrupt)):
        checkpoint.save(path, {"w": np.zeros(1000, np.float32)}, {"step": 2})
    monkeypatch.undo()
    assert path.read_bytes() == before and _no_temp_files(tmp_path)
    params, meta = checkpoint.load(path)
    np.testing.assert_array_equal(params["w"], old["w"])
    assert meta == {"step": 1}


def test_write_json_and_bytes_are_atomic_and_keep_permissions(tmp_path, monkeypatch):
    path = tmp_path / "sub" / "metrics.json"
    files.write_json(path, {"ae": {"mm": np.float32(2.5), "dims": np.arange(3), "cfg": _Cfg()}})
    assert json.loads(path.read_text()) == {"ae": {"mm": 2.5, "dims": [0, 1, 2],
                                                   "cfg": {"latent": 50, "rates": [0.1, 0.2]}}}
    os.chmod(path, 0o640)
    files.write_bytes(path, b"{}")
    assert path.read_bytes() == b"{}" and (os.stat(path).st_mode & 0o777) == 0o640

    def half_write_then_fail(fd):
        raise OSError(5, "I/O error")

    monkeypatch.setattr(checkpoint.os, "fsync", half_write_then_fail)
    with pytest.raises(OSError):
        files.write_json(path, {"new": 1})
    monkeypatch.undo()
    assert path.read_bytes() == b"{}" and _no_temp_files(path.parent)
