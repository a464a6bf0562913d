"""oil_nodes.cdr.BatchDecoder against rosbags' deserialize_cdr, value for value, bit for bit."""

from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import normalize_fieldname

from oil_nodes import cdr
from oil_nodes.cdr import BatchDecoder, CdrDecodeError, RaggedFieldError

ROOT = Path(__file__).resolve().parents[2]
TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
OUT_KIND = {"float32": "f", "float64": "f", "bool": "b", "uint64": "u"}


# ---------------------------------------------------------------- reference


def ref_value(msg, path):
    """The value of a dotted path in a rosbags object, flattened through sequences/arrays."""
    values, flat = [msg], False
    for part in path.split("."):
        nxt = []
        for v in values:
            a = getattr(v, normalize_fieldname(part))
            if isinstance(a, (list, tuple, np.ndarray)):
                nxt.extend(a)
                flat = True
            else:
                nxt.append(a)
        values = nxt
    return values, flat


def expected_column(ts, msgtype, raws, path, base):
    msgs = [ts.deserialize_cdr(r, msgtype) for r in raws]
    rows = [ref_value(m, path) for m in msgs]
    scalar = not any(flat for _, flat in rows)
    if base == "string":
        return [v[0] if scalar else tuple(v) for v, _ in rows], None
    kind = OUT_KIND.get(base, "i")
    dtype = {"f": np.float64, "i": np.int64, "u": np.uint64, "b": bool}[kind]
    lengths = {len(v) for v, _ in rows}
    if len(lengths) > 1:
        return None, lengths
    k = lengths.pop() if rows else 0
    arr = np.array([[(bool(x) if kind == "b" else x) for x in v] for v, _ in rows], dtype=dtype).reshape(len(rows), k)
    return (arr[:, 0] if scalar else arr), None


def same_bits(a, b):
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype != b.dtype or a.shape != b.shape:
        return False
    if a.dtype == np.float64:
        return np.array_equal(a.view(np.uint64), b.view(np.uint64))
    return np.array_equal(a, b)


def check(ts, msgtype, raws, fields=None, expect_ragged=()):
    """Decode every (or the given) leaf field and compare with rosbags. Returns the decoder."""
    probe = BatchDecoder(ts, msgtype, [])
    fields = list(probe.valid_fields if fields is None else fields)
    bases = {p: base for p, (base, _, _) in probe.plan.leaves.items()}  # the plan's catalogue of leaves
    good, ragged = [], []
    for f in fields:
        if f in bases and bases[f] != "string":
            _, lengths = expected_column(ts, msgtype, raws, f, bases[f])
            (ragged if lengths else good).append(f)
        else:
            good.append(f)
    assert set(ragged) >= set(expect_ragged)
    dec = BatchDecoder(ts, msgtype, good)
    out = dec.decode(raws)
    for f in good:
        if f in bases:
            exp, _ = expected_column(ts, msgtype, raws, f, bases[f])
            if bases[f] == "string":
                assert out[f] == exp, f
            else:
                assert same_bits(out[f], exp), (f, out[f], exp)
        else:  # Time / Duration path -> ns
            sec, _ = expected_column(ts, msgtype, raws, f + ".sec", "int32")
            nsec, _ = expected_column(ts, msgtype, raws, f + ".nanosec", "uint32")
            assert same_bits(out[f], sec * 1_000_000_000 + nsec), f
    for f in ragged:
        with pytest.raises(RaggedFieldError, match=f.replace(".", r"\.")):
            BatchDecoder(ts, msgtype, [f]).decode(raws)
    assert dec.stats["fast"] + dec.stats["slow"] == len(raws)
    return dec


def ser(msg, msgtype, ts=TS, little=True):
    return bytes(ts.serialize_cdr(msg, msgtype, little_endian=little))


# ---------------------------------------------------------------- builders


def header(i, frame="base_link"):
    stamp = T["builtin_interfaces/msg/Time"](sec=1_700_000_000 + i, nanosec=(i * 7919) % 10**9)
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def joint_state(i, names, rng):
    n = len(names)
    return T["sensor_msgs/msg/JointState"](
        header=header(i), name=list(names), position=rng.standard_normal(n),
        velocity=rng.standard_normal(n), effort=rng.standard_normal(n),
    )


