"""BVH motion files: a reader for any hierarchy, and forward kinematics to world joint positions.

    motion = load_bvh("01_01.bvh.gz")       # CMU units detected and converted to metres; gzip or plain text
    xyz = forward_kinematics(motion)         # (T, J, 3) world joint positions, metres, Y up

What the reader accepts: ROOT / JOINT / End Site blocks in any nesting, per-joint channel lists in any
order (rotation channels define that joint's Euler order; position channels may sit on any joint),
CRLF or LF line ends, tabs, trailing spaces, numbers such as ".0083333". Everything wrong with a file
(missing braces, a bad number, a data line of the wrong length, fewer frames than announced) raises
`InputError` with one line naming the line number and, where known, the joint.

Conventions of the returned `BVHMotion`:
  * joint order is the order of the file (depth first), so parents come before children;
  * rotations[t, j] is joint j's LOCAL rotation matrix R = R_a R_b R_c for channels listed "a b c"
    (the BVH convention: "Zrotation Yrotation Xrotation" gives R = Rz Ry Rx); angles are degrees in
    the file, the matrices act on column vectors;
  * translations[t, j] is the joint's local translation from its parent: OFFSET plus the position
    channels, when the joint has any (position channels ADD to the offset: the Biovision reading; for
    CMU files the root OFFSET is zero, so the other reading gives the same numbers);
  * lengths are metres after multiplying by `unit_scale` (recorded with how it was chosen), Y is up.
"""
from __future__ import annotations

import dataclasses
import os
import sys

import numpy as np

from jsoft.chunks import framewise
from jsoft.errors import InputError, describe
from jsoft.files import read_bytes
from jsoft.motion.sources import clip_name

# One CMU ASF length unit in metres: (1 / 0.45) inch (CMU mocap FAQ).
CMU_UNIT = (1.0 / 0.45) * 2.54 / 100.0  # 0.056444...

# Joint names that only the CMU "MotionBuilder-friendly" (cgspeed) conversion uses together.
CMU_MB_MARKERS = frozenset({"Hips", "LHipJoint", "RHipJoint", "LowerBack", "LeftUpLeg", "RightUpLeg", "LThumb", "RThumb"})

_AXES = ("X", "Y", "Z")
# Rest-skeleton size (file units, see `skeleton_size`) -> unit, for a human rig of HUMAN_JOINTS or more
# joints: (low, high, metres per unit, name). A human of 1.2-2.5 m measures 12-45 CMU units (the
# cgspeed 3dsMax / Daz CMU conversions keep CMU's units under other joint names) or 45-100 inches.
HUMAN_JOINTS = 10
INCH = 0.0254
UNIT_BANDS = ((0.5, 3.0, 1.0, "metres"), (12.0, 45.0, CMU_UNIT, "CMU ASF units (1/0.45 inch)"),
              (45.0, 100.0, INCH, "inches"), (100.0, 300.0, 0.01, "centimetres"), (300.0, 3000.0, 0.001, "millimetres"))
UNIT_BANDS_SMALL_RIG = ((0.5, 3.0, 1.0, "metres"), (40.0, 300.0, 0.01, "centimetres"), (300.0, 3000.0, 0.001, "millimetres"))


