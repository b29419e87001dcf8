import numpy as np
import pytest

from agents.core.graphs import (
    GraphError,
    check_graph,
    complete,
    cycle,
    from_edges,
    is_symmetric,
    is_weakly_connected,
    neighbor_table,
    range_limited,
)


def test_builders() -> None:
    assert complete(4).sum() == 12 and not complete(4).diagonal().any()
    assert cycle(5).sum() == 10 and is_symmetric(cycle(5))
    d = cycle(4, directed=True)
    assert d.sum() == 4 and not is_symmetric(d) and is_weakly_connected(d)
    a = range_limited(np.array([[0, 0], [1, 0], [3, 0]]), 1.5)
    assert a[0, 1] and a[1, 0] and not a[1, 2] and not a[0, 2]


def test_edge_list_errors_name_the_edge() -> None:
    with pytest.raises(GraphError, match=r"edge #1 \(0, 7\) names robot 7"):
        from_edges(3, [(0, 1), (0, 7)])
    with pytest.raises(GraphError, match="self-loop"):
        from_edges(3, [(1, 1)])


def test_checks_explain_the_problem() -> None:
    with pytest.raises(GraphError, match="robot 0 observes robot 1 but not the reverse"):
        check_graph(from_edges(3, [(0, 1), (1, 2), (2, 1)], symmetric=False))
    with pytest.raises(GraphError, match=r"not weakly connected: 2 separate groups \{0, 1\}; \{2, 3\}"):
        check_graph(from_edges(4, [(0, 1), (2, 3)]))
    check_graph(complete(4))
    check_graph(cycle(4, directed=True), require_symmetric=False)


def test_neighbor_table_pads_invalid_slots() -> None:
    idx, valid = neighbor_table(from_edges(3, [(0, 1), (0, 2)]))
    assert idx.shape == (3, 2)
    assert list(idx[0]) == [1, 2] and valid[0].all()
    assert valid[1].tolist() == [True, False] and idx[1, 0] == 0
