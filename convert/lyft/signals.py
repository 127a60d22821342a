"""Traffic-light faces of the frames -> one signal column per controlled lane of the cropped map.

A lane is signal-controlled when its traffic controls name a traffic light or a light face; a face controls the
lanes that name it (l5kit's `get_tl_feature_for_lane`). At a step, a lane shows the state of its active faces
(`traffic_light_face_status` ACTIVE > 0, l5kit's `filter_tl_faces_by_status`), the strongest when several are (red,
then yellow, then green, as l5kit ranks them; of one colour a flashing light, then a circle, then an arrow),
UNKNOWN when none of its faces is active. The stop point is the lane's exit, the middle of its boundaries' last
vertices (road_network.proto: the line to cross is the exit boundary of the lane). Faces that no kept lane names
are dropped and counted.
"""

from __future__ import annotations

import numpy as np
from smartpretrain.convert.lyft.semantic_map import LyftMap
from smartpretrain.schema import SignalState

ACTIVE = 0  # column of traffic_light_face_status: ACTIVE, INACTIVE, UNKNOWN
_STRENGTH = {SignalState.STOP: 3, SignalState.ARROW_STOP: 3, SignalState.FLASHING_STOP: 3,
             SignalState.CAUTION: 2, SignalState.ARROW_CAUTION: 2, SignalState.FLASHING_CAUTION: 2,
             SignalState.GO: 1, SignalState.ARROW_GO: 1}


def read_signals(lyft_map: LyftMap, centerline_of: dict[int, int], face_ids: np.ndarray, active: np.ndarray,
                 face_step: np.ndarray, num_steps: int, horizon: int, origin: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(signal_lane [S], signal_stop_point [S,3], signal_state [horizon, S], faces without a lane) from the face
    rows of the scenario's steps (`face_step`: each row's step, `active`: ACTIVE > 0)."""
    lanes = [lane for lane in sorted(centerline_of, key=centerline_of.get) if lyft_map.lane_has_light[lane]]
    pairs = [(face, column) for column, lane in enumerate(lanes) for face in lyft_map.lane_faces[lane]]
    names = np.asarray(face_ids).astype(str)
    code = np.zeros((horizon, len(lanes)), dtype=np.int64)  # 16 * strength + state: the strongest state wins
    if pairs:
        faces, columns = np.array([f for f, _ in pairs]), np.array([c for _, c in pairs], dtype=np.int64)
        order = np.argsort(faces, kind="stable")
        faces, columns = faces[order], columns[order]
        lo, hi = np.searchsorted(faces, names, side="left"), np.searchsorted(faces, names, side="right")
        rows = np.flatnonzero(np.asarray(active, dtype=bool) & (hi > lo))
        counts = (hi - lo)[rows]
        row = np.repeat(rows, counts)
        pair = np.repeat(lo[rows] - np.cumsum(counts) + counts, counts) + np.arange(int(counts.sum()))
        distinct, which = np.unique(names[row], return_inverse=True)
        shown = [lyft_map.face_state.get(name, SignalState.UNKNOWN) for name in distinct.tolist()]
        face_code = np.array([16 * _STRENGTH[v] + v if v in _STRENGTH else 0 for v in shown], dtype=np.int64)
        np.maximum.at(code, (np.asarray(face_step)[row], columns[pair]), face_code[which.ravel()])
    state = (code % 16).astype(np.uint8)
    column_of_face = {face for face, _ in pairs}
    stops = [0.5 * (lyft_map.left[lane][-1] + lyft_map.right[lane][-1]) for lane in lanes]
    stop_points = (np.array(stops, dtype=np.float64).reshape(-1, 3) - origin).astype(np.float32)
    without_lane = len(set(names.tolist()) - column_of_face)
    return (np.array([centerline_of[lane] for lane in lanes], dtype=np.int32), stop_points, state, without_lane)
