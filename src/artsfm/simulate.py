"""Simulated articulated scenes with ground truth: the paper's protocol and general scenes.

Every function takes an explicit ``seed`` and draws from its own ``np.random.default_rng(seed)``,
so a seed fixes the scene completely. Frames are numbered 0..n_frames-1; frame 0 is the reference
frame of the truth (base pose identity, joint angles 0), as in the formats spec.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .camera import Camera
from .geometry import se3, so3
from .model import KinematicTree
from .observations import Observations
from .result import Result, canonical_joint_point

TRUTH_SCALE_GAUGE = "simulation units (ground truth)"

# Attempts at drawing a scene that satisfies the visibility conditions before giving up.
_MAX_ATTEMPTS = 200


@dataclass(frozen=True)
class SimulatedScene:
    """Observations of a simulated articulated object and the truth that produced them.

    observations: the noisy (and possibly corrupted) point tracks
    camera: the camera that took them
    tree: the kinematic tree of the object
    truth: the ground truth in result.json form (reference frame 0)
    uv_clean: (n, 2) noise-free projection of the true point of each observation row
    outlier: (n,) True where the observation was replaced by a random pixel
    """

    observations: Observations
    camera: Camera
    tree: KinematicTree
    truth: Result
    uv_clean: np.ndarray
    outlier: np.ndarray


@dataclass(frozen=True)
class SceneConfig:
    """A general simulated scene: an arm-like object of revolute links seen by one camera.

    n_links: number of links, the base included
    topology: "chain", "tree" (random tree) or an explicit parents tuple (-1 for the base,
        parents before children, length n_links)
    points_per_link: tracks on each link, one int for all or one per link
    n_frames: frames 0..n_frames-1
    static_base: the base does not move (a static camera watching a fixed-base arm)
    base_rotation_deg: bound on the base rotation angle, about the object's centroid
    base_translation: bound on the base translation, simulation units
    joint_amplitude_deg: bound on the joint angles
    noise_px: standard deviation of the Gaussian pixel noise, per coordinate
    outlier_fraction: fraction of the observations replaced by uniform random pixels in the image
    mislabel_fraction: fraction of the tracks whose link label is swapped to another link
    missing_fraction: fraction of the observations outside the reference frame dropped at random
    track_lifetime: fraction of the frames each track is followed for, one contiguous run at a
        random place (runs are cut at the ends of the sequence, each keeps at least 2 frames), as
        a tracker's tracks start and end mid-sequence; 1: every track over the whole sequence
    hold_fraction: fraction of the frames over which each joint holds its angle, one contiguous
        run at a random place: a link at rest on its parent for part of the sequence
    still_joints: links whose joint never turns (angle 0 in every frame); the truth reports them
        undetermined, as an estimator should (NaN axis and point, the reason in joint_reason)
    fx, width, height, distortion: the camera (fy = fx, principal point at the image centre)
    depth: distance of the object's centroid from the camera, simulation units
    link_length: length of each link, simulation units
    """

    n_links: int = 3
    topology: str | tuple[int, ...] = "chain"
    points_per_link: int | tuple[int, ...] = 12
    n_frames: int = 20
    static_base: bool = False
    base_rotation_deg: float = 15.0
    base_translation: float = 0.3
    joint_amplitude_deg: float = 40.0
    noise_px: float = 1.0
    outlier_fraction: float = 0.0
    mislabel_fraction: float = 0.0
    missing_fraction: float = 0.0
    track_lifetime: float = 1.0
    hold_fraction: float = 0.0
    still_joints: tuple[int, ...] = ()
    fx: float = 800.0
    width: int = 1280
    height: int = 960
    distortion: tuple[float, ...] = ()
    depth: float = 5.0
    link_length: float = 1.0

    def camera(self) -> Camera:
        """The configured camera, principal point at the image centre."""
        return Camera(
            self.width, self.height, self.fx, self.fx,
            (self.width - 1) / 2.0, (self.height - 1) / 2.0, tuple(self.distortion),
        )


# ---------------------------------------------------------------------------------------------
# Shared pieces


def _unit(v: np.ndarray) -> np.ndarray:
    """Rows of v scaled to unit length. v: (..., 3) -> (..., 3)"""
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_directions(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform unit vectors on the sphere, (n, 3)."""
    return _unit(rng.normal(size=(n, 3)))


