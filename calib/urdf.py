"""The one place URDF text becomes a pinocchio model.

pinocchio's URDF parser (urdfdom, C++) prints its own complaint to the process's stderr before it
raises, which would put a second, unreadable error line on the operator's screen. Text that is not
XML, or whose root is not ``<robot>``, is therefore refused here first with a one-line reason.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET

import pinocchio as pin

from calib.errors import ModelError


def build_model(urdf_text: str) -> pin.Model:
    """pinocchio model (fixed base) from URDF text. Raises ModelError with the reason: not XML
    (with the line), a root other than <robot>, or pinocchio's own message."""
    try:
        root = ET.fromstring(urdf_text)
    except ET.ParseError as e:
        raise ModelError(f"not a URDF: not XML ({e})") from e
    if root.tag != "robot":
        raise ModelError(f"not a URDF: the root element is <{root.tag}>, not <robot>")
    try:
        return pin.buildModelFromXML(urdf_text)
    except Exception as e:  # pinocchio raises plain RuntimeError/ValueError
        raise ModelError(str(e)) from e


__all__ = ["build_model"]
