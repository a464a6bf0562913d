"""Paths that come from others: a checkpoint asked for over ~/load (any node on the domain may),
the .msg files a task spec names. Each refusal names the path."""

import os

import pytest

from oil_nodes.checkpoint import CheckpointError, allowed_checkpoint
from oil_nodes.nodes import spec_check
from oil_nodes.spec import SpecError, TaskSpec
from robot_bags import ACME_ARM_STATE, ACME_SPEC


@pytest.fixture
def dirs(tmp_path):
    served, extra, elsewhere = (tmp_path / d for d in ("served", "extra", "elsewhere"))
    for d in (served, extra, elsewhere):
        d.mkdir()
        (d / "p.safetensors").write_bytes(b"x" * 100)
    return served, extra, elsewhere


def test_a_checkpoint_loads_only_from_the_configured_directories(dirs):
    served, extra, elsewhere = dirs
    assert allowed_checkpoint(served / "p.safetensors", [served, extra], 1000) == (served / "p.safetensors").resolve()
    assert allowed_checkpoint(extra / "p.safetensors", [served, extra], 1000) == (extra / "p.safetensors").resolve()
    with pytest.raises(CheckpointError, match=f"checkpoint {elsewhere / 'p.safetensors'}: outside the directories"):
        allowed_checkpoint(elsewhere / "p.safetensors", [served, extra], 1000)
    with pytest.raises(CheckpointError, match="outside the directories"):  # .. does not climb out either
        allowed_checkpoint(served / ".." / "elsewhere" / "p.safetensors", [served], 1000)


def test_a_symlink_out_of_the_directories_is_refused(dirs):
    served, _, elsewhere = dirs
    os.symlink(elsewhere / "p.safetensors", served / "link.safetensors")
    with pytest.raises(CheckpointError, match=f"checkpoint {served / 'link.safetensors'}: a symlink to "
                                              f"{elsewhere / 'p.safetensors'}, outside the directories"):
        allowed_checkpoint(served / "link.safetensors", [served], 1000)
    os.symlink(served / "p.safetensors", served / "inside.safetensors")  # a link that stays in is fine
    assert allowed_checkpoint(served / "inside.safetensors", [served], 1000) == served / "p.safetensors"


def test_a_checkpoint_over_the_size_limit_is_refused(dirs):
    served = dirs[0]
    with pytest.raises(CheckpointError, match=f"checkpoint {served / 'p.safetensors'}: 100 bytes, over the 99 bytes"):
        allowed_checkpoint(served / "p.safetensors", [served], 99)
    with pytest.raises(CheckpointError, match="no such file"):
        allowed_checkpoint(served / "none.safetensors", [served], 99)


def spec_with_types(folder, msg_path):
    folder.mkdir(exist_ok=True)
    spec = folder / "acme.yaml"
    spec.write_text(ACME_SPEC + f"types:\n  acme_msgs/msg/ArmState: {msg_path}\n")
    return spec


def test_spec_types_stay_in_the_spec_folder_unless_allowed(tmp_path, capsys):
    (tmp_path / "ArmState.msg").write_text(ACME_ARM_STATE)
    inside = spec_with_types(tmp_path / "robot", "msg/ArmState.msg")
    (tmp_path / "robot" / "msg").mkdir()
    (tmp_path / "robot" / "msg" / "ArmState.msg").write_text(ACME_ARM_STATE)
    assert TaskSpec.load(inside).obs_dim == 6

    for given in ("../ArmState.msg", str(tmp_path / "ArmState.msg")):  # relative and absolute
        spec = spec_with_types(tmp_path / "robot", given)
        with pytest.raises(SpecError, match=r"types.acme_msgs/msg/ArmState: .*ArmState.msg is outside the spec's "
                                            r"folder .*robot .*--allow-outside-types"):
            TaskSpec.load(spec)
        assert TaskSpec.load(spec, allow_outside_types=True).obs_dim == 6
    assert spec_check.main([str(spec)]) == 1
    assert "is outside the spec's folder" in capsys.readouterr().err
    assert spec_check.main([str(spec), "--allow-outside-types"]) == 0

    os.symlink(tmp_path / "ArmState.msg", tmp_path / "robot" / "msg" / "Linked.msg")  # a symlink that leads out
    with pytest.raises(SpecError, match=r"msg/Linked.msg is outside the spec's folder"):
        TaskSpec.load(spec_with_types(tmp_path / "robot", "msg/Linked.msg"))


def test_the_ingest_command_takes_the_flag_too(tmp_path, capsys):
    from oil_nodes.nodes import ingest as ingest_cli
    from robot_bags import write_acme_mcap

    (tmp_path / "ArmState.msg").write_text(ACME_ARM_STATE)
    spec = spec_with_types(tmp_path / "robot", "../ArmState.msg")
    write_acme_mcap(tmp_path / "arm.mcap", 20)
    args = [str(tmp_path / "arm.mcap"), "--spec", str(spec), "-o", str(tmp_path / "arm.oilds")]
    assert ingest_cli.main(args) == 1
    assert "ArmState.msg is outside the spec's folder" in capsys.readouterr().err
    assert not (tmp_path / "arm.oilds").exists()
    assert ingest_cli.main(args + ["--allow-outside-types"]) == 0
