"""Coordinate frames: the one module that owns every axis flip in polysense.

World frame
    Right-handed, **Z up** (Blender's world). Objects are normalized so the largest side of their
    axis-aligned bounding box is 1 and the box is centred at the origin.

Camera frames (4x4 ``world_from_cam`` maps camera coordinates to world coordinates)
    * OpenCV (what polysense writes to disk): +X right, +Y down, +Z forward (optical axis).
    * OpenGL / Blender camera / nerfstudio: +X right, +Y up, looking down -Z.
    * Mitsuba sensor: +X left, +Y up, +Z forward.

Intrinsics ``K_px`` (3x3, pixels)
    ``[u, v, 1]^T ~ K @ x_cam_cv``; pixel ``(i, j)`` (column i, row j) covers ``[i, i+1) x [j, j+1)``
    so its centre is at ``(i + 0.5, j + 0.5)``; the image origin is the top-left corner. A centred
    principal point is ``cx = W / 2, cy = H / 2``.

Depth
    ``depth_z``: distance along the optical axis (the camera-space Z of the hit point), not ray length.

File-format frames
    glTF (and, by convention, OBJ) are **Y up**: ``world_from_gltf`` rotates them into our Z-up world.

Quaternions are ``(w, x, y, z)``, real part first, as in the 3DGS PLY layout.
"""

from __future__ import annotations

import numpy as np

# --- camera axis flips ------------------------------------------------------------------------

#: cam_cv <- cam_gl (and its inverse: the flip is an involution). Right-multiply a world_from_cam.
CV_FROM_GL = np.diag([1.0, -1.0, -1.0, 1.0])
GL_FROM_CV = CV_FROM_GL
#: cam_cv <- cam_mitsuba.
CV_FROM_MITSUBA = np.diag([-1.0, -1.0, 1.0, 1.0])
MITSUBA_FROM_CV = CV_FROM_MITSUBA

# --- file-format world frames -----------------------------------------------------------------

#: world (Z up) <- glTF (Y up): (x, y, z)_gltf -> (x, -z, y)_world, as Blender's glTF importer does.
WORLD_FROM_GLTF = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])
GLTF_FROM_WORLD = WORLD_FROM_GLTF.T.copy()

#: Up axis assumed for each file extension (glTF and OBJ are Y up, the others Z up).
SOURCE_UP_AXIS = {".glb": "Y", ".gltf": "Y", ".obj": "Y", ".ply": "Z", ".stl": "Z", ".fbx": "Z"}


def world_from_source_axes(up_axis: str) -> np.ndarray:
    """4x4 rotation taking a file's native axes into the Z-up world frame."""
    if up_axis == "Y":
        return WORLD_FROM_GLTF.copy()
    if up_axis == "Z":
        return np.eye(4)
    raise ValueError(f"unknown up axis {up_axis!r}; expected 'Y' or 'Z'")


def world_from_cam_gl_to_cv(world_from_cam_gl: np.ndarray) -> np.ndarray:
    """OpenGL/Blender/nerfstudio camera-to-world [...,4,4] -> OpenCV camera-to-world [...,4,4]."""
    return np.asarray(world_from_cam_gl, dtype=np.float64) @ CV_FROM_GL


