"""artsfm: articulated structure-from-motion from one calibrated camera.

The top-level API (docs/api.md): read the inputs, :func:`reconstruct`, write or evaluate the
:class:`Result`. Bad input raises :class:`InputError`; an estimation that fails returns a Result
with ``status == "failed"`` and the reason in ``message``.

Example: the paper's simulated three-link chain without noise, reconstructed by the paper's
method and compared with the truth.

>>> import artsfm
>>> scene = artsfm.simulate_paper(0, structure_noise_px=0, motion_noise_px=0)
>>> result = artsfm.reconstruct(scene.observations, scene.camera, scene.tree, method="paper")
>>> result.status, len(result.frames), result.tree.names
('ok', 10, ('base', 'link1', 'link2'))
>>> result.joint_axis.shape, result.angles.shape
((3, 3), (10, 3))
>>> artsfm.evaluate(result, scene.truth).angle_rmse_deg < 1e-3
True

From files (docs/formats.md)::

    obs = artsfm.read_observations("observations.csv")
    camera = artsfm.read_camera("camera.json")
    tree = artsfm.read_model("model.json")          # optional: None finds the topology
    result = artsfm.reconstruct(obs, camera, tree, method="ba")
    artsfm.write_result("result.json", result)
"""

from __future__ import annotations

from .camera import Camera
from .errors import InputError
from .evaluate import Evaluation, evaluate
from .io import read_camera, read_model, read_observations, read_result, write_result
from .model import KinematicTree
from .observations import Observations
from .pipeline import METHODS, reconstruct
from .result import Result
from .simulate import simulate_paper

__version__ = "0.1.0"

__all__ = [
    "METHODS",
    "Camera",
    "Evaluation",
    "InputError",
    "KinematicTree",
    "Observations",
    "Result",
    "__version__",
    "evaluate",
    "read_camera",
    "read_model",
    "read_observations",
    "read_result",
    "reconstruct",
    "simulate_paper",
    "write_result",
]
