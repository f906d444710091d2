"""Rigid motion of a small object over many frames by affine factorization (Tomasi-Kanade).

A link seen from afar spans a narrow field of view: its two-view essential matrices are close
to the bas-relief ambiguity and err by degrees, while under weak perspective the image tracks
of all frames form a rank-4 matrix whose factors hold every frame's rotation at once. The
factorization fits the affine factors to the observed entries only (variable projection where
observations are missing), the metric upgrade
finds the rotations, and they come in the two mirror-image solutions (Necker reversal) that
weak perspective cannot tell apart; the caller decides between them under full perspective.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import se3
from .robust import RAYLEIGH_MEDIAN

MIN_FRAMES = 3
MIN_TRACKS = 4
# An observation farther than this many noise sigmas from the affine fit is left out of it.
OUTLIER_SIGMAS = 4.0
REMOVE_FRACTION = 0.02
# Noise floor, normalized units (~0.01 px at 800 px focal length): below it residuals are the
# fit's convergence, not noise.
MIN_SIGMA = 1e-5


@dataclass(frozen=True)
class AffineMotion:
    """One of the two weak-perspective reconstructions of a rigid object.

    cam_from_object: (F, 4, 4) per frame (NaN rows where the frame has too few tracks);
    points: (P, 3) object coordinates (median at the origin; NaN where a track is unused);
    residual: RMS of the affine fit, normalized units
    """

    cam_from_object: np.ndarray
    points: np.ndarray
    residual: float


def _fit_rows(w, seen, s):
    """Least-squares rows M (c, m, 4) of w (c, m, n) ~ M S observed where ``seen`` (m, n) (the
    c coordinates of a frame share its mask), for the shape S (4, n) fixed: every row is its
    own 4x4 system. Also returns the systems' inverses (m, 4, 4) for the step over the shape."""
    n = s.shape[1]
    a = (seen @ (s[:, None, :] * s[None, :, :]).reshape(16, n).T).reshape(-1, 4, 4)  # (m, 4, 4)
    # a ridge far below the data's scale: a frame of exactly coplanar tracks stays solvable
    a += (1e-12 * np.trace(a, axis1=1, axis2=2) + 1e-300)[:, None, None] * np.eye(4)
    inverse = np.linalg.inv(a)
    rows = np.einsum("iab,cib->cia", inverse, w @ s.T)  # w is zero where unseen
    return rows, inverse


def _orthonormal_shape(shape3):
    """The same affine shape (3, n) as rows of zero mean and orthonormal: the fit does not
    change (the rows absorb any affine map of the shape) and the next step is well scaled."""
    centred = shape3 - shape3.mean(axis=1, keepdims=True)
    return np.linalg.qr(centred.T)[0].T


def _affine_fit(w, seen, shape3=None, iterations: int = 200, tolerance: float = 1e-8):
    """Affine factors of w (c, m, n) observed where ``seen`` (m, n) (c coordinates, e.g. x and
    y, of m frames sharing each frame's mask; every frame with at least 4 tracks): M (c, m, 4),
    S (4, n) with the last row of S all ones, minimizing the squared error over the observed
    entries.

    Complete data: the centroid of each row and a rank-3 SVD (Tomasi-Kanade), exact. With
    missing entries, variable projection (:func:`_variable_projection`) from two starts, the
    SVD of the data filled by each row's mean and a random shape (seeded: the same data give
    the same fit), the better kept: from the SVD start alone it stalled in a wrong basin in
    1 of 120 exact problems with 30-50% missing, from a random one in none. ``shape3`` (3, n)
    is the only start where given (the previous fit, when only a few observations have left
    it).
    """
    c, m, n = w.shape
    w = np.where(seen, w, 0.0)
    if seen.all():
        flat = w.reshape(c * m, n)
        centre = flat.mean(axis=1, keepdims=True)
        u, sv, vt = np.linalg.svd(flat - centre, full_matrices=False)
        return np.column_stack([u[:, :3] * sv[:3], centre]).reshape(c, m, 4), np.vstack([vt[:3], np.ones(n)])
    if shape3 is not None:
        return _variable_projection(w, seen, shape3, iterations, tolerance)[:2]
    centre = np.sum(w, axis=2, keepdims=True) / np.maximum(seen.sum(axis=1), 1)[:, None]
    filled = np.where(seen, w, centre) - centre
    starts = [np.linalg.svd(filled.reshape(c * m, n), full_matrices=False)[2][:3],
              np.random.default_rng(0).normal(size=(3, n))]
    fits = [_variable_projection(w, seen, start, iterations, tolerance) for start in starts]
    return min(fits, key=lambda fit: fit[2])[:2]


