"""The tracklog format, in one place for its reader and its writer.

CSV (one file per drive, UTF-8, a header row; any column order), one row per track and timestamp:

    scenario_id  the scenario the row belongs to (a drive holds several, cut from it one after another)
    track_id     the track's id, unique within a scenario
    timestamp    seconds (a float); a scenario's rows lie on one fixed rate (10 Hz in the sample)
    x, y         position in the site's metric frame (metres, the map's frame)
    heading      yaw, radians, counter-clockwise from +x
    vx, vy       velocity, m/s
    type         vehicle, pedestrian, motorcyclist, cyclist, bus, static, background, construction,
                 riderless_bicycle or unknown
    role         ego (the recording vehicle), focal (the agent to predict, one per scenario) or other
    observed     1 for the history (up to the current step), 0 for the future

GeoJSON (a FeatureCollection, coordinates in the same frame, [x, y] or [x, y, z]):

    LineString, properties {"kind": "lane", "id": int, "successors": [ids], "predecessors": [ids],
                            "left_neighbor": id or null, "right_neighbor": id or null}
    Polygon,    properties {"kind": "crosswalk", "id": int}   (its outer ring, closed)
"""

from __future__ import annotations

COLUMNS = ("scenario_id", "track_id", "timestamp", "x", "y", "heading", "vx", "vy", "type", "role", "observed")
ROLES = ("ego", "focal", "other")
MAP_SUFFIX = ".geojson"
TRACKS_SUFFIX = ".csv"
SOURCE_VERSION = "tracklog-1"
