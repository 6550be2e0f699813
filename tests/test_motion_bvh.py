"""The BVH reader on small hand-written files and on the 28 CMU clips shipped in jsoft/motion/clips,
and the clip sources (clip names, folders, $JSOFT_MOCAP)."""
import gzip
import time

import numpy as np
import pytest

from jsoft import motion
from jsoft.errors import InputError
from jsoft.motion import CMU_UNIT, SHIPPED_CLIPS, forward_kinematics, global_transforms, load_bvh
from jsoft.motion.bvh import snap_fps

# A small hierarchy exercising the format: position channels on a non-root joint, per-joint channel
# orders, a joint without channels, End Sites, tabs and trailing spaces, CRLF line ends, ".0333333".
SMALL = """HIERARCHY
ROOT Pelvis
{
\tOFFSET 0.0 0.0 0.0 \t
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation  
\tJOINT Spine
\t{
\t\tOFFSET 0 10 0
\t\tCHANNELS 3 Xrotation Yrotation Zrotation
\t\tJOINT Head {
\t\t\tOFFSET 0 5 0
\t\t\tCHANNELS 0
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 0 2 0
\t\t\t}
\t\t}
\t}
\tJOINT Arm
\t{
\t\tOFFSET 3 0 0
\t\tCHANNELS 4 Xposition Zrotation Xrotation Yrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 4 0 0
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: .0333333
1 2 3 0 0 0 0 0 0 0 0 0 0 
10 20 30 90 0 0 0 0 90 1 0 90 0
"""


def _write(tmp_path, text, name="clip.bvh", crlf=True):
    p = tmp_path / name
    p.write_bytes(text.replace("\n", "\r\n").encode() if crlf else text.encode())
    return p


def test_small_bvh_structure_and_hand_computed_fk(tmp_path):
    m = load_bvh(_write(tmp_path, SMALL), unit_scale=0.1)
    assert m.joint_names == ("Pelvis", "Spine", "Head", "Arm")
    assert m.parents == (-1, 0, 1, 0)
    assert m.rotation_orders == ("ZYX", "XYZ", "", "ZXY")
    assert m.channels[2] == () and m.end_parents == (2, 3)
    assert m.fps == 30.0 and m.num_frames == 2 and m.meta["units"] == "given by the caller"
    np.testing.assert_allclose(m.offsets[1], [0, 1, 0], atol=1e-7)  # 10 units * 0.1 m

    p = forward_kinematics(m, end_sites=True)  # (T, 4 + 2, 3): joints then End Sites
    # Frame 0: no rotation; root at (1, 2, 3) * 0.1; the Arm's Xposition 0 adds nothing.
    np.testing.assert_allclose(p[0], 0.1 * np.array([[1, 2, 3], [1, 12, 3], [1, 17, 3], [4, 2, 3], [1, 19, 3], [8, 2, 3]]),
                               atol=1e-6)
    # Frame 1 by hand: root at (10, 20, 30) with Rz(90), which maps x -> y and y -> -x.
    #   Spine = root + Rz90 (0, 10, 0) = (0, 20, 30); Spine's channels X Y Z = (0, 0, 90): world Rz(180).
    #   Head (no channels) = Spine + Rz180 (0, 5, 0) = (0, 15, 30); its End Site = Head + (0, -2, 0).
    #   Arm: local translation = OFFSET + Xposition = (3 + 1, 0, 0) -> root + Rz90 (4, 0, 0) = (10, 24, 30);
    #   its channels Z X Y = (0, 90, 0): world Rz90 Rx90, which keeps (4, 0, 0) on x then turns it to y.
    expected = np.array([[10, 20, 30], [0, 20, 30], [0, 15, 30], [10, 24, 30], [0, 13, 30], [10, 28, 30]])
    np.testing.assert_allclose(p[1], 0.1 * expected, atol=1e-5)


