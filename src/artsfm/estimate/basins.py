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
