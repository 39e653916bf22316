"""Typed configs of the virtual depth camera(s) and of the point-cloud stage.

Camera axes follow OpenCV: x right, y down, z forward (the viewing direction).
A camera pose is the camera frame expressed in the world frame (camera-to-world),
in the toolkit's pose convention ``[x, y, z, qw, qx, qy, qz]``.

Default intrinsics model an Azure Kinect depth camera. In NFOV unbinned mode it
streams 640 x 576 px; per-unit factory calibrations report fx ~= fy ~= 504 px with
the principal point near the image centre (320, 288). The real lens has strong
radial distortion (that is how its datasheet reaches 75 x 65 deg); we model an
ideal pinhole with these intrinsics, so the simulated field of view is
2 atan(320 / 504) = 64.8 deg by 2 atan(288 / 504) = 59.5 deg. The default
``CameraConfig()`` is the 2 x 2 binned NFOV mode (320 x 288 px, fx = fy = 252,
cx = 160, cy = 144, range 0.5 to 5.46 m), a real Kinect mode and 4x fewer rays;
``CameraConfig.azure_kinect_nfov_unbinned()`` gives the full 640 x 576 mode
(range 0.5 to 3.86 m).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from fbi_data.transforms import matrix_to_pose, quat_normalize

#: The Shadow scene's view: about 0.7 m from a point just above the Shadow palm in the
#: gymnasium-robotics ``HandManipulate*`` world (hand mount at (1, 1.25, 0.15),
#: palm facing +z), looking down from the fingertip side. The Shadow hand declares it as its own
#: view (``MjcfHand.camera_view``); replay aims a camera given without a pose at any other hand.
DEFAULT_CAMERA_POSITION = (1.0, 0.55, 0.8)
DEFAULT_CAMERA_TARGET = (1.0, 0.9, 0.2)
#: methods of ``fbi_data.vision.fps.farthest_point_sample`` (all pick the same points)
FPS_METHODS = ("auto", "warp", "block", "torch")


def _vec3(value, name: str) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"CameraConfig.{name}: expected 3 finite numbers, got {value!r}")
    return tuple(float(x) for x in arr)


#: the widest / tallest camera image (px) replay ray-casts (depth sensors give about 1024 x 1024 at most):
#: a batch of frames of a larger one would not fit in memory
MAX_IMAGE_SIDE = 4096
#: the most points per frame a store holds (the paper uses 1024): farthest-point sampling costs candidates x
#: points, and a frame of 65,536 points is 768 kB
MAX_POINTS = 65_536


@dataclass
class CameraConfig:
    """One pinhole depth camera (OpenCV axes: x right, y down, z forward)."""

    width: int = 320
    """Image width (px)."""
    height: int = 288
    """Image height (px)."""
    fx: float = 252.0
    """Focal length along x (px); the ray of pixel (u, v) is ((u - cx) / fx, (v - cy) / fy, 1), pixel centres
    at integer coordinates (OpenCV)."""
    fy: float = 252.0
    """Focal length along y (px)."""
    cx: float = 160.0
    """Principal point, x (px)."""
    cy: float = 144.0
    """Principal point, y (px)."""
    position: tuple[float, float, float] | None = None
    """Camera centre in the world (m), when ``pose`` is None. None (with ``look_at`` None): replay aims the
    camera at the hand and the object (``aimed_at``) and stores where; used unaimed, the Shadow scene's
    view ``DEFAULT_CAMERA_POSITION``."""
    look_at: tuple[float, float, float] | None = None
    """World point (m) the camera looks at, when ``pose`` is None (None: see ``position``)."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """World direction that appears up in the image (minus the image's y axis), when ``pose`` is None."""
    pose: tuple[float, ...] | None = None
    """Camera-to-world pose (7,) ``[x, y, z, qw, qx, qy, qz]`` (m), OpenCV axes; overrides position, look_at and up."""
    near: float = 0.5
    """Nearest valid z-depth (m): a surface nearer gives no point (as a ToF camera reports an invalid pixel);
    the camera does not see through it."""
    far: float = 5.46
    """Farthest valid z-depth (m)."""
    depth_noise_std: float = 0.0
    """Standard deviation (m) of Gaussian noise added to each z-depth; 0: exact."""
    name: str = "kinect_nfov_binned"
    """Label stored with the camera."""

    def __post_init__(self):
        for key in ("width", "height"):
            if not 0 < int(getattr(self, key)) <= MAX_IMAGE_SIDE:
                raise ValueError(f"CameraConfig.{key}: must be a pixel count in 1..{MAX_IMAGE_SIDE}, got "
                                 f"{getattr(self, key)}")
            setattr(self, key, int(getattr(self, key)))
        for key in ("fx", "fy"):
            if not float(getattr(self, key)) > 0:
                raise ValueError(f"CameraConfig.{key}: focal length must be > 0 px, got {getattr(self, key)}")
        if not 0 <= self.near < self.far:
            raise ValueError(f"CameraConfig.near/far: need 0 <= near < far, got near={self.near}, far={self.far}")
        if self.depth_noise_std < 0:
            raise ValueError(f"CameraConfig.depth_noise_std: must be >= 0 m, got {self.depth_noise_std}")
        if (self.position is None) != (self.look_at is None):
            raise ValueError("CameraConfig.position/look_at: give both or neither (neither: aimed by replay)")
        if self.position is not None:
            self.position = _vec3(self.position, "position")
            self.look_at = _vec3(self.look_at, "look_at")
        self.up = _vec3(self.up, "up")
        if self.pose is not None:
            pose = np.asarray(self.pose, dtype=np.float64)
            if pose.shape != (7,) or not np.all(np.isfinite(pose)) or np.linalg.norm(pose[3:]) == 0:
                raise ValueError(f"CameraConfig.pose: expected (7,) [x,y,z,qw,qx,qy,qz], got {self.pose!r}")
            pose[3:] = quat_normalize(pose[3:])
            self.pose = tuple(float(x) for x in pose)
        else:
            forward = np.subtract(self.target, self.centre)
            if np.linalg.norm(forward) == 0:
                raise ValueError("CameraConfig.look_at: must differ from position")
            if np.linalg.norm(np.cross(forward, self.up)) < 1e-9 * np.linalg.norm(forward):
                raise ValueError("CameraConfig.up: must not be parallel to the viewing direction")

    @classmethod
    def azure_kinect_nfov_unbinned(cls, **overrides) -> CameraConfig:
        """The full-resolution Azure Kinect NFOV mode (640 x 576 px)."""
        params = dict(width=640, height=576, fx=504.0, fy=504.0, cx=320.0, cy=288.0, far=3.86,
                      name="kinect_nfov_unbinned")
        params.update(overrides)
        return cls(**params)

    @property
    def aimed(self) -> bool:
        """Whether the pose is given (``pose``, or ``position`` and ``look_at``); else replay aims it."""
        return self.pose is not None or self.position is not None

    @property
    def centre(self) -> tuple[float, float, float]:
        """Camera centre (m, world) when ``pose`` is None: ``position``, or the Shadow scene's default."""
        return self.position if self.position is not None else DEFAULT_CAMERA_POSITION

    @property
    def target(self) -> tuple[float, float, float]:
        """``look_at``, or the Shadow scene's default target."""
        return self.look_at if self.look_at is not None else DEFAULT_CAMERA_TARGET

    def aimed_at(self, points: np.ndarray, toward: np.ndarray, margin: float = 1.15) -> CameraConfig:
        """This camera looking at the middle of ``points (N, 3) m`` (world) from direction ``toward``
        (world, from the points to the camera), as close as the near plane allows and far enough that the
        points' bounding sphere, times ``margin``, fills no more than the narrower field of view."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        toward = np.asarray(toward, dtype=np.float64) / np.linalg.norm(toward)
        lo, hi = points.min(axis=0), points.max(axis=0)
        centre, radius = (lo + hi) / 2, max(float(np.linalg.norm(hi - lo)) / 2, 1e-3) * margin
        half_fov = min(np.arctan2(self.width / 2, self.fx), np.arctan2(self.height / 2, self.fy))
        distance = max(radius / np.sin(half_fov), self.near + radius)
        up = np.asarray(self.up, dtype=np.float64)
        if np.linalg.norm(np.cross(toward, up / np.linalg.norm(up))) < 0.1:  # looking along up: another axis
            up = np.eye(3)[int(np.argmin(np.abs(toward)))]
        return replace(self, position=tuple(float(x) for x in centre + distance * toward),
                       look_at=tuple(float(x) for x in centre), up=tuple(float(x) for x in up), pose=None)

    def cam_to_world(self) -> np.ndarray:
        """Camera-to-world pose (7,) with OpenCV axes (z = viewing direction)."""
        if self.pose is not None:
            return np.asarray(self.pose, dtype=np.float64)
        z = np.subtract(self.target, self.centre)
        z /= np.linalg.norm(z)
        x = np.cross(z, self.up)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        m = np.eye(4)
        m[:3, :3] = np.stack([x, y, z], axis=1)
        m[:3, 3] = self.centre
        return matrix_to_pose(m)

    def to_dict(self) -> dict:
        """JSON-ready description (stored in the dataset's ``cameras`` attribute): the fields, plus the
        derived ``cam_to_world`` pose for readers that do not compute it."""
        out = asdict(self)
        out["cam_to_world"] = [float(v) for v in self.cam_to_world()]
        return out

    @classmethod
    def from_dict(cls, doc: dict, source: str = "") -> CameraConfig:
        """The camera :meth:`to_dict` wrote (its derived ``cam_to_world`` is recomputed, not read)."""
        from fbi_data.config import load_config

        return load_config(cls, {k: v for k, v in doc.items() if k != "cam_to_world"}, source)


@dataclass
class VisionConfig:
    """The point-cloud stage."""

    num_points: int = 1024
    """Points per frame (N_p) after farthest-point sampling (the paper's 1024; 512 allowed)."""
    goal_points: int = 256
    """Surface points (N_g) of the goal cloud."""
    crop_box_center: tuple[float, float, float] | None = None
    """Centre (m) of a fixed world axis-aligned crop box, used when no hand points are given to
    ``render_point_clouds``; with ``crop_box_size``."""
    crop_box_size: tuple[float, float, float] | None = None
    """Edge lengths (m) of that fixed crop box."""
    crop_margin: float = 0.05
    """Margin (m) added on every side of the box around the given hand points (``crop_points``) when cropping
    around the hand."""
    max_candidates: int | None = None
    """Cap on the visible points entering FPS; above it a seeded random subset is taken first (FPS costs
    about candidates x num_points). None: exact FPS over every visible point."""
    frames_per_batch: int | None = None
    """Frames ray-cast per kernel launch (bounds memory). None: 32 on the CPU, 256 on CUDA, where one FPS pass
    serves the whole batch and launches are the cost."""
    fps_method: str = "auto"
    """``farthest_point_sample``'s method (``auto``, ``warp``, ``block``, ``torch``); all pick the same points,
    so it changes speed only."""
    seed: int = 0
    """Makes the FPS start points, depth noise and goal samples reproducible."""

    def __post_init__(self):
        if not 0 < self.num_points <= MAX_POINTS:
            raise ValueError(f"VisionConfig.num_points: must be in 1..{MAX_POINTS}, got {self.num_points}")
        if self.goal_points < 0:
            raise ValueError(f"VisionConfig.goal_points: must be >= 0, got {self.goal_points}")
        if (self.crop_box_center is None) != (self.crop_box_size is None):
            raise ValueError("VisionConfig.crop_box_center/crop_box_size: give both or neither")
        if self.crop_box_size is not None:
            size = np.asarray(self.crop_box_size, dtype=np.float64)
            if size.shape != (3,) or np.any(size <= 0):
                raise ValueError(
                    f"VisionConfig.crop_box_size: expected 3 positive lengths (m), got {self.crop_box_size}"
                )
            if np.asarray(self.crop_box_center).shape != (3,):
                raise ValueError(f"VisionConfig.crop_box_center: expected 3 numbers (m), got {self.crop_box_center}")
        if self.crop_margin < 0:
            raise ValueError(f"VisionConfig.crop_margin: must be >= 0 m, got {self.crop_margin}")
        if self.max_candidates is not None and self.max_candidates < self.num_points:
            raise ValueError(
                f"VisionConfig.max_candidates: must be >= num_points ({self.num_points}) or None, "
                f"got {self.max_candidates}"
            )
        if self.frames_per_batch is not None and self.frames_per_batch <= 0:
            raise ValueError(f"VisionConfig.frames_per_batch: must be > 0, got {self.frames_per_batch}")
        if self.fps_method not in FPS_METHODS:
            raise ValueError(f"VisionConfig.fps_method: must be one of {FPS_METHODS}, got {self.fps_method!r}")
