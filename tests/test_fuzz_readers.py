"""Fuzzing the readers: damaged files give the project's error or a valid result, nothing else.

For every finished reader (SMPL .pkl / .npz, jsoft body .npz, BVH text and .bvh.gz, AMASS .npz,
checkpoint msgpack, YAML run config) two kinds of damage are tried on a valid file:
  * bytes: truncation at a random offset, or a few random byte flips (what a broken download or
    disk does);
  * structure: a valid container holding wrong content (a key dropped, an array cut short,
    transposed, turned to text or NaN; a BVH line dropped or a token replaced; a config value of
    the wrong type), what a different exporter or a hand-edited file does.
Each example must either raise `InputError` (ConfigError is one) with a one-line message naming
the file, or return something that passes the reader's own validation: finite arrays with
consistent shapes. Any other exception is a crash; an example running past the hard timeout is
a hang. Hypothesis also enforces a per-example deadline.
"""
from __future__ import annotations

import contextlib
import dataclasses
import gzip
import io
import itertools
import os
import signal
from datetime import timedelta

import msgpack
import numpy as np
import pytest
import scipy.sparse
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jsoft.body as jb
from experiments.config import load_config, stage_defaults
from jsoft import checkpoint
from jsoft.body.io import validate
from jsoft.body.toy import toy_body
from jsoft.errors import InputError
from jsoft.motion import FAMILY_JOINTS, load_amass, load_bvh
from smpl_files import smpl_dict, smpl_pkl_bytes, write_stageii
from test_motion_bvh import SMALL as BVH_TEXT

