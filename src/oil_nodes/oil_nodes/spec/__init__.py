"""The task spec: one YAML file that says what a robot's observation and action are.

Ingest reads bags through it, datasets and checkpoints store it, the policy
server builds observations and publishes actions through it, and the sim
bridge speaks its topics. So one observation vector means the same thing from
a bag, a live robot and the simulator. The format is documented in docs/spec.md.

The spec is validated once, here, into frozen dataclasses; the rest of the
code trusts it. Every error names the file and the key that is wrong.

The package by role; import from ``oil_nodes.spec`` itself, which holds every name:
  * fields: the layouts (which numbers a topic gives, read from and written into messages);
  * task: TaskSpec, the validated spec and the vectors it defines;
  * parse: the spec's structure, checked into TaskSpec's fields;
  * messages: validation against message definitions (Jazzy's, the spec's, the bags');
  * keys: the checks of single values, each error naming its key.
"""

from oil_nodes.camera import CAMERA_TYPES, CHANNELS, NAME_PATTERN, CameraSpec
from oil_nodes.spec.fields import (
    EPISODE_EVENT,
    JOINT_STATE,
    JOINT_STATE_FIELDS,
    JOINT_TRAJECTORY,
    JOINT_TRAJECTORY_FIELDS,
    JOINT_TRAJECTORY_POINT,
    NAMED_TYPES,
    POSE_FIELDS,
    TF_MESSAGE,
    TF_TOPICS,
    ActionSpec,
    EpisodeSpec,
    MessageError,
    ObservationSource,
    RewardSpec,
    TopicFields,
    checked_vector,
)
from oil_nodes.spec.keys import SpecError
from oil_nodes.spec.parse import (
    DEFAULT_STALE_PERIODS,
    EPISODE_SOURCES,
    LABELS,
    ON_NONFINITE,
    ON_STALE,
    SPEC_VERSION,
)
from oil_nodes.spec.task import TaskSpec, load_yaml

__all__ = [
    "CAMERA_TYPES", "CHANNELS", "DEFAULT_STALE_PERIODS", "EPISODE_EVENT", "EPISODE_SOURCES", "JOINT_STATE",
    "JOINT_STATE_FIELDS", "JOINT_TRAJECTORY", "JOINT_TRAJECTORY_FIELDS", "JOINT_TRAJECTORY_POINT", "LABELS",
    "NAMED_TYPES", "NAME_PATTERN", "ON_NONFINITE", "ON_STALE", "POSE_FIELDS", "SPEC_VERSION", "TF_MESSAGE",
    "TF_TOPICS", "ActionSpec", "CameraSpec", "EpisodeSpec", "MessageError", "ObservationSource", "RewardSpec",
    "SpecError", "TaskSpec", "TopicFields", "checked_vector", "load_yaml",
]