@dataclasses.dataclass(frozen=True)
class BVHMotion:
    """A BVH clip: skeleton plus per-frame local rotations and translations (metres, Y up).

    Arrays:
      offsets (J, 3)            rest local translations (OFFSET), metres
      rotations (T, J, 3, 3)    local rotation matrices (identity for joints without rotation channels)
      translations (T, J, 3)    local translations: offset + position channels, metres
      data (T, C)               the channel values as written in the file (file units, degrees)
      end_offsets (E, 3)        End Site offsets, metres; end_parents[e] is the joint they hang from
    Static:
      joint_names, parents (-1 for a root), channels (per joint, e.g. ("Zrotation", ...)),
      rotation_orders (per joint, e.g. "ZYX"; "" when none), fps, frame_time (s, as written),
      unit_scale (file unit -> metres), up ("+y"), meta (what was detected or converted, JSON-able).
    """

    name: str
    path: str
    joint_names: tuple[str, ...]
    parents: tuple[int, ...]
    channels: tuple[tuple[str, ...], ...]
    rotation_orders: tuple[str, ...]
    offsets: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    data: np.ndarray
    end_parents: tuple[int, ...]
    end_offsets: np.ndarray
    fps: float
    frame_time: float
    unit_scale: float
    up: str
    meta: dict

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def duration(self) -> float:
        """Seconds spanned by the frames: (T - 1) / fps."""
        return (self.num_frames - 1) / self.fps

    @property
    def root_positions(self) -> np.ndarray:
        """(T, 3) world position of the (first) root joint, metres."""
        return self.translations[:, 0]

    def joint_index(self, name: str) -> int:
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"{self.name} has no joint {name!r}; joints are {', '.join(self.joint_names)}") from None

    def channel_columns(self, joint: int) -> tuple[int, int]:
        """[start, stop) of joint's channels in `data`."""
        start = sum(len(c) for c in self.channels[:joint])
        return start, start + len(self.channels[joint])

    def select_frames(self, index) -> "BVHMotion":
        """The same clip keeping only the frames `index` (an index array, slice or boolean mask)."""
        return dataclasses.replace(
            self, rotations=self.rotations[index], translations=self.translations[index], data=self.data[index]
        )


# ---------------------------------------------------------------------------------------------------
# Reading


def snap_fps(frame_time: float) -> float:
    """Frames per second from a BVH frame time, snapped to the nominal rate it was rounded from.

    Files print the frame time with a few digits (".0083333" is 120.0005 fps): an integer rate or an
    NTSC rate (n * 1000/1001) within 2e-5 relative of 1 / frame_time is taken as meant.
    """
    fps = 1.0 / frame_time
    for cand in (round(fps), round(fps * 1.001) / 1.001):
        if cand > 0 and abs(fps - cand) <= 2e-5 * cand:
            return float(cand)
    return float(fps)


class _Lines:
    """Header tokens with their 1-based line numbers, consumed left to right."""

    def __init__(self, path: str, lines: list[str]):
        self.path = path
        self.tokens: list[tuple[str, int]] = [(tok, i + 1) for i, line in enumerate(lines) for tok in line.split()]
        self.pos = 0
        self.last_line = len(lines)

    def error(self, problem: str, expected: str | None = None, line: int | None = None):
        line = self.line if line is None else line
        return InputError(self.path, f"line {line}: {problem}", expected)

    @property
    def line(self) -> int:
        return self.tokens[self.pos][1] if self.pos < len(self.tokens) else self.last_line

    def peek(self) -> str | None:
        return self.tokens[self.pos][0] if self.pos < len(self.tokens) else None

    def take(self, what: str) -> str:
        if self.pos >= len(self.tokens):
            raise self.error(f"the header ends early, while reading {what}", "a complete HIERARCHY block")
        tok = self.tokens[self.pos][0]
        self.pos += 1
        return tok

    def expect(self, word: str, where: str) -> None:
        line = self.line
        tok = self.take(word)
        if tok.upper() != word.upper():
            raise self.error(f"found {tok!r} {where}", repr(word), line)

    def rest_of_line(self) -> list[str]:
        """The remaining tokens on the current token's line."""
        if self.pos >= len(self.tokens):
            return []
        line = self.tokens[self.pos][1]
        out = []
        while self.pos < len(self.tokens) and self.tokens[self.pos][1] == line:
            out.append(self.tokens[self.pos][0])
            self.pos += 1
        return out

    def numbers(self, n: int, what: str) -> list[float]:
        out = []
        for _ in range(n):
            line = self.line
            tok = self.take(what)
            try:
                out.append(float(tok))
            except ValueError:
                raise self.error(f"{what}: {tok!r} is not a number", f"{n} numbers", line) from None
        if not np.all(np.isfinite(out)):
            raise self.error(f"{what}: non-finite value", "finite numbers")
        return out


