"""The one description of the arm: the Franka Panda of example-robot-data with the suction tool of
`assets/suction_tool.urdf` at its flange instead of the hand. Pinocchio and pybullet both load the
URDF text composed here, so kinematics and simulation cannot drift apart.
"""
from __future__ import annotations

import hashlib
import importlib.metadata
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

from scenes.files import write_text_atomic

PANDA_DISTRIBUTION = "example-robot-data"
PANDA_SHARE = "cmeel.prefix/share/example-robot-data"  # inside the distribution's files
PANDA_URDF = "robots/panda_description/urdf/panda.urdf"  # inside PANDA_SHARE
PACKAGE_PREFIX = "package://example-robot-data/"
TOOL_URDF = Path(__file__).parent / "assets" / "suction_tool.urdf"

# The hand and its fingers give way to the suction tool.
_HAND_LINKS = {"panda_hand", "panda_leftfinger", "panda_rightfinger", "panda_hand_tcp"}

ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FLANGE_LINK = "panda_link8"
TIP_LINK = "suction_tip"  # on the cup's axis at its face; z is the approach direction
CUP_LINK = "suction_cup"
TUBE_LINK = "suction_tube"


def example_robot_data_share() -> Path:
    """The share folder of the installed example-robot-data package (holds robots/...)."""
    try:
        dist = importlib.metadata.distribution(PANDA_DISTRIBUTION)
    except importlib.metadata.PackageNotFoundError as err:
        raise RuntimeError(f"the package {PANDA_DISTRIBUTION!r} is not installed") from err
    share = Path(dist.locate_file(PANDA_SHARE))
    if not (share / PANDA_URDF).is_file():
        raise RuntimeError(f"{PANDA_DISTRIBUTION} is installed but has no {PANDA_URDF} "
                           f"under {share}")
    return share


def compose_urdf() -> str:
    """URDF text of the Panda with the suction tool, mesh paths made absolute."""
    share = example_robot_data_share()
    robot = ET.parse(share / PANDA_URDF).getroot()
    for element in list(robot):
        if element.tag == "link" and element.get("name") in _HAND_LINKS:
            robot.remove(element)
        elif element.tag == "joint" and element.find("child").get("link") in _HAND_LINKS:
            robot.remove(element)
    tool = ET.parse(TOOL_URDF).getroot()
    for element in tool:
        if element.tag in ("link", "joint"):
            robot.append(element)
    robot.set("name", "panda_suction")
    for mesh in robot.iter("mesh"):
        name = mesh.get("filename", "")
        if name.startswith(PACKAGE_PREFIX):
            mesh.set("filename", str(share / name[len(PACKAGE_PREFIX):]))
    return ET.tostring(robot, encoding="unicode")


def urdf_file(text: str | None = None) -> Path:
    """A file holding the composed URDF (pybullet loads from files). Its name carries a hash of the
    content, and it is written atomically, so concurrent processes share it safely."""
    text = compose_urdf() if text is None else text
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    folder = Path(tempfile.gettempdir()) / "occlusion_picking_motion"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"panda_suction_{digest}.urdf"
    if not path.is_file():
        write_text_atomic(path, text)
    return path
