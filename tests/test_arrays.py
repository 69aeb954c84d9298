"""gpskit._arrays: a dataclass of arrays as a tree under the keys its fields name, and back."""

from dataclasses import dataclass, field

import numpy as np
import pytest

from gpskit._arrays import from_tree, stored_as, to_tree


@dataclass
class Inner:
    a: np.ndarray
    n: int = 0


@dataclass
class Outer:
    step: int
    items: list[Inner] = field(metadata=stored_as("cond{}/inner"))
    scales: list[float | None] = field(default_factory=list, metadata=stored_as("scale{}"))
    note: Inner | None = None


def test_fields_go_under_their_keys_and_come_back():
    obj = Outer(3, [Inner(np.arange(2.0), 1), Inner(np.ones(3))], [None, 0.5])
    tree = to_tree(obj)
    assert sorted(tree) == ["cond0", "cond1", "scale1", "step"]
    assert tree["cond1"]["inner"]["n"] == 0 and tree["scale1"] == 0.5
    back = from_tree(Outer, tree)
    assert back.step == 3 and type(back.step) is int and back.note is None and back.scales == [None, 0.5]
    assert [i.n for i in back.items] == [1, 0] and np.array_equal(back.items[1].a, np.ones(3))


def test_the_lists_load_as_long_as_the_longest():
    back = from_tree(Outer, to_tree(Outer(0, [Inner(np.zeros(1))] * 3)))
    assert len(back.items) == 3 and back.scales == [None, None, None]


def test_a_missing_required_entry_is_named():
    tree = to_tree(Outer(0, [Inner(np.zeros(1))] * 2, [1.0, 2.0]))
    with pytest.raises(KeyError, match="Outer: step"):
        from_tree(Outer, {k: v for k, v in tree.items() if k != "step"})
    with pytest.raises(KeyError, match="Outer: cond1/inner"):
        from_tree(Outer, {k: v for k, v in tree.items() if k != "cond1"})
    with pytest.raises(KeyError, match="Inner: a"):
        from_tree(Inner, {"n": np.array(1)})