def _parse_hierarchy(toks: _Lines):
    """Joints (name, parent, offset, channels) and End Sites (parent, offset) in file order."""
    joints: list[dict] = []
    ends: list[tuple[int, list[float]]] = []
    toks.expect("HIERARCHY", "at the start of the file")
    if (toks.peek() or "").upper() != "ROOT":
        raise toks.error(f"found {toks.peek()!r} after HIERARCHY", "ROOT")
    # An explicit stack instead of recursion: deep rigs cannot hit Python's recursion limit.
    stack: list[int] = []  # joint index per open block; -2 marks an End Site block
    while True:
        word = toks.peek()
        if word is None:
            raise toks.error("the header ends inside the hierarchy" if stack else "no MOTION section", "MOTION")
        up = word.upper()
        if up == "MOTION" and not stack:
            break
        line = toks.line
        if up in ("ROOT", "JOINT"):
            toks.take(word)
            if up == "ROOT" and stack:
                raise toks.error("ROOT inside another joint", "JOINT", line)
            if up == "JOINT" and (not stack or stack[-1] == -2):
                raise toks.error("JOINT outside a ROOT block" if not stack else "JOINT inside an End Site", None, line)
            name_toks = toks.rest_of_line() if toks.line == line else []
            brace_on_line = bool(name_toks) and name_toks[-1] == "{"
            if brace_on_line:
                name_toks = name_toks[:-1]
            if not name_toks:
                raise toks.error(f"{up} without a name", "a joint name", line)
            name = " ".join(name_toks)
            if any(j["name"] == name for j in joints):
                raise toks.error(f"joint name {name!r} used twice", "unique joint names", line)
            if not brace_on_line:
                toks.expect("{", f"after {up} {name}")
            parent = stack[-1] if stack else -1
            joints.append({"name": name, "parent": parent, "offset": None, "channels": None, "line": line})
            stack.append(len(joints) - 1)
        elif up == "END":
            toks.take(word)
            if not stack or stack[-1] == -2:
                raise toks.error("End Site outside a joint", None, line)
            toks.expect("Site", "after End")
            toks.expect("{", "after End Site")
            toks.expect("OFFSET", f"in the End Site of {joints[stack[-1]]['name']}")
            ends.append((stack[-1], toks.numbers(3, f"End Site OFFSET of {joints[stack[-1]]['name']}")))
            toks.expect("}", f"closing the End Site of {joints[stack[-1]]['name']}")
        elif up == "OFFSET":
            toks.take(word)
            if not stack:
                raise toks.error("OFFSET outside a joint", None, line)
            j = joints[stack[-1]]
            if j["offset"] is not None:
                raise toks.error(f"second OFFSET for joint {j['name']}", None, line)
            j["offset"] = toks.numbers(3, f"OFFSET of joint {j['name']}")
        elif up == "CHANNELS":
            toks.take(word)
            if not stack:
                raise toks.error("CHANNELS outside a joint", None, line)
            j = joints[stack[-1]]
            if j["channels"] is not None:
                raise toks.error(f"second CHANNELS for joint {j['name']}", None, line)
            count_tok = toks.take("the channel count")
            if not count_tok.isdigit():
                raise toks.error(f"channel count {count_tok!r} of joint {j['name']} is not a whole number", None, line)
            chans = []
            for _ in range(int(count_tok)):
                tok = toks.take(f"the channels of {j['name']}")
                norm = tok[:1].upper() + tok[1:].lower()
                if norm not in ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"):
                    raise toks.error(f"unknown channel {tok!r} for joint {j['name']}",
                                     "Xposition, Yposition, Zposition, Xrotation, Yrotation or Zrotation", line)
                chans.append(norm)
            if len(set(chans)) != len(chans):
                raise toks.error(f"repeated channel for joint {j['name']}", None, line)
            j["channels"] = tuple(chans)
        elif up == "}":
            toks.take(word)
            if not stack:
                raise toks.error("unmatched '}'", None, line)
            j = joints[stack.pop()]
            if j["offset"] is None:
                raise toks.error(f"joint {j['name']} has no OFFSET", "OFFSET x y z", j["line"])
            if j["channels"] is None:
                j["channels"] = ()  # a joint without CHANNELS is fixed; some exporters write such joints
        else:
            raise toks.error(f"unexpected {word!r} in the hierarchy", "ROOT, JOINT, End Site, OFFSET, CHANNELS or '}'")
    if not joints:
        raise toks.error("the hierarchy has no joints", "ROOT")
    return joints, ends