def _variable_projection(w, seen, shape3, iterations: int, tolerance: float):
    """Affine factors (rows (c, m, 4), shape (4, n)) and their squared error, from the start
    ``shape3`` (3, n), of w (c, m, n) (zero where unseen) observed where ``seen`` (m, n).

    The rows are eliminated exactly for the current shape (each its own 4x4 system), and
    Levenberg-Marquardt steps the shape with the reduced normal equations (the Schur
    complement of the rows: "damped Wiberg", which unlike alternation or iterated imputation
    converges quadratically). Stops when a step lowers the squared error by less than
    ``tolerance`` times its mean per entry (the factors then sit within ~sqrt(tolerance)
    standard deviations of the minimum), or after ``iterations``.
    """
    c, m, n = w.shape
    seen_f = seen.astype(np.float64)
    size = float(np.sum(w ** 2)) + 1e-300

    def evaluate(shape3):
        s = np.vstack([_orthonormal_shape(shape3), np.ones(n)])
        rows, inverse = _fit_rows(w, seen_f, s)
        error = seen_f * (rows @ s - w)  # (c, m, n)
        return s, rows, inverse, error, float(np.sum(error ** 2))

    s, rows, inverse, error, cost = evaluate(shape3)
    n_observed = c * max(int(seen.sum()), 1)
    damping = 1e-4
    eye = np.eye(3 * n)
    diagonal = np.arange(n)
    for _ in range(iterations):
        if cost <= 1e-28 * size:
            break
        # reduced Gauss-Newton matrix over the shape's first three rows (3n): the shape's own
        # block minus what the eliminated rows explain, J_S^T J_M (J_M^T J_M)^-1 J_M^T J_S
        m3 = rows[..., :3]
        mm = np.einsum("kic,kid->icd", m3, m3).reshape(m, 9)
        masked = s * seen_f[:, None, :]  # (m, 4, n)
        q = np.swapaxes(masked, 1, 2) @ (inverse @ masked)  # (m, n, n)
        h = -(q.reshape(m, n * n).T @ mm).reshape(n, n, 3, 3).transpose(0, 2, 1, 3).reshape(3 * n, 3 * n)
        h.reshape(n, 3, n, 3)[diagonal, :, diagonal, :] += (seen_f.T @ mm).reshape(n, 3, 3)
        g = np.einsum("kij,kic->jc", error, m3).ravel()  # the rows' own gradient is zero
        scale = np.trace(h) / (3 * n) + 1e-300
        while True:
            try:
                trial = evaluate(s[:3] + np.linalg.solve(h + damping * scale * eye, -g).reshape(n, 3).T)
            except np.linalg.LinAlgError:
                trial = None
            if trial is not None and trial[4] < cost:
                break
            damping *= 4.0
            if damping > 1e8:  # no step lowers the error: converged to rounding
                return rows, s, cost
        decrease = cost - trial[4]
        s, rows, inverse, error, cost = trial
        damping = max(damping / 3.0, 1e-12)
        if decrease <= tolerance * cost / n_observed:
            break
    return rows, s, cost


