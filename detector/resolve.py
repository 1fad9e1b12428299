"""The robot description on the wire, both ways, and which model a detector builds: one
place, no I/O but files.

`info_for` builds the `info` message a robot's side serves: the URDF by content (its text and
SHA-256) and, for a shipped preset, the preset's name. `description_path` turns a received
`info` into a local URDF file: the receiver's own copy of the preset when the hashes match
(its meshes resolve), else the text saved in a cache folder under its hash (dynamics need
no meshes; a 3D view draws what it can find). `resolve_model` picks the model for a robot:
its `info`; the preset that `info` names; the `--robot` setting; the shipped preset whose
joints are exactly the sample's. The Zenoh query for `info` is the services' business.
"""

from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path
from typing import Any, NamedTuple

from . import wire
from .errors import ModelError
from .model import RobotModel
from .robots import PRESETS, robot_spec

CACHE_DIR = Path(os.environ.get("NULLGUARD_CACHE", Path(tempfile.gettempdir()) /
                                 f"nullguard-{os.getuid()}")) / "urdf"


#: folders a received URDF's package:// meshes are also looked for in (ROS's own variable:
#: a folder holding the packages; the dashboard's copy of a URDF sits in a cache folder)
PACKAGE_PATH_ENV = "ROS_PACKAGE_PATH"


def urdf_folders(urdf: Path) -> list[Path]:
    """The URDF's folder and up to three above it: where its package:// meshes are looked
    for first (a ROS package's layout, or a copied URDF)."""
    return [urdf.parent, *urdf.parent.parents][:4]


def mesh_file(urdf: Path, filename: str) -> Path | None:
    """The file a URDF's <mesh filename> names, or None if it is nowhere: a path relative
    to the URDF (or file://, or absolute), or package://<pkg>/path, looked for as <pkg>/path
    and as path in the URDF's folder and up to three above it (a ROS package's layout, or a
    copied URDF), then in each folder of $ROS_PACKAGE_PATH."""
    if filename.startswith("package://"):
        pkg, _, path = filename.removeprefix("package://").partition("/")
        roots = urdf_folders(urdf) + [
            Path(p) for p in os.environ.get(PACKAGE_PATH_ENV, "").split(os.pathsep) if p]
        candidates = [c for d in roots for c in (d / pkg / path, d / path)]
    else:
        rest = Path(filename.removeprefix("file://"))
        candidates = [rest if rest.is_absolute() else urdf.parent / rest]
    return next((p for p in candidates if p.is_file()), None)


def info_for(model: RobotModel, urdf_path: str | Path, locked_joints: tuple[str, ...] = (),
             robot: str | None = None) -> wire.Info:
    """The `info` message of a robot loaded from `urdf_path` (the file is sent by content;
    `robot` names it, and if it is a shipped preset's file the preset is named too)."""
    path = Path(urdf_path)
    text = path.read_text(encoding="utf-8")
    preset = next((name for name, spec in PRESETS.items()
                   if _same_file(spec, path)), None)
    def limits(a: Any) -> list[float | None]:  # JSON has no infinity: none is null
        return [float(x) if math.isfinite(x) else None for x in a]

    return wire.Info(robot=robot or model.name, joint_names=model.joint_names,
                     lower=limits(model.lower), upper=limits(model.upper),
                     effort=limits(model.effort_limit), urdf=text,
                     urdf_sha256=wire.sha256_hex(text), preset=preset,
                     ee_frame=model.ee_frame, locked_joints=tuple(locked_joints))


def _same_file(spec, path: Path) -> bool:
    try:
        return spec.urdf_path().resolve() == path.resolve()
    except ModelError:  # pybullet_data missing
        return False


def description_path(info: wire.Info | dict[str, Any], cache_dir: Path | None = None) -> Path:
    """A local URDF file for `info` (the message, or its JSON object): the receiver's own
    preset file when `info` names a preset whose text has the same SHA-256, else `info.urdf`
    written to `<cache_dir>/<sha256>.urdf` (once). WireError for a malformed `info`."""
    if not isinstance(info, wire.Info):
        info = wire.convert(info, wire.Info)
    if info.preset in PRESETS:
        try:
            own = PRESETS[info.preset].urdf_path()
            if wire.sha256_hex(own.read_text(encoding="utf-8")) == info.urdf_sha256:
                return own
        except (OSError, ModelError):
            pass
    folder = cache_dir or CACHE_DIR
    path = folder / f"{info.urdf_sha256}.urdf"
    if not path.is_file():
        folder.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(info.urdf, encoding="utf-8")
        tmp.replace(path)  # atomic: readers never see half a file
    return path


class Resolved(NamedTuple):
    model: RobotModel
    source: str  # "info" or "preset" (wire.DetectorInfo.source)
    locked_joints: tuple[str, ...]  # joints a sample may carry that the model ignores
    warning: str | None = None  # what the detector's log should say of this choice


def model_of_info(info: wire.Info) -> RobotModel:
    """The model an `info` describes (its URDF by content, frame and locked joints, under
    its robot's name); ModelError if the description does not load."""
    model = RobotModel.from_urdf(description_path(info), info.ee_frame, info.locked_joints)
    model.name = info.robot
    return model


def given_model(robot: str, ee_frame: str | None = None,
                locked_joints: tuple[str, ...] = ()) -> Resolved:
    """The model of the `--robot` setting (a preset, or a URDF with its end-effector frame);
    ModelError if it names no preset, or its URDF does not load."""
    spec = robot_spec(robot, ee_frame, locked_joints)
    model = RobotModel.from_urdf(spec.urdf_path(), spec.ee_frame, spec.locked_joints)
    model.name = spec.name
    return Resolved(model, "preset", spec.locked_joints)


def resolve_model(names: tuple[str, ...], info: wire.Info | None = None,
                  why_no_info: str = "no reply", robot: str | None = None,
                  ee_frame: str | None = None, locked_joints: tuple[str, ...] = (),
                  rejected: bool = False) -> Resolved:
    """The model for a robot whose first sample names the joints `names`; `info` is its
    info reply (None: `why_no_info`; `rejected`: it replied with an info that is not valid),
    `robot` / `ee_frame` / `locked_joints` the detector's settings. ModelError when nothing
    fits, saying what was tried. A robot whose info was rejected gets no model at all: it
    describes itself, wrongly, and a preset that has its joint names, or --robot, may be
    another arm's dynamics."""
    errors = []
    if info is not None:
        try:
            return Resolved(model_of_info(info), "info", tuple(info.locked_joints))
        except ModelError as exc:
            errors.append(f"info's URDF: {exc}")
        if info.robot in PRESETS:
            return Resolved(RobotModel.preset(info.robot), "preset",
                            PRESETS[info.robot].locked_joints,
                            f"{errors[-1]}; the preset {info.robot!r} that its info names is "
                            "used instead")
    elif rejected:
        raise ModelError(f"its info was rejected ({why_no_info}): the robot describes itself "
                         "wrongly, and no model is guessed for it (fix what it publishes on "
                         "info)")
    else:
        errors.append(f"info: {why_no_info}")
    if robot:
        return given_model(robot, ee_frame, locked_joints)
    for name, spec in PRESETS.items():  # a preset whose joints are exactly the sample's
        model = RobotModel.preset(name)
        if set(model.joint_names) == set(names) - set(spec.locked_joints):
            return Resolved(model, "preset", spec.locked_joints)
    raise ModelError("; ".join(errors) + "; no --robot given and no preset has joints "
                     f"{list(names)}")
