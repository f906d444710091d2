"""Local search over the links' mirror images, judged by the articulated cost.

Every link's rigid reconstruction comes in two mirror images (:mod:`.rigid`), and the joints
decide between them (:func:`.rigid.choose_mirrors`) by how close the turns of a child relative
to its parent are to one fixed axis. With a few degrees of error in each link's rotations and
joints that turn little, that score is noise for some joints, and one wrong link puts the
adjustment in a wrong basin; its cost, though, says so: the wrong image fits the tracks worse
once the joints hold the links together. So from the best of the greedy choices, the image of
one link, or of all links below one joint, is flipped at a time, each such start is ranked by
the short adjustment that ranks all starts (``score``, given a round's starts together so that
it can stop the poor ones early), and the search moves to the best one while the cost drops.

Links with too few tracks for a motion of their own are fitted through their joints from their
parents' poses (:mod:`.sparse_links`), which before any adjustment come from the parents' rigid
reconstructions alone, degrees off on a small base: the fit can then favour a wrong axis, or hold
a turning joint rigid, and the adjustment keeps it. Once adjusted, the parents' poses are better,
so those links are fitted again from the answers (:func:`joint_refit_starts`), and the refits
whose short adjustment ends below the answers' own are adjusted in full (:func:`refit_choices`).
So is a link with tracks enough that is seen by too few of them in some frame (40% of the
observations missing, or a link leaving the image), with its parent: its rigid reconstruction
is weak in those frames, and its fit through the joint from the parent's adjusted poses can
reach a basin no start of the links' own did (:func:`refitted_links`).

Under weak perspective the whole object reflected through a plane across the line of sight
projects as the object does (its joints reflected with it); the perspective breaks the tie, but
only weakly for a small object that turns little out of the image plane. The links' rigid
reconstructions are least certain in just those turns, and the adjustment from them can end in
the reversed basin as a whole, every link's image chosen right (chain3-2px seed 142: every
link's out-of-plane turns reversed and shrunk to 0.3 of the true ones, robust cost 3991
against the truth's 3894, RMSE 7.4 times the bound). No start of the search is near the other
basin, so the fit taken is reflected and adjusted again (:func:`reversal_choices`).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..result import Result

# Rounds of moving to the best neighbour: each costs one closed form and one short adjustment
# per link and per joint.
MAX_ROUNDS = 2


def _neighbours(tree, choice: np.ndarray, flippable: np.ndarray) -> list[np.ndarray]:
    """The choices (L,) one flip from ``choice``: the image of one link, or of the subtree below
    one joint (the two differ where the joint's child has children), only of ``flippable`` links."""
    moves = tree.moved_by()  # (L, L): moves[l, j] joint j moves link l
    masks = [np.arange(len(tree)) == i for i in np.nonzero(flippable)[0]]
    masks += [moves[:, j] & flippable for j in tree.joints if (moves[:, j] & flippable).sum() > 1]
    out, seen = [], set()
    for mask in masks:
        flipped = np.where(mask, 1 - choice, choice)
        if tuple(flipped) not in seen:
            seen.add(tuple(flipped))
            out.append(flipped)
    return out


def search_mirrors(starts, seeded: list[tuple[np.ndarray, list[Result]]],
                   score: Callable[[list[Result]], list[float]]) -> list[Result]:
    """The starts of a better choice of mirror images than the given ones, or [].

    starts: :class:`.initialize.MirrorStarts` of the sequence; seeded: the given choices (L,)
    (mirror index per link, -1 where none) with their closed-form starts; score: costs of
    starts after a short adjustment (inf where unusable), given a batch of them.
    returns: the closed-form starts of the best choice found, where it beats every given one
    """
    tree = starts.tree
    counts = np.bincount(starts.track_link[starts.track_link >= 0], minlength=len(tree))
    # a link with too few tracks of its own is fitted through its joint, whatever its image
    from .initialize import MIN_OWN_TRACKS

    both = np.isfinite(starts.candidates.cost).all(axis=0) & (counts >= MIN_OWN_TRACKS)
    visited = dict(zip((tuple(choice) for choice, _ in seeded), _scored([results for _, results in seeded], score)))
    best = min(visited, key=visited.get)
    best_cost, best_results = visited[best], None
    for round_ in range(MAX_ROUNDS):
        current = np.array(best)
        found = [(tuple(choice), starts.start(choice, f"mirror search {round_ + 1}.{k + 1}"))
                 for k, choice in enumerate(_neighbours(tree, current, both & (current >= 0)))
                 if tuple(choice) not in visited]
        moved = False
        for (choice, results), cost in zip(found, _scored([results for _, results in found], score)):
            visited[choice] = cost
            if cost < best_cost:
                best, best_cost, best_results, moved = choice, cost, results, True
        if not moved:
            break
    return best_results or []


def _scored(groups: list[list[Result]], score) -> list[float]:
    """The lowest cost of each group of starts (inf where empty), all scored in one batch."""
    costs = iter(score([r for results in groups for r in results]) if groups else [])
    return [min((next(costs) for _ in results), default=np.inf) for results in groups]


# Joint refits (:func:`refit_choices`): answers closer than this in every joint angle (rad) are
# one answer (two starts adjusted into one minimum), refitted once.
SAME_ANSWER_RAD = 1e-3


def joint_refit_starts(starts, answers: list[tuple[str, Result]], links: list[int] | None = None,
                       always_turn: bool = False) -> list[Result]:
    """Starts from finished fits with the links fitted through their joints fitted again, from
    the fits' own poses of their parents.

    A link with fewer than ``MIN_OWN_TRACKS`` tracks is fitted through its joint from its
    parent's poses before any adjustment (:mod:`.initialize`, step 6), and those poses come from
    the parent's rigid reconstruction alone, degrees off on a small link (bas-relief): from
    them the joint fit can favour a wrong axis, and the adjustment keeps it (its few tracks fit
    a wrong turn about as well), or hold a turning joint rigid. The adjusted fit's poses of the
    parent are better (every track and the joints held them). So for every such link, each
    answer is kept outside the subtree the link's joint moves, and the subtree is fitted again
    through its joints, parents first (:func:`.initialize.fit_through_joints`, in the modes
    REFIT_MODES), with the answer's link labels.

    starts: :class:`.initialize.MirrorStarts` or :class:`.initialize.SequenceRays` of the
    sequence; answers: (name, adjusted Result) each; links: the links to refit (None:
    :func:`refitted_links`); always_turn: their joints fitted turning, the turn not tested (as
    :func:`.initialize.fit_through_joints` takes it)
    returns: the closed-form starts (Result each, "failed" with the reason where a refit
    triangulated nothing), the first answer's first; method "joint refit of <link> (<name><label>)";
    diagnostics["refitted_links"]: the links fitted again
    """
    from .initialize import fit_through_joints

    tree = starts.tree
    n_frames, n_links = len(starts.frames), len(tree)
    sparse = refitted_links(starts) if links is None else list(links)
    moves = tree.moved_by()  # (L, L): moves[l, j] joint j moves link l
    index = {t: k for k, t in enumerate(starts.track_ids)}
    out = []
    for name, answer in answers:
        if not answer.ok or not sparse:
            continue
        rows = np.searchsorted(starts.frames, answer.frames)
        solved = np.zeros(n_frames, bool)
        solved[rows] = True
        rot, trans = np.full((n_frames, 3, 3), np.nan), np.full((n_frames, 3), np.nan)
        angles = np.full((n_frames, n_links), np.nan)
        rot[rows], trans[rows], angles[rows] = answer.base_rotation, answer.base_translation, answer.angles
        # the answer's labels where it kept a point (it may have moved a wrongly labelled track)
        track_link = starts.track_link.copy()
        xyz_all = np.full((len(starts.track_ids), 3), np.nan)
        mine = np.array([index[t] for t in answer.point_tracks], dtype=np.int64)
        track_link[mine], xyz_all[mine] = answer.point_links, answer.points
        for i in sparse:
            known = ~moves[:, i]
            xyz = np.where(known[np.maximum(track_link, 0)][:, None] & (track_link >= 0)[:, None], xyz_all, np.nan)
            refit_angles = np.where(known[None, :], angles, np.nan)
            refit_angles[:, 0] = 0.0
            reasons = [r if known[k] else None for k, r in enumerate(answer.joint_reason)]
            fits = {}  # the modes share the fits from identical parent poses
            outcomes = [outcome for adjust in REFIT_MODES for outcome in fit_through_joints(
                tree, known, reasons, rot, trans, refit_angles, np.where(known[:, None], answer.joint_axis, np.nan),
                np.where(known[:, None], answer.joint_point, np.nan), xyz, solved, starts.ref, starts.fit_rays,
                track_link, starts.pixel_scale, starts.noise, adjust, fits, always_turn)]
            out += [_refit_result(starts, f"joint refit of {tree.names[i]} ({name}"
                                          f"{label})", solved, track_link, outcome, np.nonzero(~known)[0])
                    for *outcome, label in outcomes]
    return out


def refitted_links(starts, thin: bool = True) -> list[int]:
    """The links :func:`joint_refit_starts` fits again by default: those with fewer than
    ``MIN_OWN_TRACKS`` tracks (fitted through their joints from the start), and where ``thin``
    those with more seen by fewer in some frame, with their parents (but the base).

    A thin link's own reconstruction is weak in those frames, the joint pulls its parent with it,
    and a refit from the parent alone does not undo that: at 40% missing (link2 seen by 4 of its
    12 tracks in one or two frames, every fit of the links' own 34-40 deg off in joint 2 and
    accepted by the test), the refit of link1 and link2 from the base reached the truth's basin
    in seeds 48 and 150 (12.97 -> 0.92 and 1.28 times the bound), that of link2 alone in 48 only.

    starts: as :func:`joint_refit_starts` takes it
    returns: the links' indices, in increasing order
    """
    from .initialize import MIN_OWN_TRACKS

    tree, link, n_links = starts.tree, starts.track_link, len(starts.tree)
    counts = np.bincount(link[link >= 0], minlength=n_links)
    frame, track = np.nonzero(np.isfinite(starts.fit_rays).all(axis=-1))
    on = link[track] >= 0
    per_frame = np.bincount(frame[on] * n_links + link[track[on]],
                            minlength=len(starts.frames) * n_links).reshape(-1, n_links)  # (F, L)
    sparse = {i for i in tree.joints if counts[i] < MIN_OWN_TRACKS}
    seen_by_few = set()
    if thin:
        seen_by_few = {i for i in tree.joints if i not in sparse and (per_frame[:, i] < MIN_OWN_TRACKS).any()}
    return sorted(sparse | seen_by_few | {tree.parents[i] for i in seen_by_few if tree.parents[i] > 0})


# The joint fits' modes of the refits (as initialize.JOINT_FIT_MODES): the parents' poses held
# (they are the adjusted ones), and each candidate adjusted with the links fitted before it
# (a link of a chain below a sparse link needs its parent's angles moved with it).
REFIT_MODES = (False, True)


def _refit_result(starts, name, solved, track_link, outcome, refitted) -> Result:
    """One outcome of :func:`.initialize.fit_through_joints` as a start (a Result at median
    depth 1), the links ``refitted`` through their joints in its diagnostics."""
    from .initialize import fitted_start

    return fitted_start(starts.tree, int(starts.frames[starts.ref]), starts.frames, solved, starts.track_ids,
                        track_link, *outcome, {"method": name, "per_link_noise_px": starts.noise,
                                               "refitted_links": [int(link) for link in refitted]})


def distinct_answers(answers: list[tuple[str, Result]], most: int) -> list[tuple[str, Result]]:
    """At most ``most`` of the ``answers`` ((name, Result) each, best first), each differing from
    every earlier one in some joint's angle by more than SAME_ANSWER_RAD (a wrong basin differs
    by degrees) or in its frames."""
    out = []
    for name, answer in answers:
        if not answer.ok:
            continue
        if all(len(answer.frames) != len(other.frames) or not np.allclose(
                np.nan_to_num(answer.angles), np.nan_to_num(other.angles), atol=SAME_ANSWER_RAD, rtol=0.0)
               for _, other in out):
            out.append((name, answer))
        if len(out) == most:
            break
    return out


def refit_choices(starts, attempts: list, score, screened, most: int, links: list[int] | None = None) -> list:
    """The joint refits (:func:`joint_refit_starts`) of the best distinct answers worth a
    full adjustment: those whose screened cost is below that of the answer of lowest robust
    cost (the one the adjustment returns, screened as a start), at most ``most``, of distinct
    costs (two refits that screen to one cost reached one minimum). A refit that turns a joint
    that answer holds rigid must beat it by the joint's turn threshold
    (:func:`.sparse_links.turn_threshold`, over the frames): the turn has 4 + one angle per
    frame more to fit the noise with (and the costs are compared as they are, in the end).

    attempts: the bundle adjustment's [(name, Result or None, robust cost), ...]; score: the
    screened costs of a list of starts (as ``search_mirrors`` takes it); screened: [(screened
    cost, start), ...] of a list of starts, lowest first, the unusable ones left out (both from
    the bundle adjustment; a start is (name, its prepared start with the Result as ``init``));
    links: the links to refit (as :func:`joint_refit_starts` takes them; None: :func:`refitted_links`)
    returns: the screened starts to adjust, [(cost, start), ...]
    """
    from .sparse_links import turn_threshold

    done = sorted((cost, k) for k, (_, result, cost) in enumerate(attempts) if result is not None)
    sources = distinct_answers([attempts[k][:2] for _, k in done], most)
    refits = [r for r in joint_refit_starts(starts, sources, links) if r.ok]
    if not refits:
        return []
    best = sources[0][1]
    own = score([best])[0]
    held = np.array([reason is not None for reason in best.joint_reason])
    threshold = turn_threshold(len(best.frames) - 1, starts.noise)
    chosen = []
    for cost, start in screened(refits):
        turned = held & np.array([reason is None for reason in start[1].init.joint_reason])
        if cost + threshold * turned[1:].sum() >= own * (1.0 - SAME_COST):
            continue
        if all(abs(cost - other) > SAME_COST * other for other, _ in chosen):
            chosen.append((cost, start))
        if len(chosen) == most:
            break
    return chosen


# Screened costs within this fraction of each other are one minimum.
SAME_COST = 1e-3


# The reflection of the camera frame through its image plane's directions: (x, y, z) -> (x, y, -z).
DEPTH_FLIP = np.diag([1.0, 1.0, -1.0])


def reversed_starts(starts, name: str, answer: Result) -> list[Result]:
    """Starts from the depth reversal of a finished fit (module docstring): the fit with the
    object reflected in every frame through the plane across its line of sight at its centroid
    (:func:`reflected`), once with its points reflected (the tracks it has none of triangulated)
    and once with every track triangulated again; and the closed-form starts from its links'
    rotations reflected through the reference camera's image plane, R -> D R D with D =
    DEPTH_FLIP (the turns about axes across the line of sight reversed, those about it kept),
    the rest solved again from the tracks. None is exact under perspective, and which one
    reaches the other basin differs: tree6 seed 12 only with the reflected points, chain3-2px
    seed 66 only with the points triangulated again (:func:`reversal_choices`).

    Every start has a point of every track its label lets it triangulate, as the closed-form
    starts do: a start's robust cost covers only the tracks it has a point of, and a fit has
    none of those it left out (outliers seed 10: the reflection of a fit that had left out 2
    tracks won at cost 3859 against 5789, RMSE 4.0 against 0.65 times the bound).

    starts: :class:`.initialize.MirrorStarts` of the sequence; name, answer: an adjusted Result
    and the name of its start
    returns: the starts (Result each); methods "depth reversal of <name>" and "closed-form,
    depth reversal of <name>"
    """
    rows = np.searchsorted(starts.frames, answer.frames)
    poses = answer.link_poses()[..., :3, :3]  # (F', L, 3, 3)
    ref = answer.frame_index(answer.reference_frame)
    rotation = np.full((len(starts.frames),) + poses.shape[1:], np.nan)
    rotation[rows] = DEPTH_FLIP @ poses @ np.swapaxes(poses[ref], -1, -2) @ DEPTH_FLIP
    method = f"depth reversal of {name}"
    return reflected_starts(starts, name, answer) + starts.from_rotations(rotation, method)


def reflected_starts(starts, name: str, answer: Result) -> list[Result]:
    """The first two starts of :func:`reversed_starts`: ``answer`` reflected (:func:`reflected`),
    once with its points reflected (the tracks it has none of triangulated) and once with every
    track triangulated again. starts: anything with the ``frames``, ``tree``, ``track_ids``,
    ``track_link``, ``fit_rays`` and ``noise`` of :class:`.initialize.SequenceRays`."""
    from .triangulate import triangulate_tracks

    rows = np.searchsorted(starts.frames, answer.frames)
    mirror = reflected(answer)
    mirror_poses = np.full((len(starts.frames), len(starts.tree), 4, 4), np.nan)
    mirror_poses[rows] = mirror.link_poses()
    xyz, _ = triangulate_tracks(starts.fit_rays, starts.track_link, mirror_poses)
    kept = xyz.copy()  # the reflection's own points where it has them
    index = {t: k for k, t in enumerate(starts.track_ids)}
    kept[[index[t] for t in mirror.point_tracks]] = mirror.points
    return [_start_from(starts, mirror, rows, points, f"depth reversal of {name}") for points in (kept, xyz)]


def _start_from(starts, result: Result, rows: np.ndarray, xyz: np.ndarray, method: str) -> Result:
    """A start (at median depth 1) with the joints and motion of ``result``, whose frames are
    ``rows`` (F',) of the sequence's, and the points xyz (P, 3) (NaN: none)."""
    from .initialize import fitted_start

    n_frames, n_links = len(starts.frames), len(starts.tree)
    solved = np.zeros(n_frames, bool)
    solved[rows] = True
    rot, trans = np.full((n_frames, 3, 3), np.nan), np.full((n_frames, 3), np.nan)
    angles = np.full((n_frames, n_links), np.nan)
    rot[rows], trans[rows], angles[rows] = result.base_rotation, result.base_translation, result.angles
    return fitted_start(starts.tree, result.reference_frame, starts.frames, solved, starts.track_ids,
                        starts.track_link, rot, trans, angles, result.joint_axis, result.joint_point, xyz,
                        np.isfinite(xyz).all(axis=1), result.joint_reason,
                        {"method": method, "per_link_noise_px": starts.noise})


def reflected(result: Result) -> Result:
    """``result`` with the object in every frame reflected through the plane across its line
    of sight at its centroid, X -> H_f (X - c_f) + c_f (H_f = I - 2 v v^T, v the direction of
    the centroid c_f of its points in frame f), as a start (no uncertainties).

    Under weak perspective that is the object's other image. In reference coordinates it is the
    reflection W of the reference frame's (points, joint points, axes H n with the angles
    negated: the reflection of a turn is the opposite turn about the reflected axis), and each
    base pose becomes W_f G_f W^-1, which keeps the reference pose the identity.
    """
    links = np.asarray(result.point_links, dtype=np.int64)
    poses = result.link_poses()[:, links]  # (F, P, 4, 4)
    xyz = np.einsum("fpij,pj->fpi", poses[..., :3, :3], result.points) + poses[..., :3, 3]
    centre = xyz.mean(axis=1)  # (F, 3)
    view = centre / np.linalg.norm(centre, axis=1, keepdims=True)
    flip = np.eye(3) - 2.0 * view[:, :, None] * view[:, None, :]  # (F, 3, 3)
    ref = result.frame_index(result.reference_frame)
    h, c = flip[ref], centre[ref]

    def in_ref(x):
        return (x - c) @ h + c  # h is symmetric

    rot = flip @ result.base_rotation @ h
    trans = np.einsum("fij,fj->fi", flip, result.base_rotation @ c + result.base_translation - centre) + centre - rot @ c
    return Result(result.tree, result.reference_frame, result.scale_gauge, result.joint_axis @ h,
                  in_ref(result.joint_point), result.frames, rot, trans, -result.angles, result.point_tracks,
                  result.point_links, in_ref(result.points), result.joint_reason)


def align_signs(result: Result, like: Result) -> None:
    """Flip, in place, every joint of ``result`` whose axis points against that of ``like``:
    (n, theta) and (-n, -theta) are one joint motion, and either is right."""
    flip = np.sum(np.nan_to_num(result.joint_axis * like.joint_axis), axis=1) < 0  # (L,)
    result.joint_axis = np.where(flip[:, None], -result.joint_axis, result.joint_axis)
    result.angles = np.where(flip[None, :], -result.angles, result.angles)


def reversal_choices(starts, name: str, answer: Result, screened) -> list:
    """The depth reversals (:func:`reversed_starts`) of ``answer`` (started as ``name``) to
    adjust in full: the two of lowest screened cost (screened: as :func:`refit_choices` takes
    it), whatever their cost against the answer's own. No reversal is exact under perspective,
    and the short adjustment ranks them poorly: tree6 seed 12, answer screened at 2415 and
    adjusted to 2447 (RMSE 21.6 times the bound), reversals screened at 3109 and 5948, adjusted
    to 3151 and 1887 (RMSE 14.6 and 1.00 times the bound).

    returns: [(cost, start), ...], [] where no reversal is usable
    """
    return screened([r for r in reversed_starts(starts, name, answer) if r.ok])[:2]
