"""Rigid motion of a small object over many frames by affine factorization (Tomasi-Kanade).

A link seen from afar spans a narrow field of view: its two-view essential matrices are close
to the bas-relief ambiguity and err by degrees, while under weak perspective the image tracks
of all frames form a rank-4 matrix whose factors hold every frame's rotation at once. The
factorization fills missing observations by iterated rank-4 projection, the metric upgrade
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
# fill's convergence, not noise.
MIN_SIGMA = 1e-5


@dataclass(frozen=True)
class AffineMotion:
    """One of the two weak-perspective reconstructions of a rigid object.

    cam_from_object: (F, 4, 4) per frame (NaN rows where the frame has too few tracks);
    points: (P, 3) object coordinates (centroid at the origin; NaN where a track is unused);
    residual: RMS of the affine fit, normalized units
    """

    cam_from_object: np.ndarray
    points: np.ndarray
    residual: float


def _low_rank_fill(w, seen, rank: int = 4, iterations: int = 5000, tol: float = 1e-12):
    """Rank-``rank`` fit of w (m, n) observed where ``seen`` (m, n): (M (m, rank), S (rank, n)).

    Missing entries are filled by the last fit and the fit repeated (hard impute) until the
    filled values move by less than ``tol`` relative to the data.
    """
    filled = np.where(seen, w, 0.0)
    filled = np.where(seen, w, np.sum(filled, axis=1, keepdims=True) / np.maximum(seen.sum(axis=1, keepdims=True), 1))
    size = float(np.sum(w[seen] ** 2)) + 1e-300
    for _ in range(iterations):
        u, s, vt = np.linalg.svd(filled, full_matrices=False)
        approx = (u[:, :rank] * s[:rank]) @ vt[:rank]
        change = float(np.sum((approx - filled)[~seen] ** 2))
        filled = np.where(seen, w, approx)
        if change <= tol * size:
            break
    return u[:, :rank] * s[:rank], vt[:rank]


def _affine_form(m, s):
    """Rewrite the factors so that the last row of the shape is all ones (translation column)."""
    c = np.linalg.lstsq(s.T, np.ones(s.shape[1]), rcond=None)[0]  # c @ s ~ 1
    basis = np.linalg.svd(c[None, :])[2][1:]  # (3, 4) rows across c
    h = np.vstack([basis, c])
    return m @ np.linalg.inv(h), h @ s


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
    w = np.nan_to_num(np.concatenate([xy[..., 0], xy[..., 1]], axis=0))  # (2F, P)
    inlier = seen.copy()
    step = max(1, int(np.ceil(REMOVE_FRACTION * seen.sum())))
    for _ in range(rounds):
        m, s = _affine_form(*_low_rank_fill(w, np.concatenate([inlier, inlier], axis=0)))
        fit = m @ s - w
        error = np.where(inlier, np.hypot(fit[:len(xy)], fit[len(xy):]), 0.0)  # (F, P)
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
    return m, s, inlier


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
    """
    n_frames, n_tracks = seen.shape
    rng = np.random.default_rng(seed)
    pairs = [(a, b) for a in range(n_frames) for b in range(a + 1, n_frames)
             if np.sum(seen[a] & seen[b]) >= 2 * PAIR_BASIS]
    if not pairs:
        return seen.copy()
    pairs = [pairs[k] for k in rng.choice(len(pairs), min(n_pairs, len(pairs)), replace=False)]
    best, best_count = seen.copy(), -1
    for a, b in pairs:
        inlier = _pair_inliers(xy, seen, a, b, threshold, n_subsets, rng)
        count = int(inlier.sum())
        if count > best_count:
            best, best_count = inlier, count
    return best


PAIR_BASIS = 5  # (1, x_a, y_a, x_b, y_b): a minimal set has five tracks


def _pair_inliers(xy, seen, a, b, threshold, n_subsets, rng):
    """(F, P) inliers of the hypothesis that frames a, b span the row space (see above)."""
    n_frames, n_tracks = seen.shape
    common = seen[a] & seen[b]
    basis = np.column_stack([np.ones(n_tracks), xy[a], xy[b]])  # (P, 5)
    inlier = np.zeros((n_frames, n_tracks), bool)
    for f in range(n_frames):
        if f in (a, b):
            continue
        use = np.nonzero(common & seen[f])[0]
        if len(use) < PAIR_BASIS + 2:
            continue
        subsets = np.array([rng.choice(use, PAIR_BASIS, replace=False) for _ in range(n_subsets)])  # (K, 5)
        lhs = basis[subsets]  # (K, 5, 5)
        rhs = xy[f, subsets]  # (K, 5, 2)
        with np.errstate(all="ignore"):
            try:
                c = np.linalg.solve(lhs + 1e-12 * np.eye(PAIR_BASIS), rhs)  # (K, 5, 2)
            except np.linalg.LinAlgError:
                continue
            error = np.linalg.norm(np.einsum("pi,kij->kpj", basis[use], c) - xy[f, use][None], axis=-1)  # (K, n)
        median = np.where(np.isfinite(error).all(axis=1), np.median(error, axis=1), np.inf)
        k = int(np.argmin(median))
        good = error[k] < threshold
        if good.sum() >= PAIR_BASIS + 2:  # refit on the consensus, then judge again
            c = np.linalg.lstsq(basis[use[good]], xy[f, use[good]], rcond=None)[0]
            good = np.linalg.norm(basis[use] @ c - xy[f, use], axis=-1) < threshold
        inlier[f, use[good]] = True
    others = np.sum(seen, axis=0) - seen[a] - seen[b]
    votes = inlier.sum(axis=0)
    track_ok = votes > 0.5 * np.maximum(others, 1)
    inlier[a] = seen[a] & track_ok
    inlier[b] = seen[b] & track_ok
    inlier |= seen & ~common[None, :]  # tracks the pair does not see are not judged
    return inlier


def affine_motions(xy, ref: int) -> tuple[AffineMotion, AffineMotion] | None:
    """The two weak-perspective reconstructions of one rigid object, or None if too little data.

    xy: (F, P, 2) normalized image coordinates, NaN where unobserved; ref: a frame row that
    must be among the solved ones. Frames with fewer than MIN_TRACKS of the used tracks, and
    tracks seen in fewer than MIN_FRAMES frames, are left out (NaN).
    """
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
        centre = shape.mean(axis=0)
        # x ~ scale (R X)_xy + a, with X about its centroid: the centroid at depth 1/scale
        lateral = trans / scale[:, None] + np.einsum("fij,j->fi", rot[:, :2], centre)
        t = np.column_stack([lateral, 1.0 / scale])
        poses = np.full((len(xy), 4, 4), np.nan)
        poses[use_frames] = se3.make(rot, t)
        points = np.full((xy.shape[1], 3), np.nan)
        points[use_tracks] = shape - centre
        out.append(AffineMotion(poses, points, residual))
    return out[0], out[1]