def test_channel_order_gives_product_in_listed_order(tmp_path):
    from jsoft.body.rotations import axis_rotation

    m = load_bvh(_write(tmp_path, SMALL), unit_scale=1.0)
    # Second frame, Spine channels "Xrotation Yrotation Zrotation" = (0, 0, 90): R = Rx Ry Rz.
    ang = np.radians(np.array([10.0, 20.0, 30.0]))
    text = SMALL.replace("10 20 30 90 0 0 0 0 90", "10 20 30 90 0 0 10 20 30")
    m = load_bvh(_write(tmp_path, text, "b.bvh"), unit_scale=1.0)
    ref = np.asarray(axis_rotation("X", ang[0]) @ axis_rotation("Y", ang[1]) @ axis_rotation("Z", ang[2]))
    np.testing.assert_allclose(m.rotations[1, 1], ref, atol=1e-6)
    # Root "Zrotation Yrotation Xrotation" = (90, 0, 0) -> Rz(90).
    np.testing.assert_allclose(m.rotations[1, 0], np.asarray(axis_rotation("Z", np.pi / 2)), atol=1e-6)
    g, _ = global_transforms(m)
    np.testing.assert_allclose(g[1, 1], m.rotations[1, 0] @ m.rotations[1, 1], atol=1e-6)


def test_lf_and_crlf_read_the_same(tmp_path):
    a = load_bvh(_write(tmp_path, SMALL, "a.bvh", crlf=False), unit_scale=1.0)
    b = load_bvh(_write(tmp_path, SMALL, "b.bvh", crlf=True), unit_scale=1.0)
    np.testing.assert_array_equal(a.data, b.data)
    np.testing.assert_array_equal(a.rotations, b.rotations)


def test_up_z_turns_the_figure(tmp_path):
    m = load_bvh(_write(tmp_path, SMALL), unit_scale=1.0, up="z")
    p = forward_kinematics(m)
    # Frame 0: Spine at (1, 12, 3) in a Z-up file -> (x, z, -y) = (1, 3, -12) in Y up.
    np.testing.assert_allclose(p[0, 1], [1, 3, -12], atol=1e-5)
    assert "z up" in m.meta["up"]


def test_fps_snapping():
    assert snap_fps(0.0083333) == 120.0
    assert snap_fps(1 / 59.94) == pytest.approx(60000 / 1001)
    assert snap_fps(0.0166833) == pytest.approx(60000 / 1001)
    assert snap_fps(0.01) == 100.0
    assert snap_fps(0.0123) == pytest.approx(1 / 0.0123)


def test_unit_guess_from_skeleton_size(tmp_path):
    cm = SMALL.replace("OFFSET 0 10 0", "OFFSET 0 100 0").replace("OFFSET 0 5 0", "OFFSET 0 50 0")
    m = load_bvh(_write(tmp_path, cm, "cm.bvh"))
    assert m.unit_scale == 0.01 and "centimetres" in m.meta["units"]


@pytest.mark.parametrize(
    "edit, needle",
    [
        (lambda s: s.replace("10 20 30 90 0 0 0 0 90 1 0 90 0\n", ""), "line 32: the file ends after 1 of 2 frames"),
        (lambda s: s.replace("10 20 30 90 0 0 0 0 90 1 0 90 0", "10 20 30 90 0 0 0 0 90 1 0 90"), "line 33: frame 1 has 12 values"),
        (lambda s: s.replace("1 2 3 0 0 0 0 0 0 0 0 0 0", "1 2 3 0 0 0 0 x 0 0 0 0 0"), "joint Spine"),
        (lambda s: s.replace("\t\tOFFSET 3 0 0\n", ""), "joint Arm has no OFFSET"),
        (lambda s: s.replace("CHANNELS 3 Xrotation Yrotation Zrotation", "CHANNELS 3 Xrotation Yrotation Wrotation"), "unknown channel 'Wrotation'"),
        (lambda s: s.replace("Frames: 2", "Frames: two"), "not a whole number"),
        (lambda s: s.split("MOTION")[0], "no MOTION"),
        (lambda s: s.replace("\t\tOFFSET 0 10 0", "\t\tOFFSET 0 10"), "OFFSET of joint Spine"),
        (lambda s: "", "empty"),
        (lambda s: s.replace("HIERARCHY", "HIERARCHIE"), "line 1"),
    ],
)
def test_malformed_files_raise_one_line_input_errors(tmp_path, edit, needle):
    p = _write(tmp_path, edit(SMALL), crlf=False)
    with pytest.raises(InputError) as err:
        load_bvh(p, unit_scale=1.0)
    msg = str(err.value)
    assert needle in msg and "\n" not in msg and str(p) in msg


def test_missing_file():
    with pytest.raises(InputError, match="cannot read"):
        load_bvh("/nonexistent/clip.bvh")


