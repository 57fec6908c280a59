"""Camera geometry for DIREG3D, NumPy and OpenCV only (never torch).

Fisheye projection, rigs, virtual cameras, crops, the 28-D metadata, stereo extrinsics and
left-hand mirroring, all batched over boxes.
"""

from direg3d.geometry.boxes import (
    CROP_SIZE,
    box_centres,
    boxes_from_points,
    check_boxes,
    crop_scales,
    square_boxes,
)
from direg3d.geometry.crop import (
    camera_to_crop_pixels,
    crop_affines,
    crop_camera,
    crop_images,
    crop_intrinsics,
    crop_pixels_to_camera_rays,
    crop_to_image_pixels,
    image_to_crop_pixels,
)
from direg3d.geometry.fisheye import (
    FisheyeCamera,
    distort_theta,
    monotonic_theta_limit,
    project_points_kannala_brandt,
    unproject_pixels_kannala_brandt,
)
from direg3d.geometry.metadata import (
    METADATA_DIM,
    STEREO_DIM,
    MetadataNormalizer,
    metadata_vector,
    metadata_vectors,
)
from direg3d.geometry.mirror import (
    mirror_boxes,
    mirror_image,
    mirror_pixels,
    mirror_points,
    mirror_rotations,
)
from direg3d.geometry.rig import Rig, RigCamera, default_rig, load_opencv_camera, save_opencv_camera
from direg3d.geometry.stereo import stereo_extrinsics, stereo_vectors, triangulate_midpoints
from direg3d.geometry.transforms import (
    axis_angle_to_matrix,
    invert_transform,
    make_transform,
    transform_points,
)
from direg3d.geometry.virtual_camera import (
    camera_to_virtual,
    rotations_to_optical_axis,
    virtual_camera_rotations,
    virtual_to_camera,
)

__all__ = [
    "CROP_SIZE",
    "METADATA_DIM",
    "STEREO_DIM",
    "FisheyeCamera",
    "MetadataNormalizer",
    "Rig",
    "RigCamera",
    "axis_angle_to_matrix",
    "box_centres",
    "boxes_from_points",
    "camera_to_crop_pixels",
    "camera_to_virtual",
    "check_boxes",
    "crop_affines",
    "crop_camera",
    "crop_images",
    "crop_intrinsics",
    "crop_pixels_to_camera_rays",
    "crop_scales",
    "crop_to_image_pixels",
    "default_rig",
    "distort_theta",
    "image_to_crop_pixels",
    "invert_transform",
    "load_opencv_camera",
    "make_transform",
    "metadata_vector",
    "metadata_vectors",
    "mirror_boxes",
    "mirror_image",
    "mirror_pixels",
    "mirror_points",
    "mirror_rotations",
    "monotonic_theta_limit",
    "project_points_kannala_brandt",
    "rotations_to_optical_axis",
    "save_opencv_camera",
    "square_boxes",
    "stereo_extrinsics",
    "stereo_vectors",
    "transform_points",
    "triangulate_midpoints",
    "unproject_pixels_kannala_brandt",
    "virtual_camera_rotations",
    "virtual_to_camera",
]