def _metric_upgrade(rows_x, rows_y, ref: int):
    """Q (3, 3) with the frames' rows times Q orthogonal and of equal length (scaled orthography).

    rows_x, rows_y: (F, 3). Solves the symmetric L = Q Q^T linearly, scale fixed by the
    reference frame's row length 1, then the nearest positive semidefinite L.
    """
    iu = np.triu_indices(3)
    weight = np.where(iu[0] == iu[1], 1.0, 2.0)

    def coef(a, b):  # a L b^T as a linear function of the 6 entries of L
        return (0.5 * (a[:, :, None] * b[:, None, :] + b[:, :, None] * a[:, None, :]))[:, iu[0], iu[1]] * weight

    rows = np.vstack([coef(rows_x, rows_x) - coef(rows_y, rows_y), coef(rows_x, rows_y), coef(rows_x[[ref]], rows_x[[ref]])])
    rhs = np.zeros(len(rows))
    rhs[-1] = 1.0
    rows[-1] *= len(rows_x)  # the gauge equation holds, the others fit in least squares
    rhs[-1] *= len(rows_x)
    l6 = np.linalg.lstsq(rows, rhs, rcond=None)[0]
    l = np.zeros((3, 3))
    l[iu] = l6
    l = l + np.triu(l, 1).T
    vals, vecs = np.linalg.eigh(l)
    vals = np.maximum(vals, 1e-6 * max(vals.max(), 1e-12))
    return vecs * np.sqrt(vals)


def _rotations(rows_x, rows_y, q):
    """(F, 3, 3) rotations with first rows along rows_x Q, rows_y Q; (F,) scales."""
    a, b = rows_x @ q, rows_y @ q
    scale = 0.5 * (np.linalg.norm(a, axis=1) + np.linalg.norm(b, axis=1))
    r1 = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b - np.sum(b * r1, axis=1, keepdims=True) * r1
    r2 = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.stack([r1, r2, np.cross(r1, r2)], axis=1), scale


def _robust_factors(xy, seen, rounds: int = 40):
    """Affine factors of xy (F, P, 2) observed where ``seen`` (F, P), refitted without the
    observations beyond OUTLIER_SIGMAS of the noise the others show (wrong pixels, a wrongly
    labelled track): M (2F, 4), S (4, P) and the inlier mask (F, P).

    A least-squares fit is pulled by gross outliers and then shows good observations off it
    too, so each round leaves out only the worst REMOVE_FRACTION of the observations beyond
    the limit and refits, until none is beyond it.
    """
    w = np.nan_to_num(np.moveaxis(xy, -1, 0))  # (2, F, P)
    inlier = seen.copy()
    step = max(1, int(np.ceil(REMOVE_FRACTION * seen.sum())))
    shape3 = None
    for _ in range(rounds):
        m, s = _affine_fit(w, inlier, shape3)
        shape3 = s[:3]  # a few observations fewer: the last fit is next to the new one
        fit = m @ s - w
        error = np.where(inlier, np.hypot(fit[0], fit[1]), 0.0)  # (F, P)
        sigma = np.median(error[inlier]) / RAYLEIGH_MEDIAN
        beyond = error > OUTLIER_SIGMAS * max(sigma, MIN_SIGMA)
        if not beyond.any():
            break
        worst = np.argsort(np.where(beyond, error, -1.0), axis=None)[::-1][:min(step, int(beyond.sum()))]
        keep = inlier.copy()
        keep.flat[worst] = False
        if (keep.sum(axis=0) < MIN_FRAMES).any() or (keep.sum(axis=1) < MIN_TRACKS).any():
            break
        inlier = keep
    return m.reshape(-1, 4), s, inlier