def _parse_motion_header(path: str, lines: list[str], start: int) -> tuple[int, float, int]:
    """(frames, frame time, index of the first data line) from the lines after MOTION."""
    i = start
    while i < len(lines) and not lines[i].strip():
        i += 1
    fields: dict[str, str] = {}
    for key in ("frames", "frame time"):
        while i < len(lines) and not lines[i].strip():
            i += 1
        if i >= len(lines):
            raise InputError(path, f"line {i}: the file ends before 'Frames:' / 'Frame Time:'", "Frames: N and Frame Time: dt")
        head, sep, value = lines[i].partition(":")
        if not sep or " ".join(head.lower().split()) != key:
            raise InputError(path, f"line {i + 1}: found {lines[i].strip()[:40]!r}", f"'{key.title()}: ...'")
        fields[key] = value.strip()
        i += 1
    try:
        frames = int(fields["frames"])
    except ValueError:
        raise InputError(path, f"line {i - 1}: frame count {fields['frames']!r} is not a whole number") from None
    try:
        frame_time = float(fields["frame time"])
    except ValueError:
        raise InputError(path, f"line {i}: frame time {fields['frame time']!r} is not a number") from None
    if frames < 0 or not np.isfinite(frame_time) or frame_time <= 0:
        raise InputError(path, f"line {i}: Frames {frames}, Frame Time {frame_time}", "Frames >= 0 and Frame Time > 0")
    return frames, frame_time, i


def _parse_data(path: str, lines: list[str], first: int, frames: int, num_channels: int, joints) -> np.ndarray:
    """(frames, C) float64 from the data lines; every line must hold exactly C numbers."""
    rows = lines[first:]
    # Blank lines at the end (or between frames, which some tools write) carry no frame.
    numbered = [(first + k + 1, r) for k, r in enumerate(rows) if r.strip()]
    if len(numbered) < frames:
        last = numbered[-1][0] if numbered else first
        raise InputError(path, f"line {last}: the file ends after {len(numbered)} of {frames} frames (truncated?)",
                         f"{frames} data lines")
    if len(numbered) > frames:
        raise InputError(path, f"line {numbered[frames][0]}: more data lines than the {frames} frames announced",
                         f"{frames} data lines")
    split = [r.split() for _, r in numbered]
    counts = np.fromiter((len(s) for s in split), dtype=np.int64, count=len(split))
    bad = np.flatnonzero(counts != num_channels)
    if bad.size:
        k = int(bad[0])
        raise InputError(path, f"line {numbered[k][0]}: frame {k} has {counts[k]} values",
                         f"{num_channels}, one per channel")
    flat = [tok for s in split for tok in s]
    try:
        data = np.array(flat, dtype=np.float64).reshape(frames, num_channels)
    except ValueError:
        # Find the offending token only on failure: the fast path converts everything at once.
        for k, s in enumerate(split):
            for c, tok in enumerate(s):
                try:
                    float(tok)
                except ValueError:
                    raise InputError(path, f"line {numbered[k][0]}: {tok[:40]!r} is not a number "
                                     f"(channel {c}, joint {_joint_of_channel(joints, c)})") from None
        raise InputError(path, "the frame data does not parse as numbers", "one number per channel") from None
    if not np.all(np.isfinite(data)):
        k, c = (int(x[0]) for x in np.nonzero(~np.isfinite(data)))
        raise InputError(path, f"line {numbered[k][0]}: non-finite value in channel {c} "
                         f"(joint {_joint_of_channel(joints, c)})", "finite numbers")
    return data


