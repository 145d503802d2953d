"""Write a tiny nuScenes dataroot in the genuine v1.0 schema plus a v1.3 map expansion.

The devkit's `NuScenes(version, dataroot)` and `NuScenesMap(dataroot, map_name)` load it
unchanged. Run as a script to write one: ``python tests/fixtures_nuscenes.py OUT_DIR``.

Layout::

    OUT_DIR/v1.0-mini/{scene,sample,sample_data,...}.json   13 tables
    OUT_DIR/maps/<token>.png                                 basemap (semantic prior)
    OUT_DIR/maps/expansion/boston-seaport.json               map expansion v1.3

The map is invented (the devkit only accepts its four location names, so it is filed under
``boston-seaport``); all geometry is offset by `ORIGIN`, in map-frame metres:

- a two-way east-west road y in [-3.5, 3.5], x in [0, 100] and [120, 200], one lane per
  direction, a junction x in [100, 120], y in [-10, 3.5] and a south arm x in [106.5, 110],
  y in [-80, -10];
- lanes E1 (0->100), E2 (120->200), W2 (200->120), W1 (100->0), S1 (south arm, y -10 -> -80)
  and lane connectors C1 (E1->E2), C2 (E1->S1, a right quarter arc of radius 8.25) and
  CW (W2->W1), with arcline paths and connectivity;
- a road-segment ring x in [40, 80], y in [20, 60] with a hole x in [50, 70], y in [30, 50];
- ped crossings P1 x in [90, 96], y in [-3.5, 0] and P2 x in [90, 96], y in [-0.5, 3.5]
  (they overlap: their union is one crossing) and P3 x in [106.5, 110], y in [-20, -16];
- a road divider y = 0, x in [0, 100] and a lane divider y = 0, x in [120, 200].

Scenes (keyframes every 0.5 s exactly): ``scene-0001`` with 9 keyframes, the ego driving
east on E1 at 10 m/s from x = 20, a car at constant velocity whose heading crosses +-pi, a
pedestrian on keyframes 2..6, a cyclist with a gap at keyframe 2, a parked truck and a
traffic cone; ``scene-0002`` with 5 keyframes, the ego driving west on W1.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

VERSION = "v1.0-mini"
LOCATION = "boston-seaport"
ORIGIN = (400.0, 1000.0)
T0_US = 1_533_151_603_547_590  # first keyframe, microseconds
DT_US = 500_000  # 2 Hz keyframes
RIGHT_TURN_RADIUS = 8.25

# Scene 1 analytic tracks (map frame, relative to ORIGIN; t in seconds from the first keyframe).
EGO1_START = (20.0, -1.75)
EGO1_VELOCITY = (10.0, 0.0)
CAR_START = (150.0, 1.75)
CAR_VELOCITY = (-8.0, 0.5)
CAR_YAW0 = math.pi - 0.1
CAR_YAW_RATE = 0.1  # rad/s: the heading crosses +pi at t = 1 s
PED_KEYFRAMES = (2, 6)  # first and last keyframe, inclusive
PED_START = (93.0, -4.0)  # at keyframe 2
PED_VELOCITY = (0.0, 1.0)
BIKE_KEYFRAMES = (0, 1, 3, 4)  # keyframe 2 is missing
BIKE_START = (10.0, -2.5)
BIKE_VELOCITY = (4.0, 0.0)
TRUCK_POSITION = (160.0, 12.0)
EGO2_START = (90.0, 1.75)
EGO2_VELOCITY = (-6.0, 0.0)


def token(*parts: object) -> str:
    """A deterministic 32-hex-digit token, shaped like nuScenes tokens."""
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def quaternion(yaw: float) -> list[float]:
    """(w, x, y, z) of a rotation by `yaw` about the z axis."""
    return [math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)]


class _MapWriter:
    """Accumulates the node/line/polygon layers of a map expansion file."""

    def __init__(self) -> None:
        self.layers: dict[str, Any] = {
            name: []
            for name in (
                "polygon",
                "line",
                "node",
                "drivable_area",
                "road_segment",
                "road_block",
                "lane",
                "ped_crossing",
                "walkway",
                "stop_line",
                "carpark_area",
                "road_divider",
                "lane_divider",
                "traffic_light",
                "lane_connector",
            )
        }
        self.layers["arcline_path_3"] = {}
        self.layers["connectivity"] = {}

    def nodes(self, name: str, xy: list[tuple[float, float]]) -> list[str]:
        out = []
        for i, (x, y) in enumerate(xy):
            t = token("node", name, i)
            self.layers["node"].append({"token": t, "x": x + ORIGIN[0], "y": y + ORIGIN[1]})
            out.append(t)
        return out

    def line(self, name: str, xy: list[tuple[float, float]]) -> str:
        t = token("line", name)
        self.layers["line"].append({"token": t, "node_tokens": self.nodes(name, xy)})
        return t

    def polygon(
        self,
        name: str,
        exterior: list[tuple[float, float]],
        holes: tuple[list[tuple[float, float]], ...] = (),
    ) -> str:
        t = token("polygon", name)
        self.layers["polygon"].append(
            {
                "token": t,
                "exterior_node_tokens": self.nodes(name, exterior),
                "holes": [
                    {"node_tokens": self.nodes(f"{name}/hole{i}", hole)}
                    for i, hole in enumerate(holes)
                ],
            }
        )
        return t


def _rect(x0: float, y0: float, x1: float, y1: float) -> list[tuple[float, float]]:
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


def _arcline(start: tuple[float, float, float], shape: str, radius: float, seg: list[float]):
    """One arcline path record; `start` = (x, y, yaw) relative to ORIGIN."""
    sx, sy, syaw = start
    length = sum(seg)
    if shape[0] == "R" and seg[0] > 0:  # a single right arc (the only curve in the fixture)
        ang = seg[0] / radius
        cx, cy = sx + radius * math.sin(syaw), sy - radius * math.cos(syaw)
        eyaw = syaw - ang
        ex, ey = cx - radius * math.sin(eyaw), cy + radius * math.cos(eyaw)
    else:
        eyaw = syaw
        ex, ey = sx + length * math.cos(syaw), sy + length * math.sin(syaw)
    return {
        "start_pose": [sx + ORIGIN[0], sy + ORIGIN[1], syaw],
        "end_pose": [ex + ORIGIN[0], ey + ORIGIN[1], math.remainder(eyaw, 2 * math.pi)],
        "shape": shape,
        "radius": radius,
        "segment_length": seg,
    }


def _write_map(path: Path) -> None:
    m = _MapWriter()
    L = m.layers

    # Road segments (with one block each) and the drivable area.
    segments = {
        "R1": (_rect(0, -3.5, 100, 3.5), (), False),
        "J": (_rect(100, -10, 120, 3.5), (), True),
        "R2": (_rect(120, -3.5, 200, 3.5), (), False),
        "R3": (_rect(106.5, -80, 110, -10), (), False),
        "RING": (_rect(40, 20, 80, 60), (_rect(50, 30, 70, 50),), False),
    }
    drivable_token = token("drivable_area", 0)
    for name, (ext, holes, is_int) in segments.items():
        L["road_segment"].append(
            {
                "token": token("road_segment", name),
                "polygon_token": m.polygon(f"rs/{name}", ext, holes),
                "is_intersection": is_int,
                "drivable_area_token": drivable_token,
            }
        )
        if not is_int:
            L["road_block"].append(
                {
                    "token": token("road_block", name),
                    "polygon_token": m.polygon(f"rb/{name}", ext, holes),
                    "from_edge_line_token": m.line(f"rb/{name}/from", ext[:1] + ext[3:4]),
                    "to_edge_line_token": m.line(f"rb/{name}/to", ext[1:3]),
                    "road_segment_token": token("road_segment", name),
                }
            )
    main_outline = [
        (0, -3.5),
        (100, -3.5),
        (100, -10),
        (106.5, -10),
        (106.5, -80),
        (110, -80),
        (110, -10),
        (120, -10),
        (120, -3.5),
        (200, -3.5),
        (200, 3.5),
        (0, 3.5),
    ]
    L["drivable_area"].append(
        {
            "token": drivable_token,
            "polygon_tokens": [
                m.polygon("da/main", main_outline),
                m.polygon("da/ring", _rect(40, 20, 80, 60), (_rect(50, 30, 70, 50),)),
            ],
        }
    )

    # Dividers.
    road_div_line = m.line("road_divider/0", [(0, 0), (50, 0), (100, 0)])
    L["road_divider"].append(
        {
            "token": token("road_divider", 0),
            "line_token": road_div_line,
            "road_segment_token": token("road_segment", "R1"),
        }
    )
    lane_div_line = m.line("lane_divider/0", [(120, 0), (160, 0), (200, 0)])
    lane_div_nodes = next(ln["node_tokens"] for ln in L["line"] if ln["token"] == lane_div_line)
    L["lane_divider"].append(
        {
            "token": token("lane_divider", 0),
            "line_token": lane_div_line,
            "lane_divider_segments": [
                {"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"} for n in lane_div_nodes
            ],
        }
    )

    # Lanes: polygon, arcline path, connectivity.
    r = RIGHT_TURN_RADIUS
    quarter = math.pi / 2 * r
    arc_outer = [
        (100 + 10 * math.sin(a), -10 + 10 * math.cos(a)) for a in np.linspace(0, math.pi / 2, 9)
    ]
    arc_inner = [
        (100 + 6.5 * math.sin(a), -10 + 6.5 * math.cos(a)) for a in np.linspace(math.pi / 2, 0, 9)
    ]
    lanes = {
        # name: (polygon, arcline start (x, y, yaw), shape, radius, segments, connector)
        "E1": (_rect(0, -3.5, 100, 0), (0, -1.75, 0.0), "LSL", 999.999, [0, 100, 0], False),
        "E2": (_rect(120, -3.5, 200, 0), (120, -1.75, 0.0), "LSL", 999.999, [0, 80, 0], False),
        "W2": (_rect(120, 0, 200, 3.5), (200, 1.75, math.pi), "LSL", 999.999, [0, 80, 0], False),
        "W1": (_rect(0, 0, 100, 3.5), (100, 1.75, math.pi), "LSL", 999.999, [0, 100, 0], False),
        "S1": (
            _rect(106.5, -80, 110, -10),
            (108.25, -10, -math.pi / 2),
            "LSL",
            999.999,
            [0, 70, 0],
            False,
        ),
        "C1": (_rect(100, -3.5, 120, 0), (100, -1.75, 0.0), "LSL", 999.999, [0, 20, 0], True),
        "CW": (_rect(100, 0, 120, 3.5), (120, 1.75, math.pi), "LSL", 999.999, [0, 20, 0], True),
        "C2": (arc_outer + arc_inner, (100, -1.75, 0.0), "RSR", r, [quarter, 0, 0], True),
    }
    connectivity = {
        "E1": ([], ["C1", "C2"]),
        "C1": (["E1"], ["E2"]),
        "E2": (["C1"], []),
        "C2": (["E1"], ["S1"]),
        "S1": (["C2"], []),
        "W2": ([], ["CW"]),
        "CW": (["W2"], ["W1"]),
        "W1": (["CW"], []),
    }
    for name, (poly, start, shape, radius, seg, connector) in lanes.items():
        t = token("lane", name)
        polygon_token = m.polygon(f"lane/{name}", poly)
        if connector:
            L["lane_connector"].append({"token": t, "polygon_token": polygon_token})
        else:
            left = (
                [{"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"} for n in lane_div_nodes]
                if name == "E2"
                else []
            )
            L["lane"].append(
                {
                    "token": t,
                    "polygon_token": polygon_token,
                    "lane_type": "CAR",
                    "from_edge_line_token": m.line(f"lane/{name}/from", [poly[0], poly[3]]),
                    "to_edge_line_token": m.line(f"lane/{name}/to", [poly[1], poly[2]]),
                    "left_lane_divider_segments": left,
                    "right_lane_divider_segments": [],
                }
            )
        L["arcline_path_3"][t] = [_arcline(start, shape, radius, seg)]
        incoming, outgoing = connectivity[name]
        L["connectivity"][t] = {
            "incoming": [token("lane", x) for x in incoming],
            "outgoing": [token("lane", x) for x in outgoing],
        }

    # Ped crossings, walkway, stop line, carpark, traffic light.
    crossings = {
        "P1": _rect(90, -3.5, 96, 0),
        "P2": _rect(90, -0.5, 96, 3.5),
        "P3": _rect(106.5, -20, 110, -16),
    }
    for name, poly in crossings.items():
        L["ped_crossing"].append(
            {
                "token": token("ped_crossing", name),
                "polygon_token": m.polygon(f"ped/{name}", poly),
                "road_segment_token": token("road_segment", "R3" if name == "P3" else "R1"),
            }
        )
    L["walkway"].append(
        {
            "token": token("walkway", 0),
            "polygon_token": m.polygon("walk/0", _rect(0, 3.5, 100, 6.5)),
        }
    )
    L["stop_line"].append(
        {
            "token": token("stop_line", 0),
            "polygon_token": m.polygon("stop/0", _rect(88, -3.5, 89.5, 0)),
            "stop_line_type": "PED_CROSSING",
            "ped_crossing_tokens": [token("ped_crossing", "P1")],
            "traffic_light_tokens": [],
            "road_block_token": token("road_block", "R1"),
        }
    )
    L["carpark_area"].append(
        {
            "token": token("carpark_area", 0),
            "polygon_token": m.polygon("carpark/0", _rect(150, 10, 170, 30)),
            "orientation": 0.0,
            "road_block_token": "",
        }
    )
    L["traffic_light"].append(
        {
            "token": token("traffic_light", 0),
            "line_token": m.line("traffic_light/0", [(99, 4), (99, 4.5)]),
            "traffic_light_type": "VERTICAL",
            "from_road_block_token": token("road_block", "R1"),
            "items": [
                {
                    "color": "RED",
                    "shape": "CIRCLE",
                    "rel_pos": {"tx": 0.0, "ty": 0.0, "tz": 0.6, "rx": 0.0, "ry": 0.0, "rz": 0.0},
                    "to_road_block_tokens": [token("road_block", "R2")],
                }
            ],
            "pose": {"tx": 499.0, "ty": 1004.0, "tz": 2.5, "rx": 0.0, "ry": 0.0, "rz": 0.0},
        }
    )

    doc = {"version": "1.3", "canvas_edge": [ORIGIN[0] + 300.0, ORIGIN[1] + 200.0], **L}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))


def _tracks_scene1() -> dict[str, dict[str, Any]]:
    """Annotations of scene 1: {name: {category, size (wlh), keyframes: [(i, x, y, yaw)]}}."""
    out: dict[str, dict[str, Any]] = {}
    car = []
    for i in range(9):
        t = 0.5 * i
        yaw = math.remainder(CAR_YAW0 + CAR_YAW_RATE * t, 2 * math.pi)
        car.append((i, CAR_START[0] + CAR_VELOCITY[0] * t, CAR_START[1] + CAR_VELOCITY[1] * t, yaw))
    out["car"] = {"category": "vehicle.car", "size": [1.9, 4.5, 1.6], "keyframes": car}
    ped = []
    for i in range(PED_KEYFRAMES[0], PED_KEYFRAMES[1] + 1):
        t = 0.5 * (i - PED_KEYFRAMES[0])
        ped.append(
            (i, PED_START[0] + PED_VELOCITY[0] * t, PED_START[1] + PED_VELOCITY[1] * t, math.pi / 2)
        )
    out["ped"] = {"category": "human.pedestrian.adult", "size": [0.6, 0.7, 1.7], "keyframes": ped}
    bike = [
        (i, BIKE_START[0] + BIKE_VELOCITY[0] * 0.5 * i, BIKE_START[1], 0.0) for i in BIKE_KEYFRAMES
    ]
    out["bike"] = {"category": "vehicle.bicycle", "size": [0.7, 1.8, 1.4], "keyframes": bike}
    truck = [(i, *TRUCK_POSITION, 0.0) for i in range(9)]
    out["truck"] = {"category": "vehicle.truck", "size": [2.5, 8.0, 3.2], "keyframes": truck}
    cone = [(i, 95.0, 5.0, 0.0) for i in range(9)]
    out["cone"] = {
        "category": "movable_object.trafficcone",
        "size": [0.4, 0.4, 0.8],
        "keyframes": cone,
    }
    return out


def _tracks_scene2() -> dict[str, dict[str, Any]]:
    car = [(i, 30.0 + 3.0 * i * 0.5, -1.75, 0.0) for i in range(5)]
    return {"car2": {"category": "vehicle.car", "size": [1.8, 4.2, 1.5], "keyframes": car}}


def write_nuscenes_fixture(root: str | Path) -> Path:
    """Write the tiny dataroot under `root` (created if needed) and return it."""
    root = Path(root)
    tables: dict[str, list[dict[str, Any]]] = {
        name: []
        for name in (
            "category",
            "attribute",
            "visibility",
            "instance",
            "sensor",
            "calibrated_sensor",
            "ego_pose",
            "log",
            "scene",
            "sample",
            "sample_data",
            "sample_annotation",
            "map",
        )
    }
    categories = [
        "vehicle.car",
        "vehicle.truck",
        "vehicle.bicycle",
        "human.pedestrian.adult",
        "movable_object.trafficcone",
    ]
    for idx, name in enumerate(categories):
        tables["category"].append(
            {"token": token("category", name), "name": name, "description": name, "index": idx}
        )
    for name in ("vehicle.moving", "vehicle.parked", "pedestrian.moving", "cycle.with_rider"):
        tables["attribute"].append(
            {"token": token("attribute", name), "name": name, "description": name}
        )
    for level, desc in enumerate(("v0-40", "v40-60", "v60-80", "v80-100"), start=1):
        tables["visibility"].append({"token": str(level), "level": desc, "description": desc})
    lidar = token("sensor", "LIDAR_TOP")
    tables["sensor"].append({"token": lidar, "channel": "LIDAR_TOP", "modality": "lidar"})
    calib = token("calibrated_sensor", "LIDAR_TOP")
    tables["calibrated_sensor"].append(
        {
            "token": calib,
            "sensor_token": lidar,
            "translation": [0.943713, 0.0, 1.84023],
            "rotation": [
                0.7077955119163518,
                -0.006492242056004365,
                0.010646214713995808,
                -0.7063073142877817,
            ],
            "camera_intrinsic": [],
        }
    )
    log = token("log", 0)
    tables["log"].append(
        {
            "token": log,
            "logfile": "n008-2018-08-01-15-16-36-0400",
            "vehicle": "n008",
            "date_captured": "2018-08-01",
            "location": LOCATION,
        }
    )
    basemap = token("map", LOCATION)
    tables["map"].append(
        {
            "token": basemap,
            "log_tokens": [log],
            "category": "semantic_prior",
            "filename": f"maps/{basemap}.png",
        }
    )

    scenes = [
        ("scene-0001", 9, EGO1_START, EGO1_VELOCITY, 0.0, _tracks_scene1()),
        ("scene-0002", 5, EGO2_START, EGO2_VELOCITY, math.pi, _tracks_scene2()),
    ]
    t_start = T0_US
    for scene_name, n, ego0, ego_v, ego_yaw, tracks in scenes:
        sample_tokens = [token("sample", scene_name, i) for i in range(n)]
        stamps = [t_start + DT_US * i for i in range(n)]
        tables["scene"].append(
            {
                "token": token("scene", scene_name),
                "log_token": log,
                "nbr_samples": n,
                "first_sample_token": sample_tokens[0],
                "last_sample_token": sample_tokens[-1],
                "name": scene_name,
                "description": "simbench fixture",
            }
        )
        sd_tokens: list[str] = []
        for i in range(n):
            tables["sample"].append(
                {
                    "token": sample_tokens[i],
                    "timestamp": stamps[i],
                    "prev": sample_tokens[i - 1] if i else "",
                    "next": sample_tokens[i + 1] if i + 1 < n else "",
                    "scene_token": token("scene", scene_name),
                }
            )
            # A keyframe lidar sweep, then (except after the last) an off-path non-keyframe sweep
            # that a reader must not mistake for a keyframe ego pose.
            for kind in ("key", "sweep") if i + 1 < n else ("key",):
                t_sd = stamps[i] + (0 if kind == "key" else DT_US // 2)
                frac = 0.0 if kind == "key" else 0.5
                ex = ego0[0] + ego_v[0] * 0.5 * (i + frac)
                ey = ego0[1] + ego_v[1] * 0.5 * (i + frac) + (0.0 if kind == "key" else 0.3)
                pose = token("ego_pose", scene_name, i, kind)
                tables["ego_pose"].append(
                    {
                        "token": pose,
                        "timestamp": t_sd,
                        "rotation": quaternion(ego_yaw),
                        "translation": [ex + ORIGIN[0], ey + ORIGIN[1], 0.0],
                    }
                )
                sd = token("sample_data", scene_name, i, kind)
                sd_tokens.append(sd)
                tables["sample_data"].append(
                    {
                        "token": sd,
                        "sample_token": sample_tokens[i if kind == "key" else i + 1],
                        "ego_pose_token": pose,
                        "calibrated_sensor_token": calib,
                        "timestamp": t_sd,
                        "fileformat": "pcd",
                        "is_key_frame": kind == "key",
                        "height": 0,
                        "width": 0,
                        "filename": f"samples/LIDAR_TOP/{scene_name}__LIDAR_TOP__{t_sd}.pcd.bin",
                        "prev": "",
                        "next": "",
                    }
                )
        for j, sd in enumerate(tables["sample_data"][-len(sd_tokens) :]):
            sd["prev"] = sd_tokens[j - 1] if j else ""
            sd["next"] = sd_tokens[j + 1] if j + 1 < len(sd_tokens) else ""

        for name, rec in tracks.items():
            inst = token("instance", scene_name, name)
            ann_tokens = [
                token("sample_annotation", scene_name, name, k[0]) for k in rec["keyframes"]
            ]
            tables["instance"].append(
                {
                    "token": inst,
                    "category_token": token("category", rec["category"]),
                    "nbr_annotations": len(ann_tokens),
                    "first_annotation_token": ann_tokens[0],
                    "last_annotation_token": ann_tokens[-1],
                }
            )
            for j, (i, x, y, yaw) in enumerate(rec["keyframes"]):
                tables["sample_annotation"].append(
                    {
                        "token": ann_tokens[j],
                        "sample_token": sample_tokens[i],
                        "instance_token": inst,
                        "visibility_token": "4",
                        "attribute_tokens": [],
                        "translation": [x + ORIGIN[0], y + ORIGIN[1], 1.0],
                        "size": rec["size"],
                        "rotation": quaternion(yaw),
                        "prev": ann_tokens[j - 1] if j else "",
                        "next": ann_tokens[j + 1] if j + 1 < len(ann_tokens) else "",
                        "num_lidar_pts": 10,
                        "num_radar_pts": 0,
                    }
                )
        t_start = stamps[-1] + 60_000_000

    table_dir = root / VERSION
    table_dir.mkdir(parents=True, exist_ok=True)
    for name, rows in tables.items():
        (table_dir / f"{name}.json").write_text(json.dumps(rows, indent=0))
    _write_basemap(root / "maps" / f"{basemap}.png")
    _write_map(root / "maps" / "expansion" / f"{LOCATION}.json")
    return root


def _write_basemap(path: Path) -> None:
    """A small 8-bit semantic-prior mask (255 = drivable); not to scale: nothing reads it."""
    from PIL import Image

    mask = np.zeros((64, 64), np.uint8)
    mask[28:36, :] = 255
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(mask).save(path)


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python tests/fixtures_nuscenes.py OUT_DIR")
    print(write_nuscenes_fixture(sys.argv[1]))