def vec3(rng, name="geometry_msgs/msg/Vector3"):
    x, y, z = rng.standard_normal(3).tolist()
    return T[name](x=x, y=y, z=z)


def quat(rng):
    x, y, z, w = rng.standard_normal(4).tolist()
    return T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w)


def pose(rng):
    return T["geometry_msgs/msg/Pose"](position=vec3(rng, "geometry_msgs/msg/Point"), orientation=quat(rng))


def twist(rng):
    return T["geometry_msgs/msg/Twist"](linear=vec3(rng), angular=vec3(rng))


JOINTS = [f"joint_{i}" for i in range(1, 8)]


# ---------------------------------------------------------------- standard types


def test_joint_state_constant_names():
    rng = np.random.default_rng(0)
    raws = [ser(joint_state(i, JOINTS, rng), "sensor_msgs/msg/JointState") for i in range(50)]
    dec = check(TS, "sensor_msgs/msg/JointState", raws)
    assert dec.stats == {"fast": 50, "slow": 0, "layouts": 1, "batches": 1}
    out = dec.decode(raws)
    assert out["position"].shape == (50, 7) and out["position"].dtype == np.float64
    assert out["name"] == [tuple(JOINTS)] * 50
    assert dec.distinct["name"] == {tuple(JOINTS): 50}
    assert out["header.stamp"].dtype == np.int64
    assert out["header.stamp"][3] == (1_700_000_003) * 10**9 + 3 * 7919


def test_joint_state_names_change_order_and_count():
    rng = np.random.default_rng(1)
    swapped = [JOINTS[1], JOINTS[0], *JOINTS[2:]]
    renamed = ["a", "bb", "ccc", "dddd", "e", "ff", "joint_7"]
    raws = (
        [ser(joint_state(i, JOINTS, rng), "sensor_msgs/msg/JointState") for i in range(20)]
        + [ser(joint_state(i, swapped, rng), "sensor_msgs/msg/JointState") for i in range(20, 30)]
        + [ser(joint_state(i, renamed, rng), "sensor_msgs/msg/JointState") for i in range(30, 45)]
        + [ser(joint_state(i, JOINTS[:6], rng), "sensor_msgs/msg/JointState") for i in range(45, 60)]
        + [ser(joint_state(i, JOINTS, rng), "sensor_msgs/msg/JointState") for i in range(60, 63)]
    )
    check(TS, "sensor_msgs/msg/JointState", raws, expect_ragged=["position", "velocity", "effort"])
    dec = BatchDecoder(TS, "sensor_msgs/msg/JointState", ["name"])
    out = dec.decode(raws)
    assert out["name"][25] == tuple(swapped) and out["name"][50] == tuple(JOINTS[:6])
    assert dec.distinct["name"] == {tuple(JOINTS): 23, tuple(swapped): 10, tuple(renamed): 15, tuple(JOINTS[:6]): 15}
    with pytest.raises(RaggedFieldError) as err:
        BatchDecoder(TS, "sensor_msgs/msg/JointState", ["position"]).decode(raws)
    assert "'position'" in str(err.value) and "6 (15 messages, first at index 45)" in str(err.value)
    assert err.value.lengths == {7: 48, 6: 15}
    # the same-length prefix of the batch decodes fine
    pos = BatchDecoder(TS, "sensor_msgs/msg/JointState", ["position"]).decode(raws[:45])["position"]
    assert pos.shape == (45, 7)


def test_joint_state_empty_velocity_and_effort():
    rng = np.random.default_rng(2)
    msgs = []
    for i in range(12):
        m = joint_state(i, JOINTS, rng)
        m.velocity = np.zeros(0)
        m.effort = np.zeros(0)
        msgs.append(ser(m, "sensor_msgs/msg/JointState"))
    out = check(TS, "sensor_msgs/msg/JointState", msgs).decode(msgs)
    assert out["velocity"].shape == (12, 0)


def float64_multi_array(rng, n, dims=()):
    layout = T["std_msgs/msg/MultiArrayLayout"](
        dim=[T["std_msgs/msg/MultiArrayDimension"](label=lab, size=s, stride=st) for lab, s, st in dims], data_offset=0
    )
    return T["std_msgs/msg/Float64MultiArray"](layout=layout, data=rng.standard_normal(n))