def world_from_cam_cv_to_gl(world_from_cam_cv: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world [...,4,4] -> OpenGL/Blender/nerfstudio camera-to-world [...,4,4]."""
    return np.asarray(world_from_cam_cv, dtype=np.float64) @ GL_FROM_CV


def world_from_cam_cv_to_mitsuba(world_from_cam_cv: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world [...,4,4] -> Mitsuba sensor ``to_world`` [...,4,4]."""
    return np.asarray(world_from_cam_cv, dtype=np.float64) @ CV_FROM_MITSUBA


def world_from_cam_mitsuba_to_cv(world_from_cam_mitsuba: np.ndarray) -> np.ndarray:
    """Mitsuba sensor ``to_world`` [...,4,4] -> OpenCV camera-to-world [...,4,4]."""
    return np.asarray(world_from_cam_mitsuba, dtype=np.float64) @ MITSUBA_FROM_CV


# --- rigid transforms -------------------------------------------------------------------------


def invert_rigid(a_from_b: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (rotation + translation) 4x4 transform [...,4,4]. A torch tensor stays a tensor (same
    dtype and device, differentiable); anything else becomes float64 numpy. (This module imports no torch.)"""
    if hasattr(a_from_b, "detach"):  # torch.Tensor
        rot_t = a_from_b[..., :3, :3].transpose(-1, -2)
        out = a_from_b.new_zeros(a_from_b.shape)
        out[..., :3, :3] = rot_t
        out[..., :3, 3] = -(rot_t @ a_from_b[..., :3, 3:4])[..., 0]
        out[..., 3, 3] = 1.0
        return out
    a_from_b = np.asarray(a_from_b, dtype=np.float64)
    rot = a_from_b[..., :3, :3]
    t = a_from_b[..., :3, 3]
    out = np.zeros_like(a_from_b)
    rot_t = np.swapaxes(rot, -1, -2)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, t)
    out[..., 3, 3] = 1.0
    return out


def ref_from_cam(world_from_ref: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """Cameras in a reference camera's frame: ``ref_from_cam = inv(world_from_ref) @ world_from_cam``.

    world_from_ref: [4,4] the reference view's pose; world_from_cam: [4,4] or [V,4,4] (all rigid, OpenCV
    camera axes, the same world). Returns [...,4,4] float64; the reference itself maps to the identity. This is
    the relative pose every part uses (``cam0_from_cam`` with view 0 as the reference)."""
    if not hasattr(world_from_cam, "detach"):
        world_from_cam = np.asarray(world_from_cam, dtype=np.float64)
    return invert_rigid(world_from_ref) @ world_from_cam


def transform_points(a_from_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points [N,3] -> [N,3]."""
    points_b = np.asarray(points_b, dtype=np.float64)
    return points_b @ a_from_b[:3, :3].T + a_from_b[:3, 3]


def transform_directions(a_from_b: np.ndarray, dirs_b: np.ndarray) -> np.ndarray:
    """Apply the rotation part of a 4x4 transform to directions [N,3] -> [N,3]."""
    return np.asarray(dirs_b, dtype=np.float64) @ a_from_b[:3, :3].T


IMAGE_UP_CAM_CV = np.array([0.0, -1.0, 0.0])
"""The image's up direction in OpenCV camera axes (+Y points down the image); read-only."""
IMAGE_UP_CAM_CV.setflags(write=False)


def look_at_world_from_cam_cv(
    eye_world: np.ndarray, target_world: np.ndarray, up_world: np.ndarray = (0.0, 0.0, 1.0)
) -> np.ndarray:
    """OpenCV ``world_from_cam`` [4,4] of a camera at ``eye`` looking at ``target``.

    Image "up" (-Y_cv) is the projection of ``up_world``; when looking straight along it, world +Y is used.
    """
    eye = np.asarray(eye_world, dtype=np.float64)
    forward = np.asarray(target_world, dtype=np.float64) - eye
    norm = np.linalg.norm(forward)
    if norm < 1e-12:
        raise ValueError("look_at: eye and target coincide")
    z_axis = forward / norm
    up = np.asarray(up_world, dtype=np.float64)
    if abs(np.dot(up / np.linalg.norm(up), z_axis)) > 0.999:
        up = np.array([0.0, 1.0, 0.0])
    x_axis = np.cross(z_axis, up)  # right = forward x up  (with y pointing down)
    x_axis /= np.linalg.norm(x_axis)
    y_axis = np.cross(z_axis, x_axis)  # down
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2], out[:3, 3] = x_axis, y_axis, z_axis, eye
    return out


def orbit_eye_world(radius: float, elevation_rad: float, azimuth_rad: float) -> np.ndarray:
    """Camera centre [3] of an orbit view of an object at the origin: world +Z up, azimuth from +X towards +Y,
    elevation above the XY plane (the generator's camera samplers)."""
    ce = np.cos(elevation_rad)
    return radius * np.array([ce * np.cos(azimuth_rad), ce * np.sin(azimuth_rad), np.sin(elevation_rad)])