def consensus_inliers(xy, seen, threshold: float, n_pairs: int = 30, n_subsets: int = 40, seed: int = 0):
    """(F, P) bool: the observations consistent with one rigid object under weak perspective,
    found by random sampling so that gross outliers (wrong pixels, tracks of another object)
    cannot pull the estimate.

    Two views span the row space of the affine factorization: every frame's image coordinates
    are, for all tracks, one linear combination of (1, x, y) of two frames. A hypothesis is a
    pair of frames; each other frame's combination is fitted by least median of squares over
    random minimal sets of its tracks, and the pair whose combinations explain the most
    observations within ``threshold`` (normalized units) wins. An observation of the pair's own
    frames counts as an inlier where its track is an inlier in most other frames.

    First a cheap test: where the least-squares affine fit of all observations leaves at most
    CLEAN_FRACTION of them beyond both ``threshold`` and OUTLIER_SIGMAS of the noise the
    others show, there is nothing gross for the sampling to find (gross outliers, hundreds of
    pixels off, and a wrongly labelled track stay far from any fit they pull), and the fit's
    judgement is returned.
    """
    clean = _clean_fit(xy, seen, threshold)
    if clean is not None:
        return clean
    n_frames, n_tracks = seen.shape
    rng = np.random.default_rng(seed)
    shared = seen.astype(np.float64) @ seen.T.astype(np.float64)  # (F, F) tracks two frames share
    pairs = np.argwhere(np.triu(shared >= 2 * PAIR_BASIS, 1))  # (a, b), a < b, row by row
    if not len(pairs):
        return seen.copy()
    pairs = pairs[rng.choice(len(pairs), min(n_pairs, len(pairs)), replace=False)]
    best, best_count = seen.copy(), -1
    for a, b in pairs:
        inlier = _pair_inliers(xy, seen, a, b, threshold, n_subsets, rng)
        count = int(inlier.sum())
        if count > best_count:
            best, best_count = inlier, count
    return best


PAIR_BASIS = 5  # (1, x_a, y_a, x_b, y_b): a minimal set has five tracks
# At most this fraction of a link's observations far from its affine fit: no gross outliers.
CLEAN_FRACTION = 0.005


def _clean_fit(xy, seen, threshold):
    """(F, P) the observations within the limits of :func:`consensus_inliers`' cheap test, or
    None where the test fails (or the fit lacks data: frames and tracks too sparse for
    :func:`affine_motions` are never judged by it)."""
    use_tracks = seen.sum(axis=0) >= MIN_FRAMES
    use_frames = seen[:, use_tracks].sum(axis=1) >= MIN_TRACKS
    judged = seen & use_frames[:, None] & use_tracks[None, :]
    if use_frames.sum() < MIN_FRAMES or use_tracks.sum() < MIN_TRACKS or judged.sum() < 0.5 * seen.sum():
        return None
    sub = np.ix_(use_frames, use_tracks)
    w = np.nan_to_num(np.moveaxis(xy[sub], -1, 0))  # (2, F', P')
    m, s = _affine_fit(w, seen[sub])
    fit = m @ s - w
    error = np.where(seen[sub], np.hypot(fit[0], fit[1]), 0.0)
    sigma = np.median(error[seen[sub]]) / RAYLEIGH_MEDIAN
    far = error > max(threshold, OUTLIER_SIGMAS * max(sigma, MIN_SIGMA))
    if far.sum() > CLEAN_FRACTION * seen[sub].sum():
        return None
    out = seen.copy()
    out[sub] &= ~far
    return out