@pytest.mark.parametrize("dims", [(), (("joints", 7, 7),), (("rows", 2, 14), ("cols", 7, 7))])
def test_float64_multi_array(dims):
    rng = np.random.default_rng(3)
    raws = [ser(float64_multi_array(rng, 7, dims), "std_msgs/msg/Float64MultiArray") for _ in range(30)]
    dec = check(TS, "std_msgs/msg/Float64MultiArray", raws)
    assert dec.stats["fast"] == 30
    out = dec.decode(raws)
    assert out["data"].shape == (30, 7)
    assert "header.stamp" not in out
    if dims:
        assert out["layout.dim.label"][0] == tuple(d[0] for d in dims)
        assert out["layout.dim.size"].shape == (30, len(dims))


def test_float64_and_specials():
    vals = [0.0, -0.0, 1.5, np.inf, -np.inf, np.nan, 5e-324, 1.7976931348623157e308] * 3
    raws = [ser(T["std_msgs/msg/Float64"](data=v), "std_msgs/msg/Float64") for v in vals]
    out = check(TS, "std_msgs/msg/Float64", raws).decode(raws)
    assert out["data"].shape == (len(vals),)
    assert same_bits(out["data"], np.array(vals))


@pytest.mark.parametrize("frames", ["constant", "same_length", "varying"])
def test_point_stamped(frames):
    rng = np.random.default_rng(4)
    frame = {
        "constant": lambda i: "map",
        "same_length": lambda i: f"f{i % 10}",
        "varying": lambda i: "x" * (i % 5) + ("é" if i % 3 else ""),
    }[frames]
    raws = [
        ser(T["geometry_msgs/msg/PointStamped"](header=header(i, frame(i)), point=vec3(rng, "geometry_msgs/msg/Point")),
            "geometry_msgs/msg/PointStamped")
        for i in range(40)
    ]
    dec = check(TS, "geometry_msgs/msg/PointStamped", raws)
    out = dec.decode(raws)
    assert out["header.frame_id"] == [frame(i) for i in range(40)]
    assert sum(dec.distinct["header.frame_id"].values()) == 40


def test_pose_twist_family():
    rng = np.random.default_rng(5)
    raws = [ser(T["geometry_msgs/msg/PoseStamped"](header=header(i), pose=pose(rng)), "geometry_msgs/msg/PoseStamped")
            for i in range(20)]
    out = check(TS, "geometry_msgs/msg/PoseStamped", raws).decode(raws)
    assert out["pose.orientation.w"].shape == (20,)
    raws = [ser(T["geometry_msgs/msg/TwistStamped"](header=header(i), twist=twist(rng)), "geometry_msgs/msg/TwistStamped")
            for i in range(20)]
    check(TS, "geometry_msgs/msg/TwistStamped", raws)
    raws = [ser(twist(rng), "geometry_msgs/msg/Twist") for _ in range(20)]
    dec = check(TS, "geometry_msgs/msg/Twist", raws, fields=["linear.x", "angular.z"])
    assert set(dec.decode(raws)) == {"linear.x", "angular.z"}


def test_imu_fixed_arrays():
    rng = np.random.default_rng(6)
    raws = [
        ser(T["sensor_msgs/msg/Imu"](
            header=header(i), orientation=quat(rng), orientation_covariance=rng.standard_normal(9),
            angular_velocity=vec3(rng), angular_velocity_covariance=rng.standard_normal(9),
            linear_acceleration=vec3(rng), linear_acceleration_covariance=rng.standard_normal(9),
        ), "sensor_msgs/msg/Imu")
        for i in range(16)
    ]
    dec = check(TS, "sensor_msgs/msg/Imu", raws)
    assert dec.decode(raws)["orientation_covariance"].shape == (16, 9)
    empty = BatchDecoder(TS, "sensor_msgs/msg/Imu", ["orientation_covariance", "orientation.w"]).decode([])
    assert empty["orientation_covariance"].shape == (0, 9) and empty["orientation.w"].shape == (0,)