def _joint_of_channel(joints, column: int) -> str:
    start = 0
    for j in joints:
        if column < start + len(j["channels"]):
            return j["name"]
        start += len(j["channels"])
    return "?"


def _local_rotations(data: np.ndarray, joints, col_start: list[int]) -> tuple[np.ndarray, tuple[str, ...]]:
    """(T, J, 3, 3) local rotation matrices and each joint's Euler order, vectorised per distinct order."""
    from jsoft.body.rotations import EULER_ORDERS, euler_to_matrix

    t, k = data.shape[0], len(joints)
    rot = np.broadcast_to(np.eye(3, dtype=np.float32), (t, k, 3, 3)).copy()
    orders, groups = [], {}
    for j, jt in enumerate(joints):
        cols = [(c[0], col_start[j] + i) for i, c in enumerate(jt["channels"]) if c.endswith("rotation")]
        order = "".join(a for a, _ in cols)
        orders.append(order)
        if order:
            groups.setdefault(order, []).append((j, [c for _, c in cols]))
    for order, members in groups.items():
        idx = [j for j, _ in members]
        ang = np.radians(data[:, np.array([c for _, c in members])])  # (T, n, len(order))
        flat = ang.reshape(-1, len(order)).astype(np.float32)
        fn = euler_to_matrix if order in EULER_ORDERS else _axis_product
        mats = framewise(fn, flat, order=order) if len(flat) else np.zeros((0, 3, 3), np.float32)
        rot[:, idx] = mats.reshape(t, len(idx), 3, 3)
    return rot, tuple(orders)


def _axis_product(ang, order: str):
    """One or two rotation channels, or a repeated axis: the product of the listed axis rotations."""
    from jsoft.body.rotations import axis_rotation

    mats = axis_rotation(order[0], ang[..., 0])
    for i in range(1, len(order)):
        mats = mats @ axis_rotation(order[i], ang[..., i])
    return mats


def skeleton_size(offsets_raw: np.ndarray, parents, ends=()) -> float:
    """Largest extent of the rest joints and End Sites, file units: about a human's height (or T-pose arm span)."""
    rest = np.zeros_like(offsets_raw)
    for j, p in enumerate(parents):
        rest[j] = offsets_raw[j] + (rest[p] if p >= 0 else 0.0)
    points = np.concatenate([rest, [rest[p] + np.asarray(o) for p, o in ends]]) if len(ends) else rest
    return float(np.ptp(points, axis=0).max()) if len(points) > 1 else 0.0


def detect_unit_scale(joint_names, offsets_raw: np.ndarray, parents, ends=()) -> tuple[float, str | None]:
    """(file unit -> metres, how it was decided) from the skeleton alone; how is None for unknown units.

    CMU-MB joint names mean CMU ASF units. Otherwise the rest skeleton's size (`skeleton_size`, about
    the height of a standing human) decides, for a rig of HUMAN_JOINTS or more joints: 0.5-3 units is
    metres, 12-45 CMU units (0.7-2.5 m: the CMU 3dsMax / Daz conversions, whose joints are named
    otherwise), 45-100 inches, 100-300 centimetres, 300-3000 millimetres. A smaller rig is only told
    metres, centimetres (40-300) or millimetres. Anything else is unknown: kept as is (pass unit_scale).
    """
    if len(CMU_MB_MARKERS & set(joint_names)) >= 6:
        return CMU_UNIT, "detected: CMU MotionBuilder joint names, CMU ASF units (1/0.45 inch)"
    size = skeleton_size(offsets_raw, parents, ends)
    human = len(joint_names) >= HUMAN_JOINTS
    bands = UNIT_BANDS if human else UNIT_BANDS_SMALL_RIG
    for lo, hi, scale, unit in bands:
        if lo <= size < hi:
            return scale, f"guessed {unit} from the rest skeleton's size ({size:.3g} file units, {len(joint_names)} joints)"
    return 1.0, None


