"""Dense contact ground truth: IPC-style barrier contact at every hand keypoint (Warp, CPU and CUDA).

Entry point: :func:`compute` with :class:`ContactConfig` and :class:`ContactMeshes`; the model is
documented in ``docs/contact-model.md``.
"""

from fbi_data.contact.calibration import calibrate_link_forces, mujoco_link_forces
from fbi_data.contact.config import ContactConfig
from fbi_data.contact.engine import ContactEngine, ContactResult, compute
from fbi_data.contact.meshes import ContactMeshes, box_mesh
from fbi_data.contact.sensor_model import (
    SensorModelConfig,
    SensorReadings,
    apply_sensor_model,
)

__all__ = [
    "ContactConfig",
    "ContactEngine",
    "ContactMeshes",
    "ContactResult",
    "SensorModelConfig",
    "SensorReadings",
    "apply_sensor_model",
    "box_mesh",
    "calibrate_link_forces",
    "compute",
    "mujoco_link_forces",
]