def episode_store():
    ts = get_typestore(Stores.ROS2_JAZZY)
    text = (ROOT / "src/oil_msgs/msg/EpisodeEvent.msg").read_text()
    ts.register(get_types_from_msg(text, "oil_msgs/msg/EpisodeEvent"))
    return ts


def test_custom_episode_event_alignment():
    ts = episode_store()
    E = ts.types["oil_msgs/msg/EpisodeEvent"]
    rng = np.random.default_rng(7)
    raws = []
    for i in range(40):
        raws.append(ser(E(
            header=header(i), event=i % 2, episode=i // 2, task="reacher" if i < 30 else "r",
            label=["expert", "unlabelled", ""][i % 3], source="demonstrator:expert",
            seed=int(rng.integers(-1, 2**40)), outcome=["", "terminated", "truncated"][i % 3],
            steps=int(rng.integers(0, 1000)), episode_return=float(rng.standard_normal()),
        ), "oil_msgs/msg/EpisodeEvent", ts))
    dec = check(ts, "oil_msgs/msg/EpisodeEvent", raws)
    out = dec.decode(raws)
    assert out["seed"].dtype == np.int64 and out["event"].dtype == np.int64
    assert out["label"][:3] == ["expert", "unlabelled", ""]


MIXED = """
builtin_interfaces/Time t
bool flag
char c
byte b
float32 f
builtin_interfaces/Duration d
geometry_msgs/Point[2] corners
uint64 big
string[2] tags
int16[] shorts
bool[3] bits
"""


def test_custom_mixed_type_time_paths_and_keep_dtype():
    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(get_types_from_msg(MIXED, "oil_test/msg/Mixed"))
    X, Ti, Du, P = (ts.types[t] for t in ("oil_test/msg/Mixed", "builtin_interfaces/msg/Time",
                                           "builtin_interfaces/msg/Duration", "geometry_msgs/msg/Point"))
    rng = np.random.default_rng(11)
    raws = []
    for i in range(24):
        raws.append(ser(X(
            t=Ti(sec=i - 5, nanosec=999_999_999), flag=bool(i % 2), c=200, b=-3, f=float(np.float32(0.1 * i)),
            d=Du(sec=-i, nanosec=5), corners=[P(x=1.0 * i, y=2.0, z=3.0), P(x=-1.0, y=-2.0, z=-3.0 * i)],
            big=2**64 - 1 - i, tags=["a", "é" * (i % 2)], shorts=rng.integers(-(2**15), 2**15, 3, dtype=np.int16),
            bits=np.array([True, False, bool(i % 3)]),
        ), "oil_test/msg/Mixed", ts))
    dec = check(ts, "oil_test/msg/Mixed", raws)
    out = dec.decode(raws)
    assert out["t"][0] == -5 * 10**9 + 999_999_999 and out["d"].dtype == np.int64
    assert out["big"].dtype == np.uint64 and out["big"][0] == 2**64 - 1
    assert out["corners.z"].shape == (24, 2) and out["bits"].dtype == bool
    assert out["tags"][1] == ("a", "é")
    assert "header.stamp" not in out
    native = BatchDecoder(ts, "oil_test/msg/Mixed", ["f", "shorts", "c", "bits"], keep_dtype=True).decode(raws)
    assert native["f"].dtype == np.float32 and native["shorts"].dtype == np.int16 and native["c"].dtype == np.uint8
    assert native["bits"].dtype == bool
    assert np.array_equal(native["shorts"], out["shorts"])


