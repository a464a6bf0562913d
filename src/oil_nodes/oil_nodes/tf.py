"""Frames from /tf and /tf_static (tf2_msgs/TFMessage): the pose of one frame in
another, composed through the tree, as of a time. ROS-free (no rclpy).

Why not tf2_ros: its buffer needs a running node and answers one lookup at a
time; ingest needs the pose at every sample time of a bag, vectorized, with
the freshness rules of the other observation topics. The rules here:

* An edge is a transform from ``header.frame_id`` (parent) to
  ``child_frame_id`` (child): the child's pose in the parent's frame. Each
  frame has one parent (a tree, as tf2 requires).
* As of time t, an edge's transform is its latest one stamped at or before t,
  never a later one (no interpolation: the same as-of rule as every topic). A
  static edge (from /tf_static) holds for all time.
* The pose of ``child`` in ``parent``: up from ``parent`` to the lowest common
  ancestor (inverted edges), then down to ``child``.
* Freshness: the oldest stamp among the moving edges used; a path of static
  edges only is never stale.

Poses are 7 numbers: position x, y, z and orientation quaternion x, y, z, w
(ROS order), the quaternion with w >= 0 (q and -q are one rotation; one sign
keeps a policy's input continuous).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from oil_nodes.spec import POSE_FIELDS  # noqa: F401  (the order of a pose's 7 numbers)

NEVER_STALE = np.iinfo(np.int64).max // 4
# A TFMessage's fields as TfTree.add_columns reads them.
TF_COLUMNS = ("transforms.header.stamp.sec", "transforms.header.stamp.nanosec", "transforms.header.frame_id",
              "transforms.child_frame_id", *(f"transforms.transform.translation.{c}" for c in "xyz"),
              *(f"transforms.transform.rotation.{c}" for c in "xyzw"))


def _hamilton(aw, ax, ay, az, bw, bx, by, bz):
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _conj_hamilton_tensor() -> np.ndarray:
    """H with (conj(a) * b)_i = sum_jk H[i, j, k] a_j b_k (quaternions w x y z)."""
    e = np.eye(4)
    h = np.array([[_hamilton(*(e[j] * [1.0, -1.0, -1.0, -1.0]), *e[k]) for k in range(4)] for j in range(4)])
    return h.transpose(2, 0, 1)


# conj(a) * b of [N, 4] quaternions (MuJoCo's w x y z) in one call, as mju_negQuat then mju_mulQuat:
# np.einsum("ijk,nj,nk->ni", CONJ_HAMILTON, a, b).
CONJ_HAMILTON = _conj_hamilton_tensor()


def _qrot(q, v):
    w, x, y, z = q
    tx, ty, tz = 2.0 * (y * v[2] - z * v[1]), 2.0 * (z * v[0] - x * v[2]), 2.0 * (x * v[1] - y * v[0])
    return (v[0] + w * tx + y * tz - z * ty, v[1] + w * ty + z * tx - x * tz, v[2] + w * tz + x * ty - y * tx)


def _compose_latest(edges: list, ups: int) -> tuple[np.ndarray, int]:
    """``TfTree._compose`` for one pose from each edge's newest transform (the first ``ups`` walked
    up, inverted), in plain floats: a live lookup runs at every control step, where numpy's
    per-call cost on single rows was most of it."""
    quat, trans, fresh = (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), NEVER_STALE
    for k, edge in enumerate(edges):
        x, y, z, w = edge.rotations[-1]
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        q, tr = (w / norm, x / norm, y / norm, z / norm), edge.translations[-1]
        if k < ups:
            q = (q[0], -q[1], -q[2], -q[3])
            tr = tuple(-c for c in _qrot(q, tr))
        trans = tuple(a + b for a, b in zip(trans, _qrot(quat, tr)))
        quat = _hamilton(*quat, *q)
        if not edge.static:
            fresh = min(fresh, edge.times[-1])
    sign = -1.0 if next((c for c in quat if c != 0.0), 1.0) < 0 else 1.0
    return np.array([*trans, sign * quat[1], sign * quat[2], sign * quat[3], sign * quat[0]]), int(fresh)


def pose_message(pose: np.ndarray) -> SimpleNamespace:
    """A frame entry's pose (x y z, then quaternion x y z w) as a geometry_msgs/Pose-like
    object, the shape the spec's frame fields read."""
    return SimpleNamespace(position=SimpleNamespace(x=pose[0], y=pose[1], z=pose[2]),
                           orientation=SimpleNamespace(x=pose[3], y=pose[4], z=pose[5], w=pose[6]))


class TfError(ValueError):
    """No path between two frames, or no transform yet; the message names the frames."""


@dataclass
class _Edge:
    parent: str
    static: bool
    times: list = field(default_factory=list)
    translations: list = field(default_factory=list)
    rotations: list = field(default_factory=list)  # x, y, z, w

    def arrays(self):
        order = np.argsort(np.asarray(self.times, dtype=np.int64), kind="stable")
        return (np.asarray(self.times, dtype=np.int64)[order], np.asarray(self.translations, dtype=np.float64)[order],
                np.asarray(self.rotations, dtype=np.float64)[order])