def _canonical_joint_points(tree, axes, points_on_axis, link_points, point_links) -> np.ndarray:
    """Point on each joint axis closest to the centroid of its child link's points.

    axes, points_on_axis: (L, 3), row 0 unused; link_points: (P, 3); point_links: (P,)
    returns: (L, 3) with row 0 NaN
    """
    out = np.full((len(tree), 3), np.nan)
    for i in tree.joints:
        out[i] = canonical_joint_point(axes[i], points_on_axis[i], link_points[point_links == i])
    return out


def _truth(tree, axes, points_on_axis, base_rotation, base_translation, angles,
           link_points, point_links, diagnostics) -> Result:
    """The ground truth as a Result with reference frame 0.

    axes, points_on_axis: (L, 3); base_rotation: (F, 3, 3); base_translation: (F, 3);
    angles: (F, L); link_points: (P, 3) reference coordinates; point_links: (P,)
    """
    joint_axis = axes.copy()
    joint_axis[0] = np.nan
    n_frames = len(angles)
    return Result(
        tree=tree,
        reference_frame=0,
        scale_gauge=TRUTH_SCALE_GAUGE,
        joint_axis=joint_axis,
        joint_point=_canonical_joint_points(tree, axes, points_on_axis, link_points, point_links),
        frames=np.arange(n_frames, dtype=np.int64),
        base_rotation=base_rotation,
        base_translation=base_translation,
        angles=angles,
        point_tracks=tuple(str(p) for p in range(len(link_points))),
        point_links=np.asarray(point_links, dtype=np.int64),
        points=link_points,
        diagnostics=diagnostics,
    )


STILL_REASON = "the joint never turns (simulated still)"


def _still(truth: Result, still_joints) -> Result:
    """``truth`` with ``still_joints`` undetermined: a joint that never turns has no axis."""
    if not still_joints:
        return truth
    axis, point, reasons = truth.joint_axis.copy(), truth.joint_point.copy(), list(truth.joint_reason)
    for j in still_joints:
        axis[j] = point[j] = np.nan
        reasons[j] = STILL_REASON
    return replace(truth, joint_axis=axis, joint_point=point, joint_reason=tuple(reasons))


def _camera_points(truth: Result) -> np.ndarray:
    """Every truth point in the camera frame of every truth frame, (F, P, 3)."""
    cam_from_ref_link = truth.link_poses()[:, truth.point_links]  # (F, P, 4, 4)
    return se3.apply(cam_from_ref_link, truth.points[None])


