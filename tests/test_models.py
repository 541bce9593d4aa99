"""The robot and lever descriptions: generated from one parameter module, named as ROBOTIS names them."""

import xml.etree.ElementTree as ET

from envs import params, urdf


def test_checked_in_urdfs_are_generated_from_params():
    for path, text in urdf.generated().items():
        assert path.read_text() == text, f"{path.name} is stale: run `python -m envs.urdf`"


def test_robotis_joint_and_link_names():
    root = ET.fromstring(urdf.to_urdf(params.ARM))
    joints = {j.get("name"): j.get("type") for j in root.iter("joint")}
    assert joints == {
        "joint1": "revolute",
        "joint2": "revolute",
        "joint3": "revolute",
        "joint4": "revolute",
        "gripper_left_joint": "prismatic",
        "gripper_right_joint": "prismatic",
        "end_effector_joint": "fixed",
    }
    links = {link.get("name") for link in root.iter("link")}
    assert {
        "link1",
        "link5",
        "gripper_left_link",
        "gripper_right_link",
        "end_effector_link",
    } <= links
    right = next(j for j in root.iter("joint") if j.get("name") == "gripper_right_joint")
    assert right.find("mimic").get("joint") == "gripper_left_joint"


def test_urdf_carries_the_published_limits_and_lever_dynamics():
    arm = ET.fromstring(urdf.to_urdf(params.ARM))
    limits = {j.get("name"): j.find("limit") for j in arm.iter("joint") if j.find("limit") is not None}
    assert float(limits["joint3"].get("upper")) == 1.4
    assert float(limits["joint4"].get("lower")) == -1.7
    assert float(limits["joint2"].get("effort")) == params.XM430_STALL_TORQUE
    lever = ET.fromstring(urdf.to_urdf(params.LEVER))
    dynamics = next(lever.iter("joint")).find("dynamics")
    assert float(dynamics.get("friction")) == params.LEVER_FRICTION
    assert float(dynamics.get("damping")) == params.LEVER_DAMPING


def test_lever_friction_holds_the_stick_against_gravity_at_its_limits():
    inertial = params.LEVER.links[1].inertial
    import math

    gravity_torque = inertial.mass * 9.81 * inertial.com[2] * math.sin(params.LEVER_LIMIT)
    assert params.LEVER_FRICTION > 1.5 * gravity_torque