class TfTree:
    """``latest_only``: keep each edge's newest transform alone (live use: a lookup is always as
    of now, and a tree that kept every transform would grow and slow down with every step)."""

    def __init__(self, latest_only: bool = False):
        self.edges: dict[str, _Edge] = {}  # child -> the edge from its parent
        self.latest_only = latest_only

    def add(self, parent: str, child: str, stamp_ns: int, translation, rotation, static: bool = False) -> None:
        """One transform: ``child``'s pose in ``parent`` (translation xyz, quaternion xyzw)."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        edge = self.edges.get(child)
        if edge is None or edge.parent != parent or edge.static != static:
            # A frame re-parented (or made static) starts over: tf2 keeps one parent per frame.
            edge = self.edges[child] = _Edge(parent, static)
        if static or self.latest_only:  # a static transform replaces the one before
            if not static and edge.times and edge.times[-1] > stamp_ns:
                return  # an older transform, late: the newer one stands
            edge.times, edge.translations, edge.rotations = [], [], []
        edge.times.append(int(stamp_ns))
        edge.translations.append([float(v) for v in translation])
        edge.rotations.append([float(v) for v in rotation])

    def add_message(self, msg, static: bool = False) -> None:
        """A tf2_msgs/TFMessage (rclpy's or rosbags' objects)."""
        for t in msg.transforms:
            s = t.header.stamp
            tr, rot = t.transform.translation, t.transform.rotation
            self.add(t.header.frame_id, t.child_frame_id, int(s.sec) * 1_000_000_000 + int(s.nanosec),
                     (tr.x, tr.y, tr.z), (rot.x, rot.y, rot.z, rot.w), static)

    def add_columns(self, values: dict, static: bool = False) -> None:
        """A TFMessage read as columns (cdr.LayoutReader with ``TF_COLUMNS``)."""
        t = "transforms.transform."
        stamps = values["transforms.header.stamp.sec"] * 1_000_000_000 + values["transforms.header.stamp.nanosec"]
        translations = np.stack([values[f"{t}translation.{c}"] for c in "xyz"], axis=1).tolist()
        rotations = np.stack([values[f"{t}rotation.{c}"] for c in "xyzw"], axis=1).tolist()
        for parent, child, stamp, tr, rot in zip(values["transforms.header.frame_id"], values["transforms.child_frame_id"],
                                                 stamps.tolist(), translations, rotations):
            self.add(parent, child, stamp, tr, rot, static)

    def _chain(self, frame: str) -> list[str]:
        """``frame`` and its ancestors, up to the root."""
        out = [frame]
        while out[-1] in self.edges:
            out.append(self.edges[out[-1]].parent)
            if len(out) > len(self.edges) + 1:
                raise TfError(f"frames: a loop through {out[-1]!r}")
        return out

    def path(self, parent: str, child: str) -> tuple[list[str], list[str]]:
        """(frames whose edges are walked up from ``parent``, frames whose edges are walked
        down to ``child``): each list names the child end of its edges."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        up, down = self._chain(parent), self._chain(child)
        common = next((f for f in up if f in down), None)
        if common is None:
            known = sorted(set(self.edges) | {e.parent for e in self.edges.values()})
            raise TfError(f"no transform from frame {parent!r} to {child!r} (frames: {', '.join(known) or 'none'})")
        return up[:up.index(common)], down[:down.index(common)][::-1]

    def series(self, parent: str, child: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pose of ``child`` in ``parent`` at every time one of the path's edges changes,
        from the first time all of them are known: (times, poses [n, 7], freshness times)."""
        up, down = self.path(parent, child)
        edges = [self.edges[f] for f in up + down]
        arrays = [e.arrays() for e in edges]
        moving = [a for e, a in zip(edges, arrays) if not e.static]
        start = max([a[0][0] for a in moving], default=min([a[0][0] for a in arrays], default=0))
        times = np.unique(np.concatenate([a[0] for a in moving])) if moving else np.array([start], dtype=np.int64)
        times = times[times >= start]
        return times, self._compose(up, down, arrays, times), self._freshness(edges, arrays, times)

    def lookup(self, parent: str, child: str) -> tuple[np.ndarray, int]:
        """The pose of ``child`` in ``parent`` from the latest transform of every edge,
        and its freshness time (for live use)."""
        up, down = self.path(parent, child)
        edges = [self.edges[f] for f in up + down]
        if self.latest_only:
            return _compose_latest(edges, len(up))
        arrays = [e.arrays() for e in edges]
        now = np.array([max(a[0][-1] for a in arrays)], dtype=np.int64)
        return self._compose(up, down, arrays, now)[0], int(self._freshness(edges, arrays, now)[0])

    @staticmethod
    def _compose(up, down, arrays, times) -> np.ndarray:
        from scipy.spatial.transform import Rotation  # here: only specs with frames pay for the import

        n = len(times)
        rot, trans = Rotation.identity(n), np.zeros((n, 3))

        def at(k):
            t, tr, q = arrays[k]
            idx = np.maximum(np.searchsorted(t, times, side="right") - 1, 0)
            return Rotation.from_quat(q[idx]), tr[idx]

        # parent <- ... <- common (inverted edges), then common -> ... -> child
        for k in range(len(up)):
            r, tr = at(k)
            inv = r.inv()
            trans, rot = trans + rot.apply(-inv.apply(tr)), rot * inv
        for k in range(len(up), len(up) + len(down)):
            r, tr = at(k)
            trans, rot = trans + rot.apply(tr), rot * r
        return np.concatenate([trans, rot.as_quat(canonical=True)], axis=1)  # w >= 0: no sign flips between samples

    @staticmethod
    def _freshness(edges, arrays, times) -> np.ndarray:
        fresh = np.full(len(times), NEVER_STALE, dtype=np.int64)
        for e, (t, _, _) in zip(edges, arrays):
            if not e.static:
                fresh = np.minimum(fresh, t[np.maximum(np.searchsorted(t, times, side="right") - 1, 0)])
        return fresh
