"""A KITTI-like pinhole camera rendered by ray casting into the same scene the LiDAR sees: one ray per 2 x 2
pixels by default (bilinearly upsampled; render_stride=1 casts one per pixel).

Colour = the hit object's colour (windows darker and bluish) lit by sky light and the sun, with cast shadows
(one occlusion ray per lit pixel), distance haze, a sky gradient where nothing is hit, and a little sensor noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache

import numpy as np

from lpr_core.scan import CameraFrame
from lpr_core.sim.materials import Material
from lpr_core.sim.world import Overlay, World

# KITTI's Tr_velo_to_cam, rounded: the camera sits 0.27 m ahead of and 0.08 m below the LiDAR, looking along LiDAR +x.
_R_CAM_LIDAR = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # optical frame: z forward, x right, y down
_T_CAM_LIDAR = np.eye(4)
_T_CAM_LIDAR[:3, :3] = _R_CAM_LIDAR
_T_CAM_LIDAR[:3, 3] = [-0.004, -0.076, -0.272]

SKY_HORIZON = np.array([205.0, 215.0, 228.0])
SKY_ZENITH = np.array([95.0, 140.0, 205.0])
WINDOW_COLOR = np.array([60.0, 80.0, 100.0])


@dataclass(frozen=True)
class CameraModel:
    """Image size, intrinsics (no distortion) and the fixed LiDAR-to-camera extrinsic."""

    width: int = 1242
    height: int = 375
    fx: float = 718.856
    fy: float = 718.856
    cx: float = 607.193
    cy: float = 185.216
    T_cam_lidar: np.ndarray = field(default_factory=lambda: _T_CAM_LIDAR.copy())
    frame_id: str = "camera"
    render_stride: int = 2  # cast one ray per stride x stride pixels and upsample (2: a quarter of the rays)

    def extrinsic_xyzrpy(self) -> list[float]:
        """The camera (optical frame) pose in the LiDAR frame as the 6 numbers of the `camera_extrinsic` parameter:
        x y z (m) roll pitch yaw (rad), R = Rz(yaw) Ry(pitch) Rx(roll), as static_transform_publisher names them."""
        from scipy.spatial.transform import Rotation

        T = np.linalg.inv(self.T_cam_lidar)
        roll, pitch, yaw = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")
        return [float(v) for v in (*T[:3, 3], roll, pitch, yaw)]

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def pixel_rays(self) -> np.ndarray:
        """Unit ray directions in the optical frame, row-major over the render grid (every render_stride-th pixel)."""
        return _pixel_rays(self.width, self.height, self.fx, self.fy, self.cx, self.cy, self.render_stride)

    @property
    def render_shape(self) -> tuple[int, int]:
        return -(-self.height // self.render_stride), -(-self.width // self.render_stride)


@cache
def _pixel_rays(width: int, height: int, fx: float, fy: float, cx: float, cy: float, stride: int) -> np.ndarray:
    # Ray through the centre of each stride x stride block of pixels.
    u, v = np.meshgrid(np.arange(0, width, stride) + 0.5 * stride, np.arange(0, height, stride) + 0.5 * stride)
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    d.flags.writeable = False
    return d


def render(world: World, camera: CameraModel, T_world_lidar: np.ndarray, stamp_ns: int, rng: np.random.Generator,
           overlay: Overlay | None = None) -> CameraFrame:
    """Render the RGB image the camera sees with the LiDAR at T_world_lidar (and the moving objects of `overlay`)."""
    T_world_cam = T_world_lidar @ np.linalg.inv(camera.T_cam_lidar)
    rays = camera.pixel_rays() @ T_world_cam[:3, :3].T
    image = shade_rays(world, T_world_cam[:3, 3], rays, overlay).reshape(*camera.render_shape, 3)
    if camera.render_stride > 1:
        image = upsample(image, camera.render_stride, camera.height, camera.width)
    image += rng.standard_normal(image.shape, dtype=np.float32) * 2.0  # sensor noise
    rgb = np.clip(image, 0, 255).astype(np.uint8)
    return CameraFrame(image=rgb, K=camera.K, D=np.zeros(5), T_cam_lidar=camera.T_cam_lidar.copy(), stamp_ns=int(stamp_ns))


def shade_rays(world: World, origin: np.ndarray, rays: np.ndarray, overlay: Overlay | None = None) -> np.ndarray:
    """Colour (N x 3 float32, 0..255) seen along each unit ray from origin."""
    hits = world.cast(np.broadcast_to(origin, rays.shape), rays, overlay)
    image = np.empty((len(rays), 3), dtype=np.float32)
    sky = ~hits.hit
    up = np.clip(rays[sky, 2], 0.0, 1.0)[:, None] ** 0.6
    image[sky] = SKY_HORIZON * (1 - up) + SKY_ZENITH * up

    h = np.flatnonzero(hits.hit)
    dist, material = hits.distance[h], hits.material[h]
    normal = hits.normal[h] * -np.sign(np.einsum("ij,ij->i", hits.normal[h], rays[h]))[:, None]  # face the camera
    point = origin + dist[:, None] * rays[h]
    base = hits.color[h].astype(np.float32)
    window = world.in_window(point, normal, material, hits.object_id[h])
    base[window] = WINDOW_COLOR + 0.25 * SKY_HORIZON * max(0.0, 1.0 - abs(world.sun[2]))
    sun_dot = np.clip(normal @ world.sun, 0.0, 1.0)
    lit = np.flatnonzero(sun_dot > 0)
    shadow = np.zeros(len(h), dtype=bool)
    shadow[lit] = world.occluded(point[lit] + 0.02 * normal[lit], np.broadcast_to(world.sun, (len(lit), 3)), overlay)
    shade = 0.45 + 0.15 * normal[:, 2] + 0.75 * sun_dot * ~shadow  # sky light + sun
    paint = material == Material.LANE_PAINT
    shade[paint] = np.maximum(shade[paint], 0.6)
    haze = (1.0 - np.exp(-dist / 350.0))[:, None]
    image[h] = base * shade[:, None] * (1 - haze) + SKY_HORIZON * haze
    return image


def upsample(image: np.ndarray, stride: int, height: int, width: int) -> np.ndarray:
    """Bilinear upsampling of an image rendered at block centres back to height x width pixels."""
    for axis, size in ((0, height), (1, width)):
        c = np.clip((np.arange(size) + 0.5) / stride - 0.5, 0, image.shape[axis] - 1)
        i0 = np.minimum(np.floor(c).astype(int), image.shape[axis] - 2)
        w = (c - i0).astype(np.float32)
        w = w[:, None, None] if axis == 0 else w[None, :, None]
        image = np.take(image, i0, axis=axis) * (1 - w) + np.take(image, i0 + 1, axis=axis) * w
    return image