def test_chunked_batches(monkeypatch):
    """Chunks of a few messages, many layouts: the same answers as rosbags."""
    monkeypatch.setattr(cdr, "CHUNK_BYTES", 2000)
    rng = np.random.default_rng(12)
    names = [JOINTS, JOINTS[::-1], ["a"] * 7, JOINTS]
    raws = [ser(joint_state(i, names[(i // 13) % 4], rng), "sensor_msgs/msg/JointState") for i in range(90)]
    dec = check(TS, "sensor_msgs/msg/JointState", raws)
    assert dec.stats["fast"] > 60 and dec.stats["layouts"] > 10


def test_big_endian_and_memoryview():
    rng = np.random.default_rng(8)
    be = [ser(joint_state(i, JOINTS, rng), "sensor_msgs/msg/JointState", little=False) for i in range(10)]
    le = [TS.serialize_cdr(joint_state(i, JOINTS, rng), "sensor_msgs/msg/JointState") for i in range(10)]  # memoryviews
    check(TS, "sensor_msgs/msg/JointState", be + le + be[:2])


def test_empty_batch():
    dec = BatchDecoder(TS, "sensor_msgs/msg/JointState", ["name", "position", "header.frame_id"])
    out = dec.decode([])
    assert out["name"] == [] and out["header.frame_id"] == []
    assert out["position"].shape == (0, 0) and out["header.stamp"].shape == (0,)
    assert out["header.stamp"].dtype == np.int64


def test_fast_and_slow_paths_agree(monkeypatch):
    rng = np.random.default_rng(9)
    raws = [ser(joint_state(i, JOINTS, rng), "sensor_msgs/msg/JointState") for i in range(30)]
    fast = check(TS, "sensor_msgs/msg/JointState", raws)
    monkeypatch.setattr(cdr, "MIN_GROUP", 10**9)
    slow = check(TS, "sensor_msgs/msg/JointState", raws)
    assert fast.stats["fast"] == 30 and slow.stats["slow"] == 30
    a, b = fast.decode(raws), slow.decode(raws)
    for k in a:
        assert (a[k] == b[k]) if isinstance(a[k], list) else same_bits(a[k], b[k])


# ---------------------------------------------------------------- errors


def test_unknown_field_and_message_path():
    with pytest.raises(ValueError, match=r"sensor_msgs/msg/JointState has no field 'positions'.*position"):
        BatchDecoder(TS, "sensor_msgs/msg/JointState", ["positions"])
    with pytest.raises(ValueError, match=r"'pose.position' is a message .*pose.position.x"):
        BatchDecoder(TS, "geometry_msgs/msg/PoseStamped", ["pose.position"])
    with pytest.raises(ValueError, match="not in the type store"):
        BatchDecoder(TS, "nope_msgs/msg/Nope", [])


def test_truncated_and_corrupt_messages():
    rng = np.random.default_rng(10)
    raws = [ser(joint_state(i, JOINTS, rng), "sensor_msgs/msg/JointState") for i in range(20)]
    dec = BatchDecoder(TS, "sensor_msgs/msg/JointState", ["position"])
    for bad, what in [
        (raws[5][:-9], "truncated"),
        (raws[5][:30], "truncated"),
        (raws[5] + b"\0" * 8, "after the end"),
        (b"\x01\x00" + raws[5][2:], "encapsulation"),
        (b"", "encapsulation"),
    ]:
        batch = raws[:5] + [bad] + raws[6:]
        with pytest.raises(CdrDecodeError, match=r"JointState message 5 ") as err:
            dec.decode(batch)
        assert err.value.index == 5 and isinstance(err.value, ValueError), what
    # a corrupt string length inside a same-length group is caught by the structure check + walk
    bad = bytearray(raws[7])
    bad[4 + 8 : 4 + 12] = (200).to_bytes(4, "little")  # frame_id length
    with pytest.raises(CdrDecodeError, match="message 7 "):
        dec.decode(raws[:7] + [bytes(bad)] + raws[8:])
    # invalid UTF-8 in a requested string
    good = ser(joint_state(0, ["ab"] * 7, rng), "sensor_msgs/msg/JointState")
    bad = good.replace(b"ab\0", b"a\xff\0", 1)
    with pytest.raises(CdrDecodeError, match="message 3 .*'name'"):
        BatchDecoder(TS, "sensor_msgs/msg/JointState", ["name"]).decode([good] * 3 + [bad] + [good] * 10)


def test_trailing_padding_accepted():
    raw = ser(T["std_msgs/msg/Float64"](data=2.5), "std_msgs/msg/Float64")
    out = BatchDecoder(TS, "std_msgs/msg/Float64", ["data"]).decode([raw + b"\0\0\0"] * 9 + [raw])
    assert out["data"].tolist() == [2.5] * 10


# ---------------------------------------------------------------- random types (property test)

BASES = ["bool", "byte", "char", "int8", "uint8", "int16", "uint16", "int32", "uint32",
         "int64", "uint64", "float32", "float64", "string"]
NP = {"bool": np.bool_, "byte": np.int8, "char": np.uint8, "int8": np.int8, "uint8": np.uint8,
      "int16": np.int16, "uint16": np.uint16, "int32": np.int32, "uint32": np.uint32, "int64": np.int64,
      "uint64": np.uint64, "float32": np.float32, "float64": np.float64}


def random_types(rng, pkg):
    """Three random .msg types: Top uses Mid, Mid uses Leaf, with arrays/sequences of each."""
    defs = {}
    names = [f"{pkg}/msg/Leaf", f"{pkg}/msg/Mid", f"{pkg}/msg/Top"]
    for level, name in enumerate(names):
        lines = []
        for j in range(int(rng.integers(1, 6))):
            if level and rng.random() < 0.35:
                typ = names[level - 1].replace("/msg/", "/")
            else:
                typ = str(rng.choice(BASES))
                if typ == "string" and rng.random() < 0.3:
                    typ = "string<=12"
            form = rng.choice(["", "", f"[{int(rng.integers(1, 4))}]", "[]", "[<=5]"])
            lines.append(f"{typ}{form} f{j}")
        if level == 2 and rng.random() < 0.5:
            lines.insert(0, "std_msgs/Header header")
        defs[name] = "\n".join(lines) + "\n"
    ts = get_typestore(Stores.ROS2_JAZZY)
    for name, text in defs.items():
        ts.register(get_types_from_msg(text, name))
    return ts, names[-1]


def random_value(ts, desc, srng, vrng):
    kind, arg = desc[0], desc[1]
    if kind == 1:  # BASE
        base = arg[0]
        if base == "string":
            return "".join(srng.choice(list("abcé日_"), size=int(srng.integers(0, 6))).tolist())
        if base == "bool":
            return bool(vrng.integers(0, 2))
        if base.startswith("float"):
            x = float(vrng.standard_normal() * 10.0 ** int(vrng.integers(-3, 4)))
            if vrng.random() < 0.05:
                x = float(vrng.choice([np.nan, np.inf, -np.inf, -0.0]))
            return float(np.float32(x)) if base == "float32" else x
        info = np.iinfo(NP[base])
        return int(vrng.integers(info.min, info.max, endpoint=True, dtype=NP[base]))
    if kind == 2:  # NAME
        cls = ts.types[arg]
        return cls(*[random_value(ts, d, srng, vrng) for _, d in ts.fielddefs[arg][1]])
    sub = arg[0]
    n = arg[1] if kind == 3 else int(srng.integers(0, 4))
    items = [random_value(ts, sub, srng, vrng) for _ in range(n)]
    if sub[0] == 1 and sub[1][0] != "string":
        return np.array(items, dtype=NP[sub[1][0]])
    return items


@pytest.mark.parametrize("seed", range(40))
def test_random_types_match_rosbags(seed, monkeypatch):
    rng = np.random.default_rng(1000 + seed)
    ts, top = random_types(rng, f"rt{seed}")
    raws = []
    for i in range(int(rng.integers(0 if seed == 0 else 5, 40))):
        # mostly a few shared structures (fast path), some unique ones (slow path)
        sseed = int(rng.choice([0, 0, 0, 1, 1, 2, 1000 + i]))
        srng, vrng = np.random.default_rng(sseed), np.random.default_rng(10**6 + i)
        msg = ts.types[top](*[random_value(ts, d, srng, vrng) for _, d in ts.fielddefs[top][1]])
        raws.append(ser(msg, top, ts, little=bool(seed % 5)))
    check(ts, top, raws)
    monkeypatch.setattr(cdr, "MIN_GROUP", 1)  # every layout group through the vectorized path
    dec = check(ts, top, raws)
    assert dec.stats["slow"] == 0


def test_a_filled_template_is_what_rosbags_serializes():
    """CdrTemplate: a JointState serialized once, then other numbers written in: the bytes
    rosbags serializes for that message, bit for bit (strings and lengths kept, little and big endian)."""
    rng = np.random.default_rng(3)
    for little in (True, False):
        first = joint_state(0, JOINTS[:5], rng)
        template = cdr.CdrTemplate(TS, "sensor_msgs/msg/JointState", ser(first, "sensor_msgs/msg/JointState", little=little),
                                   ["header.stamp.sec", "header.stamp.nanosec", "position", "effort"])
        for i in range(1, 4):
            want = joint_state(i, JOINTS[:5], rng)
            want.velocity = first.velocity  # not a filled field: the template's stays
            got = template.fill({"position": want.position, "header.stamp.sec": want.header.stamp.sec,
                                 "effort": want.effort, "header.stamp.nanosec": want.header.stamp.nanosec})
            assert got == ser(want, "sensor_msgs/msg/JointState", little=little)
    with pytest.raises(ValueError, match="name"):
        cdr.CdrTemplate(TS, "sensor_msgs/msg/JointState", ser(first, "sensor_msgs/msg/JointState"), ["name"])


def test_a_template_ignores_bytes_after_its_message():
    """rclpy's serialize_message leaves bytes after a JointTrajectory's end; a template made from
    such bytes is the message alone."""
    point = TS.types["trajectory_msgs/msg/JointTrajectoryPoint"]
    empty, duration = np.zeros(0), TS.types["builtin_interfaces/msg/Duration"](0, 40_000_000)
    msg = TS.types["trajectory_msgs/msg/JointTrajectory"](
        header=TS.types["std_msgs/msg/Header"](stamp=TS.types["builtin_interfaces/msg/Time"](0, 0), frame_id=""),
        joint_names=JOINTS[:3], points=[point(np.zeros(3), empty, empty, empty, duration)])
    exact = ser(msg, "trajectory_msgs/msg/JointTrajectory")
    template = cdr.CdrTemplate(TS, "trajectory_msgs/msg/JointTrajectory", exact + bytes(12), ["points.positions"])
    msg.points[0].positions = np.array([0.5, -1.0, 2.0])
    assert template.fill({"points.positions": [0.5, -1.0, 2.0]}) == ser(msg, "trajectory_msgs/msg/JointTrajectory")
    with pytest.raises(cdr.CdrDecodeError, match="after the end"):  # a decoder still refuses them
        cdr.BatchDecoder(TS, "trajectory_msgs/msg/JointTrajectory", ["points.positions"]).decode([exact + bytes(12)])


def tf_message(children, rng, stamp_sec=1):
    T = TS.types
    transforms = [T["geometry_msgs/msg/TransformStamped"](
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](stamp_sec, 5), frame_id="world"),
        child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](*rng.normal(size=3)),
                                                   rotation=T["geometry_msgs/msg/Quaternion"](*rng.normal(size=4))))
        for child in children]
    return T["tf2_msgs/msg/TFMessage"](transforms=transforms)


def test_a_layout_reader_reads_what_rosbags_does_and_notices_a_changed_layout():
    """LayoutReader: messages of one layout read by offsets; one of the same length with other
    frame names, one of another length, and one in the other endian are each read right too."""
    fields = ["transforms.header.stamp.sec", "transforms.header.frame_id", "transforms.child_frame_id",
              "transforms.transform.translation.x", "transforms.transform.rotation.w"]
    reader = cdr.LayoutReader(TS, "tf2_msgs/msg/TFMessage", fields)
    rng = np.random.default_rng(5)
    cases = [(["link_a", "link_b"], True)] * 3 + [(["link_c", "link_d"], True), (["link_a"], True),
                                                 (["link_a", "link_b"], False), (["link_a", "link_b"], True)]
    for k, (children, little) in enumerate(cases):
        msg = tf_message(children, rng, stamp_sec=k)
        got = reader.read(ser(msg, "tf2_msgs/msg/TFMessage", little=little))
        assert got["transforms.child_frame_id"] == children and got["transforms.header.frame_id"] == ["world"] * len(children)
        assert got["transforms.header.stamp.sec"].tolist() == [k] * len(children)
        for field in ("translation.x", "rotation.w"):
            want = [getattr(getattr(t.transform, field.split(".")[0]), field[-1]) for t in msg.transforms]
            np.testing.assert_array_equal(got[f"transforms.transform.{field}"], want)
    good = ser(tf_message(["link_a", "link_b"], rng), "tf2_msgs/msg/TFMessage")
    with pytest.raises(CdrDecodeError):
        reader.read(good[:-9])  # a truncated message is walked in full, and refused
