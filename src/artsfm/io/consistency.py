"""Checks across files: do the link labels of the observations match the model?"""

from __future__ import annotations

from ..errors import InputError
from ..model import KinematicTree
from ..observations import Observations


def check_observations_against_model(
    obs: Observations, tree: KinematicTree, obs_source, model_source
) -> list[str]:
    """Check that every link label in ``obs`` names a link of ``tree``.

    Returns the ids of the tracks without a label: with a model they are simply unknown, and the
    caller may ignore them. Raises InputError (naming ``obs_source`` and the track) for the first
    track labelled with a link that ``model_source`` does not have.
    """
    known = set(tree.names)
    for track, link in zip(obs.track_ids, obs.track_links):
        if link is not None and link not in known:
            raise InputError(
                str(obs_source), f"track '{track}'",
                f"link '{link}' is not a link of the model {model_source}; "
                f"its links are {', '.join(tree.names)}",
            )
    return [track for track, link in zip(obs.track_ids, obs.track_links) if link is None]
