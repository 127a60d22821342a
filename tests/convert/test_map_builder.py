"""MapBuilder's bulk link methods keep the order of the calls, mixed with the single-link ones."""

from __future__ import annotations

import numpy as np
from smartpretrain.convert.map_builder import MapBuilder
from smartpretrain.schema import EdgeType, PolylineType


def _builder() -> MapBuilder:
    builder = MapBuilder()
    builder.extend(np.zeros((4, 3)), [1, 1, 1, 1], PolylineType.LANE_CENTERLINE, np.arange(4))
    return builder


def test_typed_and_external_links_keep_call_order() -> None:
    builder = _builder()
    builder.link(0, EdgeType.SUCCESSOR, 1)
    builder.link_typed(np.array([1, 2]), np.array([EdgeType.PREDECESSOR, EdgeType.LEFT_NEIGHBOR]), np.array([0, 3]))
    builder.link_external(3, EdgeType.SUCCESSOR, 77)
    builder.link_external_many(np.array([0, 1]), np.array([EdgeType.PREDECESSOR, EdgeType.RIGHT_BOUNDARY]),
                               np.array([5, 6]))
    builder.link_external(2, EdgeType.CONTROLS, 8)
    builder.link_external_many(np.zeros(0), np.zeros(0), np.zeros(0))
    out = builder.build(np.zeros(3), 1.0, 0.05)
    assert out["edge_index"].tolist() == [[0, 1], [1, 0], [2, 3]]
    assert out["edge_type"].tolist() == [EdgeType.SUCCESSOR, EdgeType.PREDECESSOR, EdgeType.LEFT_NEIGHBOR]
    assert out["external_edge_src"].tolist() == [3, 0, 1, 2]
    assert out["external_edge_target_id"].tolist() == [77, 5, 6, 8]
    assert out["external_edge_type"].tolist() == [EdgeType.SUCCESSOR, EdgeType.PREDECESSOR,
                                                  EdgeType.RIGHT_BOUNDARY, EdgeType.CONTROLS]
    assert out["external_edge_src"].dtype == np.int32 and out["external_edge_target_id"].dtype == np.int64


def test_no_links() -> None:
    out = _builder().build(np.zeros(3), 1.0, 0.05)
    assert out["edge_index"].shape == (0, 2) and out["external_edge_src"].shape == (0,)