def test_every_shipped_clip_loads_fast_and_as_documented():
    clips = sorted(SHIPPED_CLIPS.glob("*.bvh.gz"))
    assert len(clips) == 28
    t0 = time.perf_counter()
    motions = [load_bvh(p) for p in clips]
    elapsed = time.perf_counter() - t0
    assert elapsed < 10.0, f"loading 28 clips took {elapsed:.1f} s"
    frames = {m.name: m.num_frames for m in motions}
    assert frames["01_01"] == 2752 and frames["09_10"] == 133 and frames["07_12"] == 264
    for m in motions:
        assert m.num_joints == 31 and len(m.end_parents) == 7 and m.data.shape[1] == 96
        assert m.fps == 120.0 and m.unit_scale == pytest.approx(CMU_UNIT) and "CMU" in m.meta["units"]
        assert set(m.rotation_orders) == {"ZYX"}
    # Standing root height of subject 01 is about 17 CMU units = 0.96 m; hip-to-ankle T-pose leg 0.928 m.
    m = motions[0]
    p = forward_kinematics(m.select_frames(slice(0, 1)))[0]
    leg = p[0, 1] - p[m.joint_index("LeftFoot"), 1]
    assert leg == pytest.approx(0.928, abs=0.005)
    assert 0.8 < m.root_positions[1, 1] < 1.1


def test_gzipped_and_plain_clip_read_the_same(tmp_path):
    plain = tmp_path / "09_10.bvh"
    plain.write_bytes(gzip.decompress((SHIPPED_CLIPS / "09_10.bvh.gz").read_bytes()))
    a, b = load_bvh(plain), load_bvh(SHIPPED_CLIPS / "09_10.bvh.gz")
    assert a.name == b.name == "09_10"
    np.testing.assert_array_equal(a.data, b.data)
    np.testing.assert_array_equal(a.rotations, b.rotations)


def test_clip_names_and_folder_listings(tmp_path):
    assert [motion.clip_name(n) for n in ("a/09_10.bvh.gz", "09_10.BVH", "s/seq_poses.npz", "x.txt")] == \
        ["09_10", "09_10", "seq_poses", "x"]
    (tmp_path / "b.bvh").write_text("x")
    (tmp_path / "a.bvh.gz").write_bytes(b"x")
    (tmp_path / "c.npz").write_bytes(b"x")
    (tmp_path / "notes.txt").write_text("x")
    assert [p.name for p in motion.clip_files(tmp_path)] == ["a.bvh.gz", "b.bvh"]
    every = motion.clip_files(tmp_path, suffixes=motion.CLIP_SUFFIXES)
    assert [p.name for p in every] == ["a.bvh.gz", "b.bvh", "c.npz"]
    assert [p.name for p in motion.clip_files(tmp_path, ["b", "a"])] == ["b.bvh", "a.bvh.gz"]
    with pytest.raises(InputError, match="no clip named zz"):
        motion.clip_files(tmp_path, ["zz"])