def _pair_inliers(xy, seen, a, b, threshold, n_subsets, rng):
    """(F, P) inliers of the hypothesis that frames a, b span the row space (see above).

    All frames at once: each draws ``n_subsets`` minimal sets of five of the tracks it shares
    with the pair (random keys, the five smallest), solves them as one (F, K, 5, 5) batch and
    keeps the combination of least median error over those tracks.
    """
    n_frames, n_tracks = seen.shape
    common = seen[a] & seen[b]
    basis = np.nan_to_num(np.column_stack([np.ones(n_tracks), xy[a], xy[b]]))  # (P, 5)
    target = np.nan_to_num(xy)  # (F, P, 2)
    usable = common[None, :] & seen
    usable[[a, b]] = False
    count = usable.sum(axis=1)
    usable &= (count >= PAIR_BASIS + 2)[:, None]
    frames = np.nonzero(usable.any(axis=1))[0]
    inlier = np.zeros((n_frames, n_tracks), bool)
    if len(frames):
        use, count = usable[frames], count[frames]  # (G, P), (G,)
        keys = np.where(use[:, None, :], rng.random((len(frames), n_subsets, n_tracks)), 2.0)
        subsets = np.argpartition(keys, PAIR_BASIS - 1, axis=-1)[..., :PAIR_BASIS]  # (G, K, 5)
        lhs = basis[subsets] + 1e-12 * np.eye(PAIR_BASIS)  # (G, K, 5, 5)
        rhs = target[frames[:, None, None], subsets]  # (G, K, 5, 2)
        with np.errstate(all="ignore"):
            c, solved = _batched_solve(lhs, rhs)
            error = np.linalg.norm(basis @ c - target[frames, None], axis=-1)  # (G, K, P)
        finite = np.where(use[:, None, :], np.isfinite(error), True).all(axis=-1)
        ordered = np.sort(np.where(use[:, None, :], error, np.inf), axis=-1)
        lo = np.take_along_axis(ordered, np.broadcast_to(((count - 1) // 2)[:, None, None], ordered.shape[:2] + (1,)), -1)
        hi = np.take_along_axis(ordered, np.broadcast_to((count // 2)[:, None, None], ordered.shape[:2] + (1,)), -1)
        median = np.where(finite, 0.5 * (lo + hi)[..., 0], np.inf)
        best = np.argmin(median, axis=1)
        good = use & (error[np.arange(len(frames)), best] < threshold)  # (G, P)
        # refit on the consensus, then judge again
        refit = good.sum(axis=1) >= PAIR_BASIS + 2
        if refit.any():
            g = good[refit]
            c = _batched_lstsq(np.where(g[..., None], basis, 0.0), np.where(g[..., None], target[frames[refit]], 0.0))
            again = np.linalg.norm(basis @ c - target[frames[refit]], axis=-1) < threshold  # (G', P)
            good[refit] = use[refit] & again
        good &= solved[:, None]
        inlier[frames] = good
    others = np.sum(seen, axis=0) - seen[a] - seen[b]
    votes = inlier.sum(axis=0)
    # a track no other frame sees has no vote either way: like those the pair does not see,
    # it is not judged (leaving it out would drop good two-frame tracks whenever the pair is
    # their two frames)
    track_ok = (votes > 0.5 * others) | (others == 0)
    inlier[a] = seen[a] & track_ok
    inlier[b] = seen[b] & track_ok
    inlier |= seen & ~common[None, :]  # tracks the pair does not see are not judged
    return inlier


def _batched_solve(lhs, rhs):
    """Solutions of the systems lhs (G, K, n, n) x = rhs (G, K, n, k) and (G,) whether all of a
    frame's K were solvable (a frame with a singular one is left out, as by its own solve)."""
    try:
        return np.linalg.solve(lhs, rhs), np.ones(len(lhs), bool)
    except np.linalg.LinAlgError:
        out = np.full(rhs.shape, np.nan)
        ok = np.zeros(len(lhs), bool)
        for g in range(len(lhs)):  # rare: find the frames at fault
            try:
                out[g], ok[g] = np.linalg.solve(lhs[g], rhs[g]), True
            except np.linalg.LinAlgError:
                pass
        return out, ok


def _batched_lstsq(a, b):
    """Minimum-norm least-squares solutions (G, n, k) of a (G, m, n) x = b (G, m, k), with the
    singular value cutoff of np.linalg.lstsq."""
    u, s, vt = np.linalg.svd(a, full_matrices=False)
    cutoff = np.finfo(np.float64).eps * max(a.shape[1:]) * s[:, :1]
    inverse = np.where(s > cutoff, 1.0 / np.where(s > cutoff, s, 1.0), 0.0)
    return np.swapaxes(vt, 1, 2) @ (inverse[..., None] * (np.swapaxes(u, 1, 2) @ b))


def affine_motions(xy, ref: int, rounds: int = 3) -> tuple[AffineMotion, AffineMotion] | None:
    """The two weak-perspective reconstructions of one rigid object, or None if too little data.

    xy: (F, P, 2) normalized image coordinates, NaN where unobserved; ref: a frame row that
    must be among the solved ones. Frames with fewer than MIN_TRACKS of the used tracks, and
    tracks seen in fewer than MIN_FRAMES frames, are left out (NaN).

    A track whose point lands beyond FAR_POINT times the object's median distance from its
    centre is left out and the object factorized again (at most ``rounds`` times): with
    little rotation a point's depth is barely held, and a track carrying bad observations
    (a few pixels off, within the outlier tests; or moving with another object) can take a
    depth a hundred times the object's size that explains them, pulling every rotation by
    tens of degrees.
    """
    for _ in range(rounds):
        pair = _affine_motions(xy, ref)
        if pair is None:
            return None
        points = pair[0].points
        distance = np.linalg.norm(points, axis=1)  # from the median centre
        used = np.isfinite(distance)
        far = used & (distance > FAR_POINT * np.median(distance[used]))
        # only where every frame it is seen in keeps enough tracks: a track followed over few
        # frames (a tracker's) has its depth barely held, and dropping it must not drop frames
        seen = np.isfinite(xy).all(axis=-1)
        kept = seen[:, used & ~far].sum(axis=1) >= MIN_TRACKS  # (F,)
        far &= (~seen | kept[:, None]).all(axis=0)
        if not far.any() or used.sum() - far.sum() < MIN_TRACKS:
            return pair
        xy = np.where(far[None, :, None], np.nan, xy)
    return _affine_motions(xy, ref)


# A point this many times the object's median distance from its centre is not the object's.
FAR_POINT = 10.0


def _affine_motions(xy, ref: int) -> tuple[AffineMotion, AffineMotion] | None:
    """:func:`affine_motions` without the test of far points."""
    seen = np.isfinite(xy).all(axis=-1)
    use_tracks = seen.sum(axis=0) >= MIN_FRAMES
    use_frames = seen[:, use_tracks].sum(axis=1) >= MIN_TRACKS
    if not use_frames[ref] or use_frames.sum() < MIN_FRAMES or use_tracks.sum() < MIN_TRACKS:
        return None
    sub = xy[np.ix_(use_frames, use_tracks)]
    m, s, inlier = _robust_factors(sub, seen[np.ix_(use_frames, use_tracks)])
    n = int(use_frames.sum())
    fit = np.stack([m[:n] @ s, m[n:] @ s], axis=-1) - sub
    residual = float(np.sqrt(np.mean(fit[inlier] ** 2)))
    rows_x, rows_y, trans = m[:n, :3], m[n:, :3], np.column_stack([m[:n, 3], m[n:, 3]])
    ref_row = int(np.sum(use_frames[:ref]))
    q = _metric_upgrade(rows_x, rows_y, ref_row)
    out = []
    for mirror in (np.eye(3), np.diag([1.0, 1.0, -1.0])):
        rot, scale = _rotations(rows_x, rows_y, q @ mirror)
        shape = np.linalg.solve(q @ mirror, s[:3]).T  # (P', 3)
        # x ~ scale (R X)_xy + a, with X about its centre: the centre at depth 1/scale. The
        # median, not the centroid: a track seen in few frames of little rotation can have its
        # depth stretched a hundredfold, and the centroid would follow it, putting every other
        # point behind the camera
        centre = np.median(shape, axis=0)
        lateral = trans / scale[:, None] + np.einsum("fij,j->fi", rot[:, :2], centre)
        t = np.column_stack([lateral, 1.0 / scale])
        poses = np.full((len(xy), 4, 4), np.nan)
        poses[use_frames] = se3.make(rot, t)
        points = np.full((xy.shape[1], 3), np.nan)
        points[use_tracks] = shape - centre
        out.append(AffineMotion(poses, points, residual))
    return out[0], out[1]