def load_bvh(path: str | os.PathLike, unit_scale: float | None = None, up: str = "y") -> BVHMotion:
    """Read a BVH file, plain text or gzip-compressed (the shipped clips are `.bvh.gz`).

    unit_scale: metres per file unit; None detects it (CMU-MB skeletons: 0.056444; otherwise a guess
      from the skeleton's size, `detect_unit_scale`) and records what was done in `meta["units"]`;
      unknown units are kept as metres with a warning line on stderr.
    up: "y" (the BVH convention; nothing is changed) or "z" (a Z-up file: the root rotation and position
      are turned by -90 deg about X so that the result is Y up; offsets stay in the file's frame).
    Raises InputError (one line, with the line number) for any malformed or truncated file.
    """
    path = os.fspath(path)
    raw = read_bytes(path, "a BVH file")
    if raw[:2] == b"\x1f\x8b":  # gzip (the clips shipped with the package are .bvh.gz)
        import gzip
        import zlib

        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError, zlib.error) as err:  # BadGzipFile is an OSError; a cut file an EOFError
            raise InputError(path, f"damaged gzip data ({describe(err)})", "a complete .bvh.gz") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")
    lines = text.splitlines()  # handles LF, CRLF and CR alike
    # Find MOTION as a line of its own, so a joint called "MOTION..." cannot confuse the split.
    motion_line = next((i for i, line in enumerate(lines) if line.strip().upper() == "MOTION"), None)
    if motion_line is None:
        if not any(line.strip() for line in lines):
            raise InputError(path, "the file is empty", "a BVH file (HIERARCHY ... MOTION ...)")
        toks = _Lines(path, lines)
        _parse_hierarchy(toks)  # raises with the precise problem
        raise InputError(path, f"line {len(lines)}: no MOTION section", "MOTION after the hierarchy")
    toks = _Lines(path, lines[: motion_line + 1])
    joints, ends = _parse_hierarchy(toks)
    if toks.pos != len(toks.tokens) - 1:
        raise toks.error("text after the hierarchy and before MOTION")
    frames, frame_time, first = _parse_motion_header(path, lines, motion_line + 1)

    col_start, c = [], 0
    for j in joints:
        col_start.append(c)
        c += len(j["channels"])
    data = _parse_data(path, lines, first, frames, c, joints)

    names = tuple(j["name"] for j in joints)
    parents = tuple(j["parent"] for j in joints)
    offsets_raw = np.array([j["offset"] for j in joints], np.float64)
    if unit_scale is None:
        scale, how = detect_unit_scale(names, offsets_raw, parents, ends)
        if how is None:
            size = skeleton_size(offsets_raw, parents, ends)
            how = f"unknown units (rest skeleton {size:.3g} file units across): kept as metres; pass unit_scale"
            print(f"jsoft.motion: warning: {path}: {how}", file=sys.stderr)
    else:
        scale, how = float(unit_scale), "given by the caller"
        if not np.isfinite(scale) or scale <= 0:
            raise InputError(path, f"unit_scale {unit_scale!r}", "a positive number of metres per file unit")

    rot, orders = _local_rotations(data, joints, col_start)
    trans = np.broadcast_to(offsets_raw, (frames,) + offsets_raw.shape).copy()
    for j, jt in enumerate(joints):
        for i, ch in enumerate(jt["channels"]):
            if ch.endswith("position"):
                trans[:, j, _AXES.index(ch[0])] += data[:, col_start[j] + i]
    trans *= scale

    up = up.lower().lstrip("+")
    if up == "y":
        up_note = "+y as in the file (BVH convention)"
    elif up == "z":
        # Turn the whole figure: x' = C x with C = Rx(-90 deg) maps +Z to +Y; children follow the root.
        conv = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
        for j, p in enumerate(parents):
            if p < 0:
                rot[:, j] = (conv @ rot[:, j]).astype(np.float32)
                trans[:, j] = trans[:, j] @ conv.T
        up_note = "file was +z up: root rotation and position turned by -90 deg about X to +y up"
    else:
        raise InputError(path, f"up axis {up!r}", "'y' or 'z'")

    _check_finite(path, scale, offsets_raw, rot, trans)
    fps = snap_fps(frame_time)
    meta = {
        "units": how, "unit_scale": scale, "up": up_note, "fps": fps, "frame_time": frame_time,
        "position_channels": "added to OFFSET", "angles": "degrees in file, matrices R = R_a R_b R_c",
    }
    return BVHMotion(
        name=clip_name(path), path=path, joint_names=names, parents=parents,
        channels=tuple(j["channels"] for j in joints), rotation_orders=orders,
        offsets=(offsets_raw * scale).astype(np.float32), rotations=rot, translations=trans.astype(np.float32),
        data=data, end_parents=tuple(p for p, _ in ends),
        end_offsets=(np.array([o for _, o in ends], np.float64).reshape(-1, 3) * scale).astype(np.float32),
        fps=fps, frame_time=frame_time, unit_scale=scale, up="+y", meta=meta,
    )