def orbit_angles_from_eye_world(eye_world: np.ndarray) -> tuple[float, float, float]:
    """(azimuth_rad, elevation_rad, radius) of a camera centre, the inverse of :func:`orbit_eye_world`."""
    x, y, z = np.asarray(eye_world, np.float64)
    r = float(np.sqrt(x * x + y * y + z * z))
    return float(np.arctan2(y, x)), float(np.arcsin(np.clip(z / max(r, 1e-12), -1.0, 1.0))), r


def upright_from_cam_cv(elevation_rad: float) -> np.ndarray:
    """Rotation [3,3] from the OpenCV axes of an orbit camera (zero roll, looking at the object centre from
    ``elevation_rad`` above its horizontal plane) to an upright object frame: +Z world up, +X the camera's
    right, the camera in the XZ half-plane x > 0 (the world frame of that view seen at azimuth 0)."""
    return look_at_world_from_cam_cv(orbit_eye_world(1.0, elevation_rad, 0.0), np.zeros(3))[:3, :3]


def mirror_left_right_cam_cv(points_cam_cv: np.ndarray) -> np.ndarray:
    """Points [..., 3] of a camera (OpenCV axes, centred principal point) as seen in its image mirrored
    left-right: x -> -x (the mirror is a reflection, not a rotation)."""
    return np.asarray(points_cam_cv, np.float64) * np.array([-1.0, 1.0, 1.0])


# --- intrinsics -------------------------------------------------------------------------------


def K_from_fov(fov_x_rad: float, width_px: int, height_px: int) -> np.ndarray:
    """Pinhole K [3,3] (pixels) with square pixels and a centred principal point."""
    if not 0.0 < fov_x_rad < np.pi:
        raise ValueError(f"fov_x_rad must lie in (0, pi), got {fov_x_rad}")
    fx = 0.5 * width_px / np.tan(0.5 * fov_x_rad)
    return np.array([[fx, 0.0, 0.5 * width_px], [0.0, fx, 0.5 * height_px], [0.0, 0.0, 1.0]])


def fov_x_from_K(K_px: np.ndarray, width_px: int) -> float:
    return float(2.0 * np.arctan(0.5 * width_px / K_px[0, 0]))