def _in_image(camera: Camera, uv: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Whether pixels lie inside the image by at least ``margin``. uv: (..., 2) -> (...) bool"""
    lo = -0.5 + margin
    with np.errstate(invalid="ignore"):
        return (
            (uv[..., 0] >= lo) & (uv[..., 0] <= camera.width - 0.5 - margin)
            & (uv[..., 1] >= lo) & (uv[..., 1] <= camera.height - 0.5 - margin)
        )


def _base_about(centroid: np.ndarray, rotvec: np.ndarray, shift: np.ndarray):
    """Base pose rotating by ``rotvec`` about ``centroid`` and then shifting by ``shift``.

    centroid: (3,); rotvec, shift: (F, 3) -> rotation (F, 3, 3), translation (F, 3)
    """
    rotation = so3.exp(rotvec)
    return rotation, centroid - rotation @ centroid + shift


# ---------------------------------------------------------------------------------------------
# The paper's protocol (Section 6.1)

# x and y ranges of the points of base, link1, link2 (the paper's three regions).
_PAPER_BOXES = (((-2.5, -0.8), (-2.5, -0.8)), ((-0.8, 0.8), (-0.8, 0.8)), ((0.8, 2.5), (0.8, 2.5)))
_PAPER_DEPTH = (3.0, 4.0)
_PAPER_JOINTS = np.array([[-0.8, -0.8, 3.5], [0.8, 0.8, 3.5]])
_PAPER_JOINT_JITTER = 0.1
_PAPER_AXIS_CONE_DEG = 60.0
_PAPER_PIXEL_SIZE = 0.003
_PAPER_IMAGE_SIZE = 720


def paper_camera() -> Camera:
    """Unit focal length with 0.003 pixels: fx = fy = 333.33 px on a 720 x 720 image."""
    f = 1.0 / _PAPER_PIXEL_SIZE
    c = (_PAPER_IMAGE_SIZE - 1) / 2.0
    return Camera(_PAPER_IMAGE_SIZE, _PAPER_IMAGE_SIZE, f, f, c, c)


def _axes_in_cone(rng: np.random.Generator, n: int, half_angle_deg: float) -> np.ndarray:
    """Uniform unit vectors on the spherical cap of the given half angle around +z, (n, 3)."""
    cos_max = np.cos(np.radians(half_angle_deg))
    cz = rng.uniform(cos_max, 1.0, size=n)
    phi = rng.uniform(0.0, 2.0 * np.pi, size=n)
    sz = np.sqrt(1.0 - cz * cz)
    return np.stack([sz * np.cos(phi), sz * np.sin(phi), cz], axis=-1)


def _paper_profile(rng: np.random.Generator, n_frames: int, low: float, high: float, size: int):
    """Smooth magnitudes: 0 at frame 0, then ``low..high`` varying slowly from frame 1 on.

    returns: (n_frames, size) with column j equal to mid + half * sin(w (t - 1) + phi) for t >= 1
    """
    mid, half = 0.5 * (low + high), 0.5 * (high - low)
    w = rng.uniform(0.3, 0.8, size=size)
    phi = rng.uniform(0.0, 2.0 * np.pi, size=size)
    t = np.arange(n_frames, dtype=np.float64)[:, None]
    out = mid + half * np.sin(w * (t - 1.0) + phi)
    out[0] = 0.0
    return out


def simulate_paper(seed: int, *, n_frames: int = 10, structure_points: int = 15, motion_points: int = 8,
                   structure_noise_px: float = 1.5, motion_noise_px: float = 2.5) -> SimulatedScene:
    """The simulation of the paper's Section 6.1: a three-link chain base -> link1 -> link2.

    Structure: the points of base, link1 and link2 have x, y uniform in [-2.5, -0.8]^2,
    [-0.8, 0.8]^2 and [0.8, 2.5]^2 and depth z uniform in [3, 4] at the reference frame 0.
    Joint 1 lies near (-0.8, -0.8, 3.5), joint 2 near (0.8, 0.8, 3.5) (each coordinate moved by
    up to 0.1). Joint axes are uniform on the spherical cap within 60 degrees of the optical axis
    (+z), so that every joint rotation shows in the image; the sign of the rotation comes from the
    angle, which is positive or negative at random.

    Camera: the paper's unit focal length with pixel size 0.003 gives fx = fy = 333.33 px. Its
    500 x 500 image cannot hold its own point ranges (x = 2.5 at depth 3 is 278 px from the
    centre), so the image is 720 x 720 with cx = cy = 359.5.

    Motion: frame 0 is the reference. From frame 1 on, each joint angle has magnitude
    |theta(t)| = 32.5 + 12.5 sin(w (t - 1) + phi) degrees (in [20, 45] degrees, the range of the
    paper's Table 1 and Fig. 6; random w in [0.3, 0.8] rad per frame, random phase), with a random
    sign per joint; the base rotates about the centroid of all points by an angle in [5, 15]
    degrees about a fixed random axis and shifts by [0.1, 0.3] units along a fixed random
    direction, both varying the same smooth way. So frame 1, the structure frame, has every joint
    rotated by at least 20 degrees and the base moved. Motions that would take a point out of the
    image (or closer than 0.5 units to the camera) are drawn again from the same generator.

    Observations: frames 0 and 1 see ``structure_points`` tracks per link with noise uniform in
    +-``structure_noise_px`` per coordinate; frames >= 2 see only the first ``motion_points`` tracks
    of each link with +-``motion_noise_px`` (the paper: 15 points, 3 px noise range for the structure
    step; 8 points, 5 px range for the motion step). Track ids are "0".."3S-1", link by link.
    """
    if n_frames < 2:
        raise ValueError(f"n_frames must be >= 2 (frames 0 and 1 give the structure), got {n_frames}")
    if not 1 <= motion_points <= structure_points:
        raise ValueError(
            f"need 1 <= motion_points <= structure_points, got {motion_points} and {structure_points}"
        )
    rng = np.random.default_rng(seed)
    camera = paper_camera()
    tree = KinematicTree.chain(("base", "link1", "link2"))
    n_links = len(tree)

    link_points = np.concatenate([
        np.stack([
            rng.uniform(*xr, size=structure_points),
            rng.uniform(*yr, size=structure_points),
            rng.uniform(*_PAPER_DEPTH, size=structure_points),
        ], axis=-1)
        for xr, yr in _PAPER_BOXES
    ])
    point_links = np.repeat(np.arange(n_links), structure_points)
    points_on_axis = np.zeros((n_links, 3))
    points_on_axis[1:] = _PAPER_JOINTS + rng.uniform(-_PAPER_JOINT_JITTER, _PAPER_JOINT_JITTER, (2, 3))
    centroid = link_points.mean(axis=0)
    diagnostics = {
        "method": "simulation", "seed": seed, "protocol": "paper 6.1",
        "structure_noise_px": structure_noise_px, "motion_noise_px": motion_noise_px,
        "outlier_observations": 0, "outlier_tracks": [],
    }

    for _ in range(_MAX_ATTEMPTS):
        axes = np.zeros((n_links, 3))
        axes[1:] = _axes_in_cone(rng, n_links - 1, _PAPER_AXIS_CONE_DEG)
        angles = np.zeros((n_frames, n_links))
        signs = rng.choice([-1.0, 1.0], size=n_links - 1)
        angles[:, 1:] = signs * np.radians(_paper_profile(rng, n_frames, 20.0, 45.0, n_links - 1))
        base_axis = _random_directions(rng, 1)[0]
        shift_direction = _random_directions(rng, 1)[0]
        rot_angle = np.radians(_paper_profile(rng, n_frames, 5.0, 15.0, 1))
        shift = _paper_profile(rng, n_frames, 0.1, 0.3, 1) * shift_direction
        base_rotation, base_translation = _base_about(centroid, rot_angle * base_axis, shift)
        truth = _truth(tree, axes, points_on_axis, base_rotation, base_translation, angles,
                       link_points, point_links, diagnostics)
        points_cam = _camera_points(truth)
        uv_clean = camera.project(points_cam)
        if np.all(points_cam[..., 2] > 0.5) and np.all(_in_image(camera, uv_clean)):
            break
    else:
        raise RuntimeError(f"no motion keeps every point in the image after {_MAX_ATTEMPTS} draws")

    first_tracks = (np.arange(len(link_points)) % structure_points) < motion_points
    seen = np.ones((n_frames, len(link_points)), dtype=bool)
    seen[2:] = first_tracks
    noise_px = np.where(np.arange(n_frames) < 2, structure_noise_px, motion_noise_px)
    noise = rng.uniform(-1.0, 1.0, size=uv_clean.shape) * noise_px[:, None, None]

    fi, ti = np.nonzero(seen)
    observations = Observations(
        frame=fi.astype(np.int64), track=ti.astype(np.int64), uv=(uv_clean + noise)[fi, ti],
        track_ids=truth.point_tracks, track_links=tuple(tree.names[l] for l in point_links),
    )
    return SimulatedScene(observations, camera, tree, truth, uv_clean[fi, ti], np.zeros(len(fi), bool))


# ---------------------------------------------------------------------------------------------
# General scenes


def _parents(config: SceneConfig, rng: np.random.Generator) -> tuple[int, ...]:
    n = config.n_links
    if n < 1:
        raise ValueError(f"n_links must be >= 1, got {n}")
    if config.topology == "chain":
        return tuple(range(-1, n - 1))
    if config.topology == "tree":
        return (-1,) + tuple(int(rng.integers(0, i)) for i in range(1, n))
    if isinstance(config.topology, str):
        raise ValueError(f"topology must be 'chain', 'tree' or a parents tuple, got {config.topology!r}")
    parents = tuple(int(p) for p in config.topology)
    if len(parents) != n:
        raise ValueError(f"topology has {len(parents)} parents but n_links is {n}")
    if parents[0] != -1 or any(not 0 <= p < i for i, p in enumerate(parents) if i > 0):
        raise ValueError(f"parents {parents} must be -1 for link 0 and smaller than the link's index")
    return parents


def _points_per_link(config: SceneConfig) -> np.ndarray:
    counts = np.broadcast_to(np.asarray(config.points_per_link, dtype=np.int64), (config.n_links,))
    if np.any(counts < 1):
        raise ValueError(f"every link needs at least one point, got points_per_link={config.points_per_link}")
    return counts


def _arm_geometry(rng, tree: KinematicTree, counts: np.ndarray, length: float):
    """Links as boxes along random directions, each starting at the joint with its parent.

    The base is a box of length x length x length/2 around the origin; link i extends by
    ``length`` from its joint along a direction near the image plane, within 0.15 length of that
    line. Children attach where their parent ends (at the base's rim in their own direction).
    returns: points_on_axis (L, 3) (row 0 unused), link_points (P, 3), point_links (P,)
    """
    n_links = len(tree)
    directions = np.zeros((n_links, 3))
    joint_at = np.zeros((n_links, 3))
    pieces = [rng.uniform(-0.5, 0.5, size=(counts[0], 3)) * length * np.array([1.0, 1.0, 0.5])]
    for i in tree.joints:
        p = tree.parents[i]
        if p == 0:
            heading = rng.uniform(0.0, 2.0 * np.pi)
        else:
            heading = np.arctan2(directions[p, 1], directions[p, 0]) + rng.uniform(-np.pi / 3, np.pi / 3)
        directions[i] = _unit(np.array([np.cos(heading), np.sin(heading), rng.uniform(-0.3, 0.3)]))
        joint_at[i] = 0.5 * length * directions[i] if p == 0 else joint_at[p] + length * directions[p]
        across = np.linalg.svd(directions[i][None])[2][1:]  # (2, 3) orthonormal to the direction
        along = rng.uniform(0.1, 1.0, size=(counts[i], 1)) * length * directions[i]
        side = rng.uniform(-0.15, 0.15, size=(counts[i], 2)) * length @ across
        pieces.append(joint_at[i] + along + side)
    link_points = np.concatenate(pieces)
    point_links = np.repeat(np.arange(n_links), counts)
    return joint_at, link_points, point_links


def _smooth_channels(rng, n_frames: int, amplitude: float, size: int) -> np.ndarray:
    """Smooth random curves, 0 at frame 0 and bounded by ``amplitude``: (n_frames, size).

    Each is amplitude * (sin(w t + phi) - sin(phi)) / 2 with about one period over the sequence.
    """
    w = 2.0 * np.pi / max(n_frames - 1, 1) * rng.uniform(0.5, 1.5, size=size)
    phi = rng.uniform(0.0, 2.0 * np.pi, size=size)
    t = np.arange(n_frames, dtype=np.float64)[:, None]
    return amplitude * 0.5 * (np.sin(w * t + phi) - np.sin(phi))


def _choose(rng, n: int, fraction: float, name: str) -> np.ndarray:
    """round(fraction * n) distinct indices out of range(n), sorted, (k,)."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"{name} must be in [0, 1], got {fraction}")
    return np.sort(rng.choice(n, size=int(round(fraction * n)), replace=False))


def _hold(rng, angles, fraction: float) -> None:
    """Each joint's angle held still over a random run of ``fraction`` of the frames, in place.
    angles: (F, L), column 0 the base's (untouched)"""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"hold_fraction must be in [0, 1], got {fraction}")
    n_frames = len(angles)
    length = int(round(fraction * n_frames))
    if length < 2:
        return
    for j in range(1, angles.shape[1]):
        start = int(rng.integers(0, n_frames - length + 1))
        angles[start:start + length, j] = angles[start, j]


def _track_runs(rng, n_frames: int, n_tracks: int, lifetime: float) -> np.ndarray:
    """(F, P) bool: the frames each track is followed in, one run of ``lifetime`` of the frames."""
    if not 0.0 < lifetime <= 1.0:
        raise ValueError(f"track_lifetime must be in (0, 1], got {lifetime}")
    length = max(2, int(round(lifetime * n_frames)))
    if length >= n_frames:
        return np.ones((n_frames, n_tracks), bool)
    start = rng.integers(-(length - 2), n_frames - 1, size=n_tracks)
    t = np.arange(n_frames)[:, None]
    return (t >= start) & (t < start + length)


def simulate_scene(config: SceneConfig, seed: int) -> SimulatedScene:
    """A general simulated scene; see :class:`SceneConfig` for the knobs.

    Structure: links named "base", "link1", ... with the configured topology; link points in boxes
    that grow from each joint (see ``_arm_geometry``), the whole object shifted so its centroid is
    on the optical axis at ``depth``. Joint axes are uniform on the sphere. Structures whose
    reference frame does not fit into the image are drawn again.

    Motion: every joint angle, each component of the base rotation vector (rotation about the
    object's centroid) and each component of the base translation is a smooth random curve with
    about one period over the sequence, 0 at frame 0 and bounded by the configured amplitude
    (divided by sqrt(3) per component for the base).

    Observations, in this order: Gaussian noise of ``noise_px``; observations whose noise-free
    projection is outside the image or behind the camera are dropped; ``missing_fraction`` of the
    remaining observations outside frame 0 are dropped at random; ``outlier_fraction`` of what is
    left is replaced by uniform random pixels; ``mislabel_fraction`` of the tracks get the label of
    another link (the truth keeps their true link; their ids are in diagnostics "outlier_tracks").
    """
    rng = np.random.default_rng(seed)
    if config.n_frames < 2:
        raise ValueError(f"n_frames must be >= 2, got {config.n_frames}")
    if config.mislabel_fraction > 0 and config.n_links < 2:
        raise ValueError("mislabelling needs at least two links")
    if not all(isinstance(j, (int, np.integer)) and 1 <= j < config.n_links for j in config.still_joints):
        raise ValueError(f"still_joints must be links 1..{config.n_links - 1} (the base has no joint), "
                         f"got {config.still_joints}")
    camera = config.camera()
    tree = KinematicTree(("base",) + tuple(f"link{i}" for i in range(1, config.n_links)),
                         _parents(config, rng))
    counts = _points_per_link(config)
    n_frames = config.n_frames

    for _ in range(_MAX_ATTEMPTS):
        joint_at, link_points, point_links = _arm_geometry(rng, tree, counts, config.link_length)
        offset = np.array([0.0, 0.0, config.depth]) - link_points.mean(axis=0)
        link_points = link_points + offset
        joint_at = joint_at + offset
        uv_ref = camera.project(link_points)
        if np.all(link_points[:, 2] > 0.0) and np.all(_in_image(camera, uv_ref, margin=1.0)):
            break
    else:
        raise ValueError(
            f"the object does not fit into the image in {_MAX_ATTEMPTS} draws: "
            "use fewer links, shorter links, a larger depth or a wider camera"
        )

    axes = np.zeros((config.n_links, 3))
    axes[1:] = _random_directions(rng, config.n_links - 1)
    angles = np.zeros((n_frames, config.n_links))
    angles[:, 1:] = _smooth_channels(rng, n_frames, np.radians(config.joint_amplitude_deg),
                                     config.n_links - 1)
    # the knobs added later draw from their own stream, so the scenes without them are unchanged
    extra = np.random.default_rng((seed, 1))
    _hold(extra, angles, config.hold_fraction)
    angles[:, list(config.still_joints)] = 0.0
    if config.static_base:
        rotvec = np.zeros((n_frames, 3))
        shift = np.zeros((n_frames, 3))
    else:
        rotvec = _smooth_channels(rng, n_frames, np.radians(config.base_rotation_deg) / np.sqrt(3.0), 3)
        shift = _smooth_channels(rng, n_frames, config.base_translation / np.sqrt(3.0), 3)
    base_rotation, base_translation = _base_about(link_points.mean(axis=0), rotvec, shift)
    truth = _truth(tree, axes, joint_at, base_rotation, base_translation, angles,
                   link_points, point_links, {})
    truth = _still(truth, config.still_joints)

    points_cam = _camera_points(truth)
    uv_clean = camera.project(points_cam)
    visible = (points_cam[..., 2] > 0.0) & _in_image(camera, uv_clean)
    visible &= _track_runs(extra, n_frames, len(link_points), config.track_lifetime)
    fi, ti = np.nonzero(visible)

    outside_reference = np.nonzero(fi != 0)[0]
    dropped = outside_reference[
        _choose(rng, len(outside_reference), config.missing_fraction, "missing_fraction")
    ]
    keep = np.ones(len(fi), dtype=bool)
    keep[dropped] = False
    fi, ti = fi[keep], ti[keep]

    uv_true = uv_clean[fi, ti]
    uv = uv_true + rng.normal(scale=config.noise_px, size=uv_true.shape)
    outlier = np.zeros(len(fi), dtype=bool)
    outlier[_choose(rng, len(fi), config.outlier_fraction, "outlier_fraction")] = True
    n_out = int(outlier.sum())
    uv[outlier] = rng.uniform([-0.5, -0.5], [camera.width - 0.5, camera.height - 0.5], size=(n_out, 2))

    labels = list(point_links)
    mislabelled = _choose(rng, len(labels), config.mislabel_fraction, "mislabel_fraction")
    for p in mislabelled:
        others = [l for l in range(config.n_links) if l != labels[p]]
        labels[p] = int(rng.choice(others))

    truth.diagnostics = {
        "method": "simulation", "seed": seed, "noise_px": config.noise_px,
        "outlier_observations": n_out,
        "outlier_tracks": [truth.point_tracks[p] for p in mislabelled],
        "missing_observations": int(len(dropped)),
    }
    observations = Observations(
        frame=fi.astype(np.int64), track=ti.astype(np.int64), uv=uv,
        track_ids=truth.point_tracks, track_links=tuple(tree.names[l] for l in labels),
    )
    return SimulatedScene(observations, camera, tree, truth, uv_true, outlier)


def write_scene(scene: SimulatedScene, directory) -> dict[str, Path]:
    """Write observations.csv, camera.json, model.json and truth.json into ``directory``.

    returns: the path of each file by its name
    """
    from .io import write_camera, write_model, write_observations, write_result

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    names = ("observations.csv", "camera.json", "model.json", "truth.json")
    paths = {name: directory / name for name in names}
    write_observations(paths["observations.csv"], scene.observations)
    write_camera(paths["camera.json"], scene.camera)
    write_model(paths["model.json"], scene.tree)
    write_result(paths["truth.json"], scene.truth)
    return paths
