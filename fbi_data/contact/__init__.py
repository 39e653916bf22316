"""Dense contact ground truth: IPC-style barrier contact at every hand keypoint (Warp, CPU and CUDA).

Entry point: :func:`compute` with :class:`ContactConfig` and :class:`ContactMeshes`; the model is
documented in ``docs/contact-model.md``. The configs import lightly; the rest (Warp) on first use.
"""

from fbi_data.contact.config import ContactConfig, LinkContactConfig
from fbi_data.contact.sensor_model import SensorModelConfig
from fbi_data.lazy import lazy_exports

__getattr__, __dir__ = lazy_exports(__name__, {
    "ContactEngine": "fbi_data.contact.engine",
    "ContactResult": "fbi_data.contact.engine",
    "compute": "fbi_data.contact.engine",
    "ContactMeshes": "fbi_data.contact.meshes",
    "box_mesh": "fbi_data.contact.meshes",
    "SensorReadings": "fbi_data.contact.sensor_model",
    "apply_sensor_model": "fbi_data.contact.sensor_model",
    "calibrate_link_forces": "fbi_data.contact.calibration",
    "mujoco_link_forces": "fbi_data.contact.calibration",
})

__all__ = [
    "ContactConfig",
    "ContactEngine",
    "ContactMeshes",
    "ContactResult",
    "LinkContactConfig",
    "SensorModelConfig",
    "SensorReadings",
    "apply_sensor_model",
    "box_mesh",
    "calibrate_link_forces",
    "compute",
    "mujoco_link_forces",
]
