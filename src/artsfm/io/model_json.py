"""model.json: the links of the object and how they are joined (formats spec, version 1).

``{"links": [{"name": "base"}, {"name": "upper", "parent": "base", "joint": "revolute"}, ...]}``:
exactly one link without a parent (the base); ``joint`` defaults to ``"revolute"``, the only type.
"""

from __future__ import annotations

from ..model import KinematicTree, ModelError
from ._common import Value, json_text, parse_json, read_text
from .atomic import write_text_atomic

SUPPORTED_JOINTS = ("revolute",)


def read_model(path) -> KinematicTree:
    """Read model.json into a KinematicTree (links reordered parents first, the base first).

    Raises InputError naming the file, the key (e.g. ``links[2].parent``) and the problem.
    """
    source = str(path)
    doc = Value(parse_json(read_text(path), source), source)
    links = doc["links"].items()
    for link in links:
        joint = link.get("joint")
        if joint is not None and joint.string() not in SUPPORTED_JOINTS:
            raise joint.error(f"joint type '{joint.data}' is not supported; needs 'revolute'")
    return tree_from_links(doc["links"], [(link_name(v), link_parent(v)) for v in links])


def write_model(path, tree: KinematicTree) -> None:
    """Write ``tree`` as model.json, base first and parents before children."""
    links = [{"name": tree.names[0]}] + [
        {"name": tree.names[i], "parent": tree.parent_name(i), "joint": "revolute"} for i in tree.joints
    ]
    write_text_atomic(path, json_text({"links": links}))


def link_name(link: Value) -> str:
    """The non-empty ``name`` of a link object."""
    name = link["name"].string()
    if not name:
        raise link["name"].error("is empty; needs a link name")
    return name


def link_parent(link: Value) -> str | None:
    """The ``parent`` of a link object; None (the base) when absent or null."""
    parent = link.get("parent")
    return None if parent is None else parent.string()


def tree_from_links(links: Value, pairs: list[tuple[str, str | None]]) -> KinematicTree:
    """The tree of the (name, parent) pairs read from the list ``links``; errors name the element.

    links: the list the pairs came from, in the same order, used for the key paths of errors.
    The links keep their order if it is parents first (base first); else they are reordered.
    """
    items = links.items()
    if not pairs:
        raise links.error("is empty; needs at least the base link")
    first_index: dict[str, int] = {}
    for i, (name, _) in enumerate(pairs):
        if name in first_index:
            raise items[i]["name"].error(f"link '{name}' is listed twice (also links[{first_index[name]}])")
        first_index[name] = i
    roots = [i for i, (_, parent) in enumerate(pairs) if parent is None]
    if len(roots) != 1:
        found = ", ".join(f"links[{i}] '{pairs[i][0]}'" for i in roots) or "none"
        raise links.error(f"exactly one link must have no parent (the base); found {len(roots)}: {found}")
    for i, (name, parent) in enumerate(pairs):
        if parent is not None and parent not in first_index:
            raise items[i]["parent"].error(
                f"link '{name}' has parent '{parent}', which is not a link; the links are "
                f"{', '.join(first_index)}"
            )
    try:
        tree = KinematicTree.from_parent_names(pairs)
    except ModelError as e:  # a cycle: the checks above leave nothing else
        detached = _first_detached(pairs)
        raise (links if detached is None else items[detached]["parent"]).error(str(e)) from None
    in_order = _in_given_order(pairs)
    return tree if in_order is None else in_order


def _in_given_order(pairs: list[tuple[str, str | None]]) -> KinematicTree | None:
    """The tree in the order of ``pairs`` if that is already base first and parents first, else None.

    Keeping that order makes write/read round trips exact for every tree, not only for trees in
    the depth-first order of KinematicTree.from_parent_names.
    """
    (base, root_parent), *rest = pairs
    if root_parent is not None:
        return None
    index, parents = {base: 0}, [-1]
    for name, parent in rest:
        if parent not in index:
            return None
        parents.append(index[parent])
        index[name] = len(index)
    return KinematicTree(tuple(index), tuple(parents))


def _first_detached(pairs: list[tuple[str, str | None]]) -> int | None:
    """Index of the first link whose chain of parents never reaches the base (it is in a cycle)."""
    parent_of = dict(pairs)
    for i, (name, _) in enumerate(pairs):
        seen = set()
        while name is not None and name not in seen:
            seen.add(name)
            name = parent_of[name]
        if name is not None:
            return i
    return None
