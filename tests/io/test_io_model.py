"""model.json: round trips, any link order, and every error message."""

from __future__ import annotations

import json

import numpy as np
import pytest

from artsfm.errors import InputError
from artsfm.io import read_model, write_model
from artsfm.model import KinematicTree


def random_tree(rng, n_links: int) -> KinematicTree:
    """A random tree on links "l0".."l{n-1}", given to from_parent_names in shuffled order."""
    parents = [None] + [f"l{rng.integers(i)}" for i in range(1, n_links)]
    pairs = [(f"l{i}", parents[i]) for i in range(n_links)]
    return KinematicTree.from_parent_names([pairs[i] for i in rng.permutation(n_links)])


def message(excinfo) -> str:
    return str(excinfo.value)


@pytest.mark.parametrize("seed", range(5))
def test_round_trip(tmp_path, seed):
    tree = random_tree(np.random.default_rng(seed), n_links=1 + seed * 2)
    write_model(tmp_path / "model.json", tree)
    assert read_model(tmp_path / "model.json") == tree


def test_round_trip_keeps_any_parents_first_order(tmp_path):
    breadth_first = KinematicTree(("base", "a", "b", "a1", "b1"), (-1, 0, 0, 1, 2))
    write_model(tmp_path / "model.json", breadth_first)
    assert read_model(tmp_path / "model.json") == breadth_first


def test_spec_example_and_any_order(write_file):
    links = [{"name": "fore", "parent": "upper"}, {"name": "base"},
             {"name": "upper", "parent": "base", "joint": "revolute"}]
    tree = read_model(write_file("model.json", json.dumps({"links": links})))
    assert tree == KinematicTree.chain(["base", "upper", "fore"])


def model_file(write_file, links) -> str:
    return write_file("model.json", json.dumps({"links": links}))


@pytest.mark.parametrize(
    "links, where, what",
    [
        ([], "links", "is empty; needs at least the base link"),
        ([{"name": "base"}, {"parent": "base"}], "links[1]", "missing key 'name'"),
        ([{"name": "base"}, {"name": ""}], "links[1].name", "is empty; needs a link name"),
        ([{"name": "base"}, {"name": 3, "parent": "base"}], "links[1].name", "must be a string; got 3"),
        ([{"name": "base"}, "upper"], "links[1]", "must be an object (key: value pairs); got the string 'upper'"),
        ([{"name": "base"}, {"name": "a", "parent": "base"}, {"name": "a", "parent": "base"}], "links[2].name",
         "link 'a' is listed twice (also links[1])"),
        ([{"name": "base"}, {"name": "other"}], "links",
         "exactly one link must have no parent (the base); found 2: links[0] 'base', links[1] 'other'"),
        ([{"name": "a", "parent": "b"}, {"name": "b", "parent": "a"}], "links",
         "exactly one link must have no parent (the base); found 0: none"),
        ([{"name": "base"}, {"name": "a", "parent": "bsae"}], "links[1].parent",
         "link 'a' has parent 'bsae', which is not a link; the links are base, a"),
        ([{"name": "base"}, {"name": "a", "parent": "base"}, {"name": "b", "parent": "c"}, {"name": "c", "parent": "b"}],
         "links[2].parent", "links ['b', 'c'] form a cycle and are not connected to the base"),
        ([{"name": "base"}, {"name": "a", "parent": "a"}], "links[1].parent", "links ['a'] form a cycle"),
        ([{"name": "base"}, {"name": "a", "parent": "base", "joint": "prismatic"}], "links[1].joint",
         "joint type 'prismatic' is not supported; needs 'revolute'"),
    ],
)
def test_model_errors(write_file, links, where, what):
    path = model_file(write_file, links)
    with pytest.raises(InputError) as e:
        read_model(path)
    assert message(e).startswith(f"{path}: {where}: {what}")


@pytest.mark.parametrize(
    "text, what",
    [
        ('{"link": []}', "missing key 'links'"),
        ('{"links": {"name": "base"}}', "links: must be a list; got an object"),
        ("[]", "the top level must be an object (key: value pairs); got a list of 0 items"),
        ('{"links": [', "line 1 column 12: not valid JSON: Expecting value"),
    ],
)
def test_model_file_errors(write_file, text, what):
    path = write_file("model.json", text)
    with pytest.raises(InputError) as e:
        read_model(path)
    assert message(e) == f"{path}: {what}"