EXAMPLES = int(os.environ.get("JSOFT_FUZZ_EXAMPLES", "60"))  # raise it for a longer hunt
FUZZ = settings(max_examples=EXAMPLES, deadline=timedelta(seconds=3), database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
HARD_TIMEOUT_S = 20  # far above any honest read of these small files: only a hang gets here


class Hang(BaseException):
    """BaseException so that no reader's `except Exception` can mistake it for a bad file."""


@contextlib.contextmanager
def hard_timeout(seconds: float):
    def fire(signum, frame):
        raise Hang(f"reader still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


# ---------------------------------------------------------------------------------------------
# valid files

def npz_bytes(arrays: dict, compressed: bool = False) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return buf.getvalue()


def smpl_npz_dict() -> dict:
    d, _ = smpl_dict(dense_regressor=True)
    return {k: v for k, v in d.items() if k not in ("pose_training_info", "J_regressor_prior")}


def jsoft_body_dict() -> dict:
    with np.load(io.BytesIO(jsoft_body_bytes())) as z:
        return {k: z[k] for k in z.files}


def jsoft_body_bytes() -> bytes:
    """The toy body as `jsoft.body.save` writes it (compressed .npz)."""
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        jb.save(toy_body(), Path(tmp) / "body.npz")
        return (Path(tmp) / "body.npz").read_bytes()


def amass_dict() -> dict:
    rng = np.random.default_rng(0)
    t = 10
    return {"poses": rng.normal(scale=0.3, size=(t, 156)), "trans": rng.normal(size=(t, 3)),
            "betas": rng.normal(size=16), "dmpls": np.zeros((t, 8)), "gender": np.array("female"),
            "mocap_framerate": np.array(120.0)}


CONFIG_TEXT = """name: fuzz
seed: 3
body: default
pose:
  latent: 4
  epochs: 2
  learning_rate: 1.0e-3
  mocap: null
regress:
  hidden: 32
  window: 60
  warmup: 10
  transfer: false
"""


def checkpoint_bytes() -> bytes:
    params = {"enc": {"w": np.linspace(-1, 1, 12, dtype=np.float32).reshape(3, 4), "b": np.zeros(4, np.float32)},
              "step": np.int32(7), "names": "abc"}
    return checkpoint.dumps(params, {"step": 7, "config": {"lr": 1e-3, "sizes": [1, 2]}})


def _stageii_bytes(tmp) -> bytes:
    """A moshpp `*_stageii.npz` (with its object key markers_latent_vids), as bytes."""
    write_stageii(tmp, "fuzz", t=6)
    return (tmp / "fuzz_stageii.npz").read_bytes()


class ValidFiles(dict):
    """The valid files' bytes by reader name (plus "tmp"); a short repr keeps failure reports readable."""

    def __repr__(self):
        return "<valid files>"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fuzz_valid")
    d, _ = smpl_dict()
    out = {
        "pkl": smpl_pkl_bytes(d),
        "smpl_npz": npz_bytes(smpl_npz_dict()),
        "body_npz": jsoft_body_bytes(),
        "bvh": BVH_TEXT.encode(),
        "bvh_gz": gzip.compress(BVH_TEXT.encode()),
        "amass": npz_bytes(amass_dict()),
        "amass_x": _stageii_bytes(tmp),
        "ckpt": checkpoint_bytes(),
        "yaml": CONFIG_TEXT.encode(),
    }
    return ValidFiles(out, tmp=tmp)


_counter = itertools.count()


def write(tmp, data: bytes, suffix: str):
    path = tmp / f"f{next(_counter)}{suffix}"
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------------------------------------
# what a successful read must satisfy

def finite(*arrays) -> None:
    for a in arrays:
        a = np.asarray(a)
        assert a.dtype.kind != "f" or np.all(np.isfinite(a)), "a read 'succeeded' with non-finite values"


def check_body(body) -> None:
    validate(body)  # raises InputError if the returned body is inconsistent: then it is garbage
    finite(body.template, body.shapedirs, body.posedirs, body.weights, body.j_template, body.j_shapedirs)


def check_bvh(m) -> None:
    t, j = m.rotations.shape[:2]
    assert m.rotations.shape == (t, j, 3, 3) and m.translations.shape == (t, j, 3)
    assert m.data.shape == (t, sum(len(c) for c in m.channels)) and len(m.parents) == j == len(m.joint_names)
    assert all(-1 <= p < i for i, p in enumerate(m.parents)) and np.isfinite(m.fps) and m.fps > 0
    finite(m.rotations, m.translations, m.offsets, m.end_offsets, m.data)


def check_amass(m) -> None:
    t = m.theta.shape[0]
    assert t >= 1 and m.theta.shape == (t, len(m.joint_names), 3) and m.trans.shape == (t, 3) and m.betas.ndim == 1
    assert m.family in FAMILY_JOINTS and np.isfinite(m.fps) and m.fps > 0
    assert m.dmpls is None or m.dmpls.shape[0] == t
    finite(m.theta, m.trans, m.betas, m.pelvis, *([] if m.dmpls is None else [m.dmpls]))


def check_config(cfg, defaults=None, where="") -> None:
    """Every key of the defaults is present with the default's type (None defaults take any plain value)."""
    defaults = stage_defaults() if defaults is None else defaults
    for key, default in defaults.items():
        value = cfg[key]
        if isinstance(default, dict) and default:
            check_config(value, default, f"{where}{key}.")
        elif isinstance(default, bool):
            assert isinstance(value, bool), f"{where}{key} = {value!r}"
        elif isinstance(default, (int, float)):
            assert isinstance(value, (int, float)) and not isinstance(value, bool), f"{where}{key} = {value!r}"
            assert np.isfinite(float(value)) and abs(value) < 2**63, f"{where}{key} = {value!r}"
        elif default is not None:
            assert isinstance(value, type(default)), f"{where}{key} = {value!r}"


def read_or_error(reader, path, check) -> None:
    """The property itself: InputError with one line naming the file, or a result that passes `check`."""
    try:
        with hard_timeout(HARD_TIMEOUT_S):
            result = reader(path)
    except InputError as err:
        msg = str(err)
        assert "\n" not in msg and str(path) in msg, msg
        return
    check(result)


READERS = {
    "pkl": (jb.load, check_body, ".pkl"),
    "smpl_npz": (jb.load, check_body, ".npz"),
    "body_npz": (jb.load, check_body, ".npz"),
    "bvh": (load_bvh, check_bvh, ".bvh"),
    "bvh_gz": (load_bvh, check_bvh, ".bvh.gz"),
    "amass": (lambda p: load_amass(p, pelvis=(0.0, 0.0, 0.0)), check_amass, ".npz"),
    "amass_x": (lambda p: load_amass(p, pelvis=(0.0, 0.0, 0.0)), check_amass, ".npz"),  # moshpp SMPL-X stageii
    "ckpt": (checkpoint.load, None, ".msgpack"),  # checked against the original, see below
    "yaml": (load_config, check_config, ".yaml"),
}


def test_valid_files_read(files):
    """The fuzzing starts from files that read (and this compiles the readers' jitted parts once)."""
    for name, (reader, check, suffix) in READERS.items():
        result = reader(write(files["tmp"], files[name], suffix))
        if check is not None:
            check(result)


# ---------------------------------------------------------------------------------------------
# byte-level damage

@st.composite
def damaged(draw, data: bytes) -> bytes:
    """`data` cut at a random offset, or with 1-8 random bytes overwritten."""
    if draw(st.booleans()):
        return data[: draw(st.integers(0, len(data) - 1))]
    out = bytearray(data)
    for pos, byte in draw(st.lists(st.tuples(st.integers(0, len(data) - 1), st.integers(0, 255)), min_size=1, max_size=8)):
        out[pos] = byte
    return bytes(out)


@pytest.mark.parametrize("name", [n for n in READERS if n != "ckpt"])
def test_damaged_bytes(files, name):
    reader, check, suffix = READERS[name]

    @FUZZ
    @given(data=st.data())
    def run(data):
        raw = data.draw(damaged(files[name]))
        read_or_error(reader, write(files["tmp"], raw, suffix), check)

    run()


def test_damaged_checkpoint_is_detected_or_identical(files):
    """The checksum leaves no room for silent garbage: a damaged checkpoint loads as exactly the original or not at all."""
    original = checkpoint.loads(files["ckpt"])

    def same(result):
        (p, m), (p0, m0) = result, original
        assert m == m0 and p["names"] == p0["names"]
        np.testing.assert_array_equal(p["enc"]["w"], p0["enc"]["w"])
        np.testing.assert_array_equal(p["step"], p0["step"])

    @FUZZ
    @given(data=st.data())
    def run(data):
        raw = data.draw(damaged(files["ckpt"]))
        read_or_error(checkpoint.load, write(files["tmp"], raw, ".msgpack"), same)

    run()


# ---------------------------------------------------------------------------------------------
# structural damage: a valid container with the wrong content

_ARRAY_OPS = ("drop", "truncate", "nan", "huge", "text", "scalar", "transpose", "empty", "bad_index")


def mutate_array(a, op: str):
    """One kind of wrong content for one entry; None means 'remove the key'."""
    a = np.asarray(a)
    if op == "drop":
        return None
    if op == "truncate":
        return a[: max(a.shape[0] // 2, 0)] if a.ndim else a
    if op == "nan" and a.dtype.kind == "f" and a.size:
        a = a.copy()
        a.flat[a.size // 2] = np.nan
        return a
    if op == "huge" and a.dtype.kind == "f" and a.size:
        return np.full_like(a, 1e39, dtype=np.float64)  # finite in float64, inf in float32
    if op == "text":
        return np.full(a.shape, "x")
    if op == "scalar":
        return np.float64(1.5)
    if op == "transpose" and a.ndim >= 2:
        return np.swapaxes(a, 0, 1)
    if op == "empty":
        return np.zeros((0,) + a.shape[1:], a.dtype if a.dtype.kind != "U" else np.float64)
    if op == "bad_index" and a.dtype.kind in "iu" and a.size:
        a = a.astype(np.int64)
        a.flat[0] = -5
        return a
    return a


@st.composite
def mutated_dict(draw, d: dict) -> dict:
    out = dict(d)
    for key, op in draw(st.lists(st.tuples(st.sampled_from(sorted(d)), st.sampled_from(_ARRAY_OPS)), min_size=1, max_size=3)):
        if key in out:
            value = mutate_array(out[key], op)
            if value is None:
                del out[key]
            else:
                out[key] = value
    return out


def mutate_sparse(d: dict, op: str) -> dict:
    """The pickle's csc J_regressor with a broken layout (scipy does not check it when pickling)."""
    reg = scipy.sparse.csc_matrix(np.asarray(d["J_regressor"].todense()))
    if op == "index_out_of_range":
        reg.indices = reg.indices.copy()
        reg.indices[0] = reg.shape[0] + 3
    elif op == "negative_index":
        reg.indices = reg.indices.copy()
        reg.indices[-1] = -1
    elif op == "short_indptr":
        reg.indptr = reg.indptr[:-2].copy()
    elif op == "huge_shape":
        reg._shape = (10**6, 10**6)
    return dict(d, J_regressor=reg)


@FUZZ
@given(data=st.data())
def test_smpl_pickle_with_wrong_content(files, data):
    d, _ = smpl_dict()
    arrays = {k: v for k, v in d.items() if isinstance(v, np.ndarray)}
    others = {k: v for k, v in d.items() if k not in arrays}  # the sparse regressors, strings, a dict
    changed = {**others, **data.draw(mutated_dict(arrays))}
    sparse_op = data.draw(st.sampled_from(["none", "index_out_of_range", "negative_index", "short_indptr", "huge_shape"]))
    if sparse_op != "none":
        changed = mutate_sparse(changed, sparse_op)
    read_or_error(jb.load, write(files["tmp"], smpl_pkl_bytes(changed), ".pkl"), check_body)


@pytest.mark.parametrize("name", ["smpl_npz", "body_npz", "amass", "amass_x"])
def test_npz_with_wrong_content(files, name):
    reader, check, suffix = READERS[name]
    stageii = lambda: write_stageii(files["tmp"], "valid", t=6)  # noqa: E731 - the split-key SMPL-X layout
    valid = {"smpl_npz": smpl_npz_dict, "body_npz": jsoft_body_dict, "amass": amass_dict, "amass_x": stageii}[name]()

    @FUZZ
    @given(data=st.data())
    def run(data):
        arrays = data.draw(mutated_dict(valid))
        read_or_error(reader, write(files["tmp"], npz_bytes(arrays, compressed=name == "body_npz"), suffix), check)

    run()


_JUNK_TOKENS = ("", "x", "nan", "1e400", "-", "{", "}", "ROOT", "JOINT J", "End Site", "CHANNELS 3", "OFFSET",
                "99999999", "Frames: 5", "Frame Time: 0", "MOTION", "1e30", "Zrotation")


@st.composite
def mutated_lines(draw, text: str) -> str:
    """A text file with a few lines dropped, duplicated, swapped, or a token replaced by junk."""
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        if not lines:
            break
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["drop", "duplicate", "swap", "token"]))
        if op == "drop":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        else:
            toks = lines[i].split() or [""]
            k = draw(st.integers(0, len(toks) - 1))
            toks[k] = draw(st.sampled_from(_JUNK_TOKENS))
            lines[i] = " ".join(toks)
    return "\n".join(lines) + "\n"


@FUZZ
@given(data=st.data())
def test_bvh_with_wrong_content(files, data):
    text = data.draw(mutated_lines(BVH_TEXT))
    read_or_error(load_bvh, write(files["tmp"], text.encode(), ".bvh"), check_bvh)


_BAD_VALUES = (None, "text", -1, 0, 10**30, 1.5, float("nan"), float("inf"), True, [1, 2], {"a": 1}, "1e-3",
               "2020-01-01", "../x")


def _leaves(d: dict, prefix=()):
    for k, v in d.items():
        if isinstance(v, dict) and v:
            yield from _leaves(v, prefix + (k,))
        else:
            yield prefix + (k,)


@FUZZ
@given(data=st.data())
def test_config_with_wrong_values(files, data):
    cfg = yaml.safe_load(CONFIG_TEXT)
    keys = list(_leaves(stage_defaults())) + [("unknown_key",), ("pose", "latnet")]
    for _ in range(data.draw(st.integers(1, 3))):
        *section, key = data.draw(st.sampled_from(keys))
        node = cfg.setdefault(section[0], {}) if section else cfg
        if isinstance(node, dict):  # (an earlier draw may have replaced the section by a bad value)
            node[key] = data.draw(st.sampled_from(_BAD_VALUES))
    read_or_error(load_config, write(files["tmp"], yaml.safe_dump(cfg).encode(), ".yaml"), check_config)


_msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=8) | st.binary(max_size=16),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12)


@FUZZ
@given(obj=_msgpack_values, header=st.booleans())
def test_foreign_msgpack_is_not_a_checkpoint(files, obj, header):
    """Any other msgpack document, even one that starts like ours, is refused (never loaded)."""
    if header:
        obj = {"__jsoft__": {"format": "jsoft.checkpoint", "version": 1, "sha256": "0" * 64}, "meta": obj, "params": obj}
    path = write(files["tmp"], msgpack.packb(obj, use_bin_type=True), ".msgpack")
    with pytest.raises(InputError) as err:
        with hard_timeout(HARD_TIMEOUT_S):
            checkpoint.load(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_structured_damage_gives_a_useful_message(files):
    """A spot check that the messages say what is wrong, not only that something is."""
    d = smpl_npz_dict()
    d["weights"] = d["weights"][:10]
    with pytest.raises(InputError, match=r"weights \(10, 7\) vs 242 vertices"):
        jb.load(write(files["tmp"], npz_bytes(d), ".npz"))
    a = amass_dict()
    a["poses"] = np.full(a["poses"].shape, "x")
    with pytest.raises(InputError, match="'poses' holds <U1 values"):
        load_amass(write(files["tmp"], npz_bytes(a), ".npz"))
    with pytest.raises(InputError, match="sparse J_regressor has inconsistent"):
        jb.load(write(files["tmp"], smpl_pkl_bytes(mutate_sparse(smpl_dict()[0], "negative_index")), ".pkl"))
    with pytest.raises(InputError, match="'pose.latent' = None"):
        load_config(write(files["tmp"], b"pose:\n  latent: null\n", ".yaml"))
    with pytest.raises(InputError, match="not UTF-8"):
        load_config(write(files["tmp"], b"name: \xff\xfe\n", ".yaml"))
    with pytest.raises(InputError, match="damaged gzip data"):
        load_bvh(write(files["tmp"], gzip.compress(BVH_TEXT.encode())[:-12], ".bvh.gz"))
    assert dataclasses.is_dataclass(load_bvh(write(files["tmp"], BVH_TEXT.encode(), ".bvh")))


# ---------------------------------------------------------------------------------------------
# the Dyna-layout HDF5 reader (jsoft/data, owned by another engineer: problems are reported, not fixed here)

def _read_dyna(path):
    from jsoft.data.dyna import DynaFile

    with DynaFile(path) as f:
        return f.faces, [f.read(name) for name in f.names]


def _check_dyna(result):
    faces, sequences = result
    assert faces.ndim == 2 and faces.shape[1] == 3
    for v in sequences:
        assert v.ndim == 3 and v.shape[2] == 3
        finite(v)


def test_damaged_dyna_h5(files):
    pytest.importorskip("h5py")
    from jsoft.data.dyna import write_dyna

    rng = np.random.default_rng(0)
    path = files["tmp"] / "dyna_female.h5"
    write_dyna(path, {"50004_jumping": rng.normal(size=(4, 30, 3)), "50020_run": rng.normal(size=(3, 30, 3))},
               np.zeros((10, 3), np.int32))
    raw = path.read_bytes()

    @FUZZ
    @given(data=st.data())
    def run(data):
        read_or_error(_read_dyna, write(files["tmp"], data.draw(damaged(raw)), ".h5"), _check_dyna)

    run()


def test_motion_load_picks_the_reader_by_name(files):
    from jsoft.motion import load

    assert load(write(files["tmp"], files["bvh_gz"], ".bvh.gz")).num_frames == 2  # .gz: the shipped clips
    assert load(write(files["tmp"], files["amass"], ".npz"), pelvis=(0.0, 0.0, 0.0)).num_frames == 10
    with pytest.raises(InputError, match=r"unknown motion file type '\.fbx'"):
        load(write(files["tmp"], b"Kaydara", ".fbx"))