def _check_finite(path: str, scale: float, offsets_raw: np.ndarray, rot: np.ndarray, trans: np.ndarray) -> None:
    """The file's numbers are finite (checked while parsing), but huge ones can still overflow float32
    in metres or in the Euler angles: refuse the clip instead of returning inf/NaN joints."""
    for what, a in (("OFFSET", offsets_raw * scale), ("rotation", rot), ("position", trans)):
        a = np.asarray(a)
        if not np.all(np.isfinite(a)) or not np.all(np.isfinite(a.astype(np.float32))):
            raise InputError(path, f"{what} values overflow (a number too large for float32 after conversion)",
                             "angles in degrees and lengths of a human-sized skeleton")


# ---------------------------------------------------------------------------------------------------
# Forward kinematics


def global_transforms(motion: BVHMotion, rotations=None) -> tuple[np.ndarray, np.ndarray]:
    """World rotations (T, J, 3, 3) and positions (T, J, 3) of every joint, metres.

    rotations (T, J, 3, 3) replaces the clip's local rotations when given (e.g. after editing).
    NumPy, one joint at a time: a reader-side step that is never jitted, and compiling a jitted FK
    for every clip length costs seconds where this costs milliseconds.
    """
    rot = np.asarray(motion.rotations if rotations is None else rotations, np.float64)
    local = np.asarray(motion.translations, np.float64)
    g = np.empty_like(rot)
    p = np.empty_like(local)
    for j, par in enumerate(motion.parents):
        if par < 0:
            g[:, j], p[:, j] = rot[:, j], local[:, j]
        else:
            g[:, j] = g[:, par] @ rot[:, j]
            p[:, j] = p[:, par] + (g[:, par] @ local[:, j, :, None])[..., 0]
    return g, p


def forward_kinematics(motion: BVHMotion, end_sites: bool = False) -> np.ndarray:
    """World joint positions (T, J, 3) in metres; with end_sites=True, (T, J + E, 3) with the End Sites last."""
    g, p = global_transforms(motion)
    p = np.asarray(p)
    if not end_sites or not motion.end_parents:
        return p
    ep = list(motion.end_parents)
    tips = p[:, ep] + (g[:, ep] @ motion.end_offsets.astype(np.float64)[:, :, None])[..., 0]
    return np.concatenate([p, tips], axis=1)
