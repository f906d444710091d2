"""Reading and writing the artsfm file formats (docs/formats.md).

Readers raise :class:`artsfm.errors.InputError` naming the file, the line or key, and what is
wrong; writers replace their file atomically. Nothing here prints or exits.
"""

from .atomic import atomic_open, write_text_atomic
from .camera_file import read_camera, write_camera
from .consistency import check_observations_against_model
from .model_json import read_model, write_model
from .observations_csv import read_observations, write_observations
from .result_json import read_result, write_result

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
]