def scale_K(K_px: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K after resizing an image by (sx, sy) (pixel-centre convention preserved)."""
    out = np.array(K_px, dtype=np.float64)
    out[0, :] *= sx
    out[1, :] *= sy
    out[2] = [0.0, 0.0, 1.0]
    return out


def crop_K(K_px: np.ndarray, left_px: float, top_px: float) -> np.ndarray:
    """K after cropping an image so that (left, top) becomes its origin."""
    out = np.array(K_px, dtype=np.float64)
    out[0, 2] -= left_px
    out[1, 2] -= top_px
    return out


def pixel_rays_cam_cv(K_px: np.ndarray, width_px: int, height_px: int) -> np.ndarray:
    """Camera-frame rays through pixel centres with z = 1: [H, W, 3] (OpenCV axes)."""
    u = np.arange(width_px, dtype=np.float64) + 0.5
    v = np.arange(height_px, dtype=np.float64) + 0.5
    uu, vv = np.meshgrid(u, v)
    x = (uu - K_px[0, 2]) / K_px[0, 0]
    y = (vv - K_px[1, 2]) / K_px[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def ray_length_to_depth_z(ray_length: np.ndarray, K_px: np.ndarray) -> np.ndarray:
    """Ray length (Mitsuba/Kubric "depth") [H,W] -> z-distance [H,W]."""
    h, w = ray_length.shape
    rays = pixel_rays_cam_cv(K_px, w, h)
    return ray_length / np.linalg.norm(rays, axis=-1)


def depth_z_to_points_cam_cv(depth_z: np.ndarray, K_px: np.ndarray) -> np.ndarray:
    """Back-project a z-depth map [H,W] to camera-frame points [H,W,3] (non-finite stays non-finite)."""
    h, w = depth_z.shape
    return pixel_rays_cam_cv(K_px, w, h) * depth_z[..., None]


def depth_z_to_points_world(depth_z: np.ndarray, K_px: np.ndarray, world_from_cam_cv: np.ndarray) -> np.ndarray:
    """Back-project a z-depth map [H,W] to world points [H,W,3]."""
    pts = depth_z_to_points_cam_cv(depth_z, K_px)
    with np.errstate(invalid="ignore"):  # background (+inf depth) becomes non-finite points, by design
        return pts @ world_from_cam_cv[:3, :3].T + world_from_cam_cv[:3, 3]


def project_points_cv(points_cam_cv: np.ndarray, K_px: np.ndarray) -> np.ndarray:
    """Camera-frame points [N,3] -> continuous pixel coordinates [N,2] (pixel centres at +0.5)."""
    uvw = points_cam_cv @ K_px.T
    return uvw[:, :2] / uvw[:, 2:3]


# --- Blender camera parameters from K (used by the bpy adapters) ------------------------------


def blender_lens_from_K(K_px: np.ndarray, width_px: int, height_px: int, sensor_width_mm: float = 36.0) -> dict:
    """Blender camera data settings reproducing K (sensor_fit HORIZONTAL; square pixels assumed)."""
    fx = float(K_px[0, 0])
    # With sensor_fit HORIZONTAL the sensor width spans the image width, and Blender measures both shifts
    # in units of that width (with AUTO fit it would be the larger side; measured with world_to_camera_view).
    lens_mm = fx / width_px * sensor_width_mm
    return {
        "lens_mm": lens_mm,
        "sensor_width_mm": sensor_width_mm,
        "sensor_fit": "HORIZONTAL",
        "shift_x": (0.5 * width_px - float(K_px[0, 2])) / width_px,
        "shift_y": (float(K_px[1, 2]) - 0.5 * height_px) / width_px,
    }


def K_from_blender_lens(
    lens_mm: float, sensor_width_mm: float, shift_x: float, shift_y: float, width_px: int, height_px: int
) -> np.ndarray:
    """Inverse of :func:`blender_lens_from_K` (sensor_fit HORIZONTAL)."""
    fx = lens_mm / sensor_width_mm * width_px
    cx = 0.5 * width_px - shift_x * width_px
    cy = 0.5 * height_px + shift_y * width_px
    return np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])


# --- texture coordinates ---------------------------------------------------------------------


def uv_top_origin_from_uv(uv: np.ndarray) -> np.ndarray:
    """UVs [N,2] with origin bottom-left (glTF/Blender/polysense ``Part.uv``: row 0 of the texture is v = 1)
    -> origin top-left (v = 0 on row 0, as Mitsuba's bitmap texture reads it). An involution."""
    uv = np.asarray(uv, dtype=np.float64)
    return np.stack([uv[:, 0], 1.0 - uv[:, 1]], axis=1)


# --- quaternions (w, x, y, z) -----------------------------------------------------------------


def quat_wxyz_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """Unit-normalizes and converts quaternions [...,4] (w,x,y,z) to rotation matrices [...,3,3]."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat_wxyz(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices [...,3,3] -> unit quaternions [...,4] (w,x,y,z) with w >= 0."""
    from scipy.spatial.transform import Rotation

    rot = np.asarray(rot, dtype=np.float64)
    flat = rot.reshape(-1, 3, 3)
    xyzw = Rotation.from_matrix(flat).as_quat()
    wxyz = np.concatenate([xyzw[:, 3:4], xyzw[:, :3]], axis=1)
    wxyz *= np.where(wxyz[:, :1] < 0, -1.0, 1.0)
    return wxyz.reshape(rot.shape[:-2] + (4,))


#: Rotation taking polysense world axes (Z up) to Blender world axes: identical by design.
BLENDER_WORLD_FROM_WORLD = np.eye(4)
#: The 3DGS PLYs polysense writes are in the *reference camera's OpenCV frame* (model output; cameras.json names the view);
#: importing into Blender (Z up) maps that frame with this rotation so the object stands upright
#: when that camera looked roughly horizontally: (x, y, z)_cv -> (x, z, -y)_blender.
BLENDER_FROM_CAM_CV = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
