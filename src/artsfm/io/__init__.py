"""Reading and writing the artsfm file formats (docs/formats.md).

Readers raise :class:`artsfm.errors.InputError` naming the file, the line or key, and what is
wrong; writers replace their file atomically. Nothing here prints or exits.
"""

from .atomic import atomic_open, write_text_atomic
from .camera_file import read_camera, write_camera
from .colmap import read_colmap_camera
from .consistency import check_observations_against_model
from .exports import write_angles_csv, write_bvh, write_ply
from .model_json import read_model, write_model
from .observations_csv import read_observations, write_observations
from .result_json import read_result, write_result
from .tracks_npz import read_tracks_npz, write_tracks_npz
from .urdf import urdf_text, write_urdf

__all__ = [
    "atomic_open",
    "check_observations_against_model",
    "read_camera",
    "read_model",
    "read_observations",
    "read_result",
    "write_camera",
    "write_model",
    "write_observations",
    "write_result",
    "write_text_atomic",
    "read_colmap_camera",
    "read_tracks_npz",
    "urdf_text",
    "write_angles_csv",
    "write_bvh",
    "write_ply",
    "write_tracks_npz",
    "write_urdf",
]