def test_clips_folder_defaults_to_the_shipped_clips_and_is_overridden(tmp_path, monkeypatch):
    monkeypatch.delenv("JSOFT_MOCAP", raising=False)
    assert motion.clips_folder() == SHIPPED_CLIPS and motion.clips_folder(None) == SHIPPED_CLIPS
    assert motion.find_clip("09_10") == SHIPPED_CLIPS / "09_10.bvh.gz"
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "09_10.bvh").write_text("x")
    monkeypatch.setenv("JSOFT_MOCAP", str(mine))
    assert motion.clips_folder() == mine and motion.find_clip("09_10") == mine / "09_10.bvh"
    assert motion.clips_folder(SHIPPED_CLIPS) == SHIPPED_CLIPS  # a config / command-line folder wins
    # A folder that is named but holds no clips is an error, never a silent fall-back to other clips.
    with pytest.raises(InputError, match="no such folder"):
        motion.clips_folder(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    monkeypatch.setenv("JSOFT_MOCAP", str(tmp_path / "empty"))
    with pytest.raises(InputError, match=r"JSOFT_MOCAP=.*empty: no \.bvh / \.bvh\.gz clips"):
        motion.clips_folder()
    with pytest.raises(InputError, match="no such motion file"):
        motion.find_clip(tmp_path / "nothing.bvh")


# A CMU skeleton (CMU ASF units: the hips stand ~17 units high, the figure ~30 units tall) under the
# joint names of the Daz-friendly conversion: no MotionBuilder names, so only its size tells the units.
_DAZ_CMU = [  # (name, parent, offset)
    ("hip", None, (0, 0, 0)), ("abdomen", "hip", (0, 2.5, 0)), ("chest", "abdomen", (0, 2.5, 0)),
    ("neck", "chest", (0, 3.5, 0)), ("head", "neck", (0, 1.8, 0)),
    ("lCollar", "chest", (1.0, 3.0, 0)), ("lShldr", "lCollar", (2.5, 0, 0)), ("lForeArm", "lShldr", (5.0, 0, 0)),
    ("lHand", "lForeArm", (4.5, 0, 0)), ("rCollar", "chest", (-1.0, 3.0, 0)), ("rShldr", "rCollar", (-2.5, 0, 0)),
    ("rForeArm", "rShldr", (-5.0, 0, 0)), ("rHand", "rForeArm", (-4.5, 0, 0)),
    ("lThigh", "hip", (1.6, -1.0, 0)), ("lShin", "lThigh", (0, -7.5, 0)), ("lFoot", "lShin", (0, -7.3, 0)),
    ("rThigh", "hip", (-1.6, -1.0, 0)), ("rShin", "rThigh", (0, -7.5, 0)), ("rFoot", "rShin", (0, -7.3, 0)),
]


def human_bvh(scale=1.0, names=None):
    """The skeleton above as BVH text, lengths times `scale`, two frames with the hips 17 units high."""
    names = names or {}
    kids = {}
    for n, p, _ in _DAZ_CMU:
        kids.setdefault(p, []).append(n)
    info = {n: o for n, _, o in _DAZ_CMU}
    lines, count = ["HIERARCHY"], [0]

    def block(n, depth):
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if depth == 0 else 'JOINT'} {names.get(n, n)}")
        lines.append(pad + "{")
        lines.append(pad + "  OFFSET " + " ".join(f"{scale * v:g}" for v in info[n]))
        lines.append(pad + ("  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation" if depth == 0
                            else "  CHANNELS 3 Zrotation Xrotation Yrotation"))
        count[0] += 6 if depth == 0 else 3
        for k in kids.get(n, []):
            block(k, depth + 1)
        if n not in kids:
            lines.extend([pad + "  End Site", pad + "  {", pad + f"    OFFSET 0 {scale * 1.5:g} 0", pad + "  }"])
        lines.append(pad + "}")

    block("hip", 0)
    frame = [0.0, 17.0 * scale, 0.0] + [0.0] * (count[0] - 3)
    lines += ["MOTION", "Frames: 2", "Frame Time: 0.0083333"] + [" ".join(f"{v:g}" for v in frame)] * 2
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("scale, unit", [(1.0, "CMU ASF units"), (CMU_UNIT / 0.0254, "inches"),
                                         (CMU_UNIT * 100, "centimetres"), (CMU_UNIT, "metres"),
                                         (CMU_UNIT * 1000, "millimetres")])
def test_units_of_a_human_rig_from_its_size(tmp_path, capsys, scale, unit):
    """A Daz / 3dsMax-named CMU file is in CMU units (not metres: its hips would stand 17 m high)."""
    m = load_bvh(_write(tmp_path, human_bvh(scale), "daz.bvh"))
    assert unit in m.meta["units"], m.meta["units"]
    assert m.root_positions[0, 1] == pytest.approx(17.0 * CMU_UNIT, rel=2e-3)  # 0.96 m, whatever the unit
    assert capsys.readouterr().err == ""


def test_biped_names_and_unknown_units_warn_on_stderr(tmp_path, capsys):
    biped = {"hip": "Bip01 Pelvis", "abdomen": "Bip01 Spine", "lThigh": "Bip01 L Thigh", "lShin": "Bip01 L Calf"}
    m = load_bvh(_write(tmp_path, human_bvh(1.0, biped), "biped.bvh"))
    assert m.unit_scale == CMU_UNIT and "Bip01 L Thigh" in m.joint_names
    m = load_bvh(_write(tmp_path, human_bvh(0.2), "tiny.bvh"))  # 6 units tall: no unit fits
    assert m.unit_scale == 1.0 and "unknown units" in m.meta["units"]
    err = capsys.readouterr().err
    assert "warning" in err and "tiny.bvh" in err and "unit_scale" in err and err.count("\n") == 1
    load_bvh(_write(tmp_path, human_bvh(0.2), "tiny.bvh"), unit_scale=0.25)  # the caller says: no warning
    assert capsys.readouterr().err == ""
