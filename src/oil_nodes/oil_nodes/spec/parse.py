"""The spec's structure: its top-level keys, observation entries, cameras, action, reward and episodes.

``SpecParser.parse`` checks a whole spec, in the order a reader meets its keys,
and gives TaskSpec's fields; the checks of single values and of message types
are its bases' (oil_nodes.spec.keys, oil_nodes.spec.messages).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from oil_nodes import msgtypes
from oil_nodes.camera import CAMERA_TYPES, CHANNELS, NAME_PATTERN, CameraSpec
from oil_nodes.spec.fields import ActionSpec, EpisodeSpec, ObservationSource, RewardSpec
from oil_nodes.spec.messages import MessageChecks

SPEC_VERSION = 1
LABELS = ("expert", "unlabelled")
EPISODE_SOURCES = ("episode_events", "per_bag", "gap")
ON_STALE = ("drop", "keep")
ON_NONFINITE = ("reject", "drop")
DEFAULT_STALE_PERIODS = 3  # max_age_s when a topic does not set one


class SpecParser(MessageChecks):
    """Checks a spec's data into TaskSpec's fields; every error names the file and the key."""

    TOP_KEYS = {
        "version", "task", "description", "rate_hz", "observation", "action",
        "reward", "episodes", "labels", "on_stale", "on_nonfinite", "observation_order", "types",
    }

    def parse(self, data: Any) -> dict[str, Any]:
        d = self.mapping(data, "", self.TOP_KEYS, ["task", "rate_hz", "observation", "action", "episodes"])
        if d.get("version", SPEC_VERSION) != SPEC_VERSION:
            raise self.fail("version", f"unsupported spec version {d['version']!r} (this oil reads {SPEC_VERSION})")
        task = self.string(d["task"], "task")
        rate = self.number(d["rate_hz"], "rate_hz", positive=True)
        own_types, bag_types = self.types(d.get("types"))
        if own_types or bag_types:
            self.store = msgtypes.store_with({**own_types, **bag_types})

        obs_items = d["observation"]
        if not isinstance(obs_items, list) or not obs_items:
            raise self.fail("observation", "expected a non-empty list of topics")
        observation, cameras = [], []
        for i, item in enumerate(obs_items):
            key = f"observation[{i}]"
            if isinstance(item, dict) and "image" in item:
                self.mapping(item, key, {"image"}, ["image"])
                cameras.append(self.camera(item["image"], f"{key}.image", rate))
                continue
            is_tf = isinstance(item, dict) and "tf" in item
            item = self.mapping(item, key, {"tf", "fields", "max_age_s", "clip"} if is_tf else
                                {"topic", "type", "joints", "names", "fields", "size", "max_age_s", "omit", "clip"},
                                [] if is_tf else ["topic", "type"])
            if "max_age_s" not in item:
                max_age = DEFAULT_STALE_PERIODS / rate
            elif item["max_age_s"] is None:
                max_age = None
            else:
                max_age = self.number(item["max_age_s"], f"{key}.max_age_s", positive=True)
            if is_tf:
                src = self.tf_entry(item, key, max_age)
            else:
                src = self.topic_fields(item, key, ObservationSource, max_age_s=max_age)
            omit = self.omit(item.get("omit"), f"{key}.omit", src)
            clip = self.clip(item.get("clip"), f"{key}.clip", src)
            src = ObservationSource(**{**src.__dict__, "omit": omit, "clip": clip})
            if src.dim == 0:
                raise self.fail(f"{key}.omit", "leaves nothing of the topic in the observation")
            observation.append(src)
        if not observation:
            raise self.fail("observation", "has no vector entry (a topic or tf); cameras sit beside the vector")
        topics = [s.topic for s in observation]
        for i, t in enumerate(topics):
            if topics.index(t) != i:
                raise self.fail(f"observation[{i}].topic", f"{t} is listed twice; list all its fields in one entry")
        names = [c.name for c in cameras]
        camera_keys = [f"observation[{i}].image" for i, item in enumerate(obs_items)
                       if isinstance(item, dict) and "image" in item]
        for k, cam in enumerate(cameras):
            if names.index(cam.name) != k:
                raise self.fail(f"{camera_keys[k]}.name", f"camera {cam.name!r} is named twice")
            if cam.topic in topics or [c.topic for c in cameras].index(cam.topic) != k:
                raise self.fail(f"{camera_keys[k]}.topic", f"{cam.topic} is also another observation entry's topic")

        order = self.order(d.get("observation_order"), "observation_order", observation)

        a = self.mapping(d["action"], "action", {"topic", "type", "joints", "names", "fields", "size", "low", "high",
                                                 "relative_to", "max_step"}, ["topic", "type", "low", "high"])
        action = self.topic_fields(a, "action", ActionSpec, low=(), high=())
        low = self.bounds(a["low"], "action.low", action.dim)
        high = self.bounds(a["high"], "action.high", action.dim)
        for i, (lo, hi) in enumerate(zip(low, high)):
            if not lo < hi:
                raise self.fail(f"action.high[{i}]", f"must be > action.low[{i}] ({hi} <= {lo})")
        relative_to = self.relative_to(a.get("relative_to"), "action.relative_to", action,
                                       [n for s in observation for n in s.names()])
        max_step = self.max_step(a.get("max_step"), "action.max_step", action.dim, bool(relative_to))
        action = ActionSpec(**{**action.__dict__, "low": low, "high": high, "relative_to": relative_to,
                               "max_step": max_step})
        if action.topic in topics or action.topic in [c.topic for c in cameras]:
            raise self.fail("action.topic", f"{action.topic} is also an observation topic")

        reward = None
        if d.get("reward") is not None:
            r = self.mapping(d["reward"], "reward", {"topic", "type", "field"}, ["topic", "type"])
            rtype = self.msg_type(r["type"], "reward.type")
            rfield = self.string(r.get("field", "data"), "reward.field")
            why = msgtypes.check_scalar_path(rtype, rfield, self.store)
            if why:
                raise self.fail("reward.field", why)
            reward = RewardSpec(self.topic(r["topic"], "reward.topic"), rtype, rfield)

        e = self.mapping(d["episodes"], "episodes", {"from", "topic", "gap_s"}, ["from"])
        esource = self.choice(e["from"], "episodes.from", EPISODE_SOURCES)
        if esource == "episode_events":
            episodes = EpisodeSpec(esource, topic=self.topic(e.get("topic"), "episodes.topic"))
        elif esource == "gap":
            episodes = EpisodeSpec(esource, gap_s=self.number(e.get("gap_s"), "episodes.gap_s", positive=True))
        else:
            episodes = EpisodeSpec(esource)
        for k in ("topic", "gap_s"):
            if k in e and getattr(episodes, k) is None:
                raise self.fail(f"episodes.{k}", f"does not apply to episodes from {esource}")

        labels = self.mapping(d.get("labels", {}), "labels", {"default"}, [])
        default_label = self.choice(labels.get("default", "unlabelled"), "labels.default", LABELS)

        # Stored with the spec (datasets, checkpoints): its own types, and the bags' it uses.
        used = msgtypes.referenced({src.type for src in observation} | {action.type} |
                                   ({reward.type} if reward else set()), self.store)
        kept = {**own_types, **{name: text for name, text in bag_types.items() if name in used}}
        raw = {**data, "types": {name: {"msg": text} for name, text in kept.items()}} if kept else data
        return dict(
            task=task,
            rate_hz=rate,
            observation=tuple(observation),
            action=action,
            reward=reward,
            episodes=episodes,
            default_label=default_label,
            on_stale=self.choice(d.get("on_stale", "drop"), "on_stale", ON_STALE),
            on_nonfinite=self.choice(d.get("on_nonfinite", "reject"), "on_nonfinite", ON_NONFINITE),
            description=str(d.get("description", "")),
            order=order,
            cameras=tuple(cameras),
            raw=raw,
        )

    CAMERA_KEYS = {"name", "topic", "type", "height", "width", "channels", "crop", "max_age_s", "rate_hz"}

    def camera(self, value: Any, key: str, task_rate: float) -> CameraSpec:
        """An ``image:`` observation entry (docs/cameras.md)."""
        c = self.mapping(value, key, self.CAMERA_KEYS, ["name", "topic", "type", "height", "width", "channels"])
        name = self.string(c["name"], f"{key}.name")
        if not NAME_PATTERN.fullmatch(name) or name == "state":
            raise self.fail(f"{key}.name", f"{name!r}: letters a-z, digits and _ only, and not 'state'")
        mtype = self.choice(msgtypes.normalize(self.string(c["type"], f"{key}.type")), f"{key}.type", CAMERA_TYPES)
        height = self.integer(c["height"], f"{key}.height", 1)
        width = self.integer(c["width"], f"{key}.width", 1)
        channels = self.choice(c["channels"], f"{key}.channels", CHANNELS)
        crop = None
        if c.get("crop") is not None:
            if not isinstance(c["crop"], list) or len(c["crop"]) != 4:
                raise self.fail(f"{key}.crop", f"expected [top, left, height, width], got {c['crop']!r}")
            crop = tuple(self.integer(v, f"{key}.crop[{i}]", 0 if i < 2 else 1) for i, v in enumerate(c["crop"]))
        rate_hz = self.number(c["rate_hz"], f"{key}.rate_hz", positive=True) if c.get("rate_hz") is not None else None
        if "max_age_s" not in c:  # three of the camera's periods, or of the task's when it gives no rate
            max_age = DEFAULT_STALE_PERIODS / (rate_hz or task_rate)
        elif c["max_age_s"] is None:
            max_age = None
        else:
            max_age = self.number(c["max_age_s"], f"{key}.max_age_s", positive=True)
        return CameraSpec(name=name, topic=self.topic(c["topic"], f"{key}.topic"), type=mtype, height=height,
                          width=width, channels=channels, crop=crop, max_age_s=max_age, rate_hz=rate_hz)

    def relative_to(self, value: Any, key: str, action: ActionSpec, names: Sequence[str]) -> tuple[str, ...]:
        """action.relative_to: one observation name per action dimension, or a prefix that the
        action's own last name parts complete (``/joint_states/position``: each joint's measured
        position for that joint's target)."""
        if value is None:
            return ()
        if isinstance(value, str):
            prefix = value.rstrip("/")
            wanted = tuple(f"{prefix}/{n.rsplit('/', 1)[-1]}" for n in action.names())
        else:
            wanted = self.string_list(value, key)
            if len(wanted) != action.dim:
                raise self.fail(key, f"names {len(wanted)} observation entries for {action.dim} action dimensions")
        for i, name in enumerate(wanted):
            if name not in names:
                raise self.fail(key if isinstance(value, str) else f"{key}[{i}]",
                                f"{name!r} is not in the observation vector (its names: {', '.join(names)})")
        return wanted

    def max_step(self, value: Any, key: str, dim: int, relative: bool) -> tuple[float, ...]:
        """action.max_step: with relative_to, the largest step a command takes from the observed
        value in one control period (a number for every dimension, or one each)."""
        if not relative:
            if value is not None:
                raise self.fail(key, "applies to relative actions only (set relative_to)")
            return ()
        if value is None:
            raise self.fail(key, "needed with relative_to: the largest step a command takes from the observed "
                                 "value in one control period (a number, or one per action dimension)")
        steps = self.bounds(value, key, dim) if isinstance(value, list) else (self.number(value, key),) * dim
        for i, v in enumerate(steps):
            if not v > 0:
                raise self.fail(key if not isinstance(value, list) else f"{key}[{i}]", f"must be > 0, got {v}")
        return steps

    def order(self, value: Any, key: str, observation: Sequence[ObservationSource]) -> tuple[int, ...]:
        """observation_order: a list of name prefixes (``/joint_states/position``,
        ``/odom/pose``); the vector takes the names that start with each prefix,
        in entry order, prefix after prefix. Every name must match exactly one."""
        if value is None:
            return ()
        prefixes = self.string_list(value, key)
        names = [n for s in observation for n in s.names()]
        order: list[int] = []
        owner: dict[int, str] = {}
        for i, prefix in enumerate(prefixes):
            hits = [k for k, n in enumerate(names) if n.startswith(prefix)]
            if not hits:
                raise self.fail(f"{key}[{i}]", f"{prefix!r} starts none of the observation's names")
            for k in hits:
                if k in owner:
                    raise self.fail(f"{key}[{i}]", f"{names[k]} is also matched by {owner[k]!r}")
                owner[k] = prefix
            order += hits
        missing = [n for k, n in enumerate(names) if k not in owner]
        if missing:
            raise self.fail(key, f"no prefix matches {missing}")
        return tuple(order)
