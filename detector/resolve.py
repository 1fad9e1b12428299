"""Which model a detector builds for a robot it has just seen: one place, no I/O but files.

In order: the robot's own `info` reply (its URDF, end-effector frame, locked joints); the
preset that `info` names; the `--robot` setting; the shipped preset whose joints are
exactly the sample's. The Zenoh query for `info` is the service's business.
"""

from __future__ import annotations

from typing import NamedTuple

from . import wire
from .errors import ModelError
from .model import RobotModel
from .robots import PRESETS, robot_spec


class Resolved(NamedTuple):
    model: RobotModel
    source: str  # "info" or "preset" (wire.DetectorInfo.source)
    locked_joints: tuple[str, ...]  # joints a sample may carry that the model ignores


def resolve_model(names: tuple[str, ...], info: wire.Info | None = None,
                  why_no_info: str = "no reply", robot: str | None = None,
                  ee_frame: str | None = None, locked_joints: tuple[str, ...] = ()
                  ) -> Resolved:
    """The model for a robot whose first sample names the joints `names`; `info` is its
    info reply (None: `why_no_info`), `robot` / `ee_frame` / `locked_joints` the detector's
    settings. ModelError when nothing fits, saying what was tried."""
    errors = []
    if info is not None:
        try:
            model = RobotModel.from_urdf(info.urdf, info.ee_frame, info.locked_joints)
            model.name = info.robot
            return Resolved(model, "info", tuple(info.locked_joints))
        except ModelError as exc:
            errors.append(f"info's URDF: {exc}")
        if info.robot in PRESETS:
            return Resolved(RobotModel.preset(info.robot), "preset",
                            PRESETS[info.robot].locked_joints)
    else:
        errors.append(f"info: {why_no_info}")
    if robot:
        spec = robot_spec(robot, ee_frame, locked_joints)
        model = RobotModel.from_urdf(spec.urdf_path(), spec.ee_frame, spec.locked_joints)
        model.name = spec.name
        return Resolved(model, "preset", spec.locked_joints)
    for name, spec in PRESETS.items():  # a preset whose joints are exactly the sample's
        model = RobotModel.preset(name)
        if set(model.joint_names) == set(names) - set(spec.locked_joints):
            return Resolved(model, "preset", spec.locked_joints)
    raise ModelError("; ".join(errors) + "; no --robot given and no preset has joints "
                     f"{list(names)}")
