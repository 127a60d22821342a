"""The part of Lyft's `road_network.proto` (package `l5kit.maps`) the converter reads, built with protobuf's
descriptor API.

Why not protoc-generated code: generated modules pin the protobuf runtime they were generated for (a module from
a recent protoc refuses an older runtime), while this project accepts protobuf 3.20 and later. A descriptor built
here at import works with every runtime, needs no code generator in CI, and lives in its own descriptor pool, so it
cannot clash with l5kit's `road_network_pb2` imported in the same process.

Field numbers and wire types follow the proto (woven-planet/l5kit, `l5kit/data/proto/road_network.proto`); only
the fields read here are declared, everything else in a real map is kept by protobuf as unknown fields and
ignored. Enums are declared as int32 (the same varint on the wire), so an enum value this file does not list still
parses. Messages: MapFragment {name, elements}; MapElement {id, element}; Element (oneof: segment, lane,
traffic_control_element, junction); Lane, its Boundary, GeoFrame, GeoLocation; RoadNetworkSegment's speed limits;
Junction; TrafficControlElement's crosswalk, traffic light, light faces, stop sign and geometry.
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PACKAGE = "smartpretrain.lyft.maps"
_F = descriptor_pb2.FieldDescriptorProto
_OPTIONAL, _REPEATED = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_SCALARS = {"bytes": _F.TYPE_BYTES, "string": _F.TYPE_STRING, "sfixed32": _F.TYPE_SFIXED32,
            "sint32": _F.TYPE_SINT32, "int32": _F.TYPE_INT32, "float": _F.TYPE_FLOAT, "bool": _F.TYPE_BOOL}

# The traffic-light faces (TrafficControlElement's oneof Type), field number -> name.
FACE_FIELDS: dict[int, str] = {
    9: "signal_flashing_yellow", 10: "signal_flashing_red", 11: "signal_red_face", 12: "signal_yellow_face",
    13: "signal_green_face", 30: "signal_left_arrow_red_face", 36: "signal_left_arrow_yellow_face",
    31: "signal_left_arrow_green_face", 32: "signal_right_arrow_red_face", 37: "signal_right_arrow_yellow_face",
    33: "signal_right_arrow_green_face", 38: "signal_upper_left_arrow_red_face",
    39: "signal_upper_left_arrow_yellow_face", 40: "signal_upper_left_arrow_green_face",
    41: "signal_upper_right_arrow_red_face", 42: "signal_upper_right_arrow_yellow_face",
    43: "signal_upper_right_arrow_green_face", 44: "signal_red_u_turn", 45: "signal_yellow_u_turn",
    46: "signal_green_u_turn",
}

# message -> fields (name, number, type: a scalar name or a message name, repeated, oneof name or "")
_MESSAGES: dict[str, list[tuple[str, int, str, bool, str]]] = {
    "Empty": [],
    "GlobalId": [("id", 1, "bytes", False, "")],
    "GeoLocation": [("lat_e7", 1, "sfixed32", False, ""), ("lng_e7", 2, "sfixed32", False, ""),
                    ("altitude_cm", 3, "sint32", False, "Altitude")],
    "GeoFrame": [("origin", 1, "GeoLocation", False, ""), ("bearing_degrees", 2, "float", False, "")],
    "AccessRestriction": [("type", 1, "int32", False, "")],
    "Boundary": [("vertex_deltas_x_cm", 1, "sint32", True, ""), ("vertex_deltas_y_cm", 2, "sint32", True, ""),
                 ("vertex_deltas_z_cm", 3, "sint32", True, ""), ("divider_type", 4, "int32", True, ""),
                 ("type_change_point_cm", 5, "int32", True, "")],
    "Lane": [("parent_segment_or_junction", 1, "GlobalId", False, ""), ("geo_frame", 2, "GeoFrame", False, ""),
             ("left_boundary", 3, "Boundary", False, ""), ("right_boundary", 4, "Boundary", False, ""),
             ("lanes_ahead", 5, "GlobalId", True, ""), ("adjacent_lane_change_left", 6, "GlobalId", False, ""),
             ("adjacent_lane_change_right", 7, "GlobalId", False, ""),
             ("traffic_controls", 8, "GlobalId", True, ""), ("access_restriction", 11, "AccessRestriction", False, ""),
             ("orientation_in_parent_segment", 12, "int32", False, ""),
             ("turn_type_in_parent_junction", 13, "int32", False, "")],
    "RoadNetworkSegment": [("speed_limit_meters_per_second", 9, "float", False, ""),
                           ("backward_direction_speed_limit_meters_per_second", 10, "float", False, ""),
                           ("lanes", 12, "GlobalId", True, "")],
    "Junction": [("road_network_nodes", 1, "GlobalId", True, ""),
                 ("traffic_control_elements", 2, "GlobalId", True, ""), ("lanes", 3, "GlobalId", True, ""),
                 ("is_non_trivial_intersection", 4, "bool", False, "")],
    "PedestrianCrosswalk": [("traffic_lights", 1, "GlobalId", True, "")],
    "TrafficLight": [("face_states", 3, "GlobalId", True, "")],
    "TrafficLightFaceState": [],
    "TrafficControlElement": [
        ("geo_frame", 2, "GeoFrame", False, ""), ("points_x_deltas_cm", 3, "sint32", True, ""),
        ("points_y_deltas_cm", 4, "sint32", True, ""), ("points_z_deltas_cm", 5, "sint32", True, ""),
        ("geometry_type", 48, "int32", False, ""),
        ("stop_sign", 7, "Empty", False, "Type"), ("yield_sign", 8, "Empty", False, "Type"),
        ("speed_bump", 15, "Empty", False, "Type"), ("speed_hump", 34, "Empty", False, "Type"),
        ("pedestrian_crosswalk", 16, "PedestrianCrosswalk", False, "Type"),
        ("traffic_light", 29, "TrafficLight", False, "Type"),
        *((name, number, "TrafficLightFaceState", False, "Type") for number, name in FACE_FIELDS.items()),
    ],
    "Element": [("segment", 1, "RoadNetworkSegment", False, "element"), ("lane", 3, "Lane", False, "element"),
                ("traffic_control_element", 4, "TrafficControlElement", False, "element"),
                ("junction", 5, "Junction", False, "element")],
    "MapElement": [("id", 1, "GlobalId", False, ""), ("element", 2, "Element", False, "")],
    "MapFragment": [("name", 1, "string", False, ""), ("elements", 2, "MapElement", True, "")],
}


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    file = descriptor_pb2.FileDescriptorProto(name="smartpretrain/lyft/road_network.proto", package=PACKAGE,
                                              syntax="proto3")
    for message_name, fields in _MESSAGES.items():
        message = file.message_type.add(name=message_name)
        oneofs: list[str] = []
        for name, number, kind, repeated, oneof in fields:
            field = message.field.add(name=name, number=number, label=_REPEATED if repeated else _OPTIONAL)
            if kind in _SCALARS:
                field.type = _SCALARS[kind]
            else:
                field.type = _F.TYPE_MESSAGE
                field.type_name = f".{PACKAGE}.{kind}"
            if oneof:
                if oneof not in oneofs:
                    oneofs.append(oneof)
                    message.oneof_decl.add(name=oneof)
                field.oneof_index = oneofs.index(oneof)
    return file


def _message_classes() -> dict[str, type]:
    pool = descriptor_pool.DescriptorPool()
    pool.Add(_file_descriptor())
    get_class = getattr(message_factory, "GetMessageClass", None)
    factory = None if get_class is not None else message_factory.MessageFactory(pool)
    classes = {}
    for name in _MESSAGES:
        descriptor = pool.FindMessageTypeByName(f"{PACKAGE}.{name}")
        classes[name] = get_class(descriptor) if get_class is not None else factory.GetPrototype(descriptor)
    return classes


_CLASSES = _message_classes()
MapFragment = _CLASSES["MapFragment"]
MapElement = _CLASSES["MapElement"]
GeoFrame = _CLASSES["GeoFrame"]
Lane = _CLASSES["Lane"]
TrafficControlElement = _CLASSES["TrafficControlElement"]

# Enum values read (road_network.proto): Lane.Boundary.DividerType, AccessRestriction.Type, Lane.TurnType.
DIVIDER_TYPES = ("UNKNOWN", "NONE", "SINGLE_YELLOW_SOLID", "SINGLE_WHITE_SOLID", "SINGLE_YELLOW_DASHED",
                 "SINGLE_WHITE_DASHED", "DOUBLE_YELLOW_SOLID", "DOUBLE_WHITE_SOLID",
                 "DOUBLE_YELLOW_SOLID_FAR_DASHED_NEAR", "DOUBLE_YELLOW_DASHED_FAR_SOLID_NEAR", "CURB_RED",
                 "CURB_YELLOW", "CURB")
ACCESS_TYPES = ("UNKNOWN", "NO_RESTRICTION", "ONLY_HOV", "ONLY_BUS", "ONLY_BIKE", "ONLY_TURN")
TURN_TYPES = ("UNKNOWN", "THROUGH", "LEFT", "SHARP_LEFT", "RIGHT", "SHARP_RIGHT", "U_TURN")
ORIENTATION_BACKWARD = 3  # RoadNetworkSegment.TravelDirection.ONE_WAY_BACKWARD
