"""Robot presets: URDFs shipped by pybullet_data, with their end-effector frames.

The data folder is located with `importlib.util.find_spec`, so the detector core never
imports PyBullet itself.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

from .errors import ModelError


@dataclass(frozen=True)
class RobotSpec:
    """A named robot: a URDF path (absolute, or relative to pybullet_data), its end-effector
    frame, and the joints locked out of the model (e.g. a gripper's fingers)."""

    name: str
    urdf: str
    ee_frame: str
    locked_joints: tuple[str, ...] = ()

    def urdf_path(self) -> Path:
        path = Path(self.urdf)
        return path if path.is_absolute() else pybullet_data_path() / path


PRESETS: dict[str, RobotSpec] = {
    "iiwa": RobotSpec("iiwa", "kuka_iiwa/model.urdf", "lbr_iiwa_link_7"),
    "panda": RobotSpec(
        "panda",
        "franka_panda/panda.urdf",
        "panda_hand",
        ("panda_finger_joint1", "panda_finger_joint2"),
    ),
}


def pybullet_data_path() -> Path:
    """Folder of the `pybullet_data` package (URDFs and meshes), without importing pybullet."""
    spec = importlib.util.find_spec("pybullet_data")
    if spec is None or not spec.submodule_search_locations:
        raise ModelError("pybullet_data is not installed; install the 'pybullet' package")
    return Path(next(iter(spec.submodule_search_locations)))


def robot_spec(name_or_urdf: str, ee_frame: str | None = None,
               locked_joints: tuple[str, ...] = ()) -> RobotSpec:
    """A preset by name ('iiwa', 'panda'), or any URDF by path with its end-effector frame."""
    if name_or_urdf in PRESETS and ee_frame is None and not locked_joints:
        return PRESETS[name_or_urdf]
    if name_or_urdf in PRESETS:
        base = PRESETS[name_or_urdf]
        return RobotSpec(base.name, base.urdf, ee_frame or base.ee_frame,
                         locked_joints or base.locked_joints)
    if ee_frame is None:
        if name_or_urdf.endswith(".urdf") or Path(name_or_urdf).is_file():
            raise ModelError(f"robot {name_or_urdf!r} is a URDF: give its end-effector frame "
                             "too (--ee-frame, or ee_frame in a scenario's [robot])")
        raise ModelError(
            f"unknown robot {name_or_urdf!r}: use one of {sorted(PRESETS)} or give a URDF path "
            "together with its end-effector frame (--ee-frame)")
    return RobotSpec(Path(name_or_urdf).stem, str(Path(name_or_urdf).resolve()), ee_frame,
                     tuple(locked_joints))
