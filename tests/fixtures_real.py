"""Writers of fixture files in the exact formats of the real datasets (docs/DATASETS.md), for tests and
for ``bench perf data``: Argoverse 1 CSV and vector-map XML, Argoverse 2 parquet and map JSON,
ApolloScape text (CRLF), each with malformed variants. Each writer returns what it wrote (track
positions, lane links) so a test can compare an adapter's output with the raw values.

The world: straight or gently curved roads of parallel lanes (leftmost lane first), cut into
consecutive lane segments; vehicles drive along lanes at constant speed, other tracks start and end
anywhere. Everything is seeded.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

LANE_WIDTH_M = 3.5
AV1_HEADER = "TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME"
AV1_AV_ID = "00000000-0000-0000-0000-000000000000"
AV1_MAP_NAMES = {"PIT": "pruned_argoverse_PIT_10314_vector_map.xml", "MIA": "pruned_argoverse_MIA_10316_vector_map.xml"}


# ----------------------------------------------------------------------------------------------
# Roads and lanes

@dataclass
class Road:
    origin: tuple[float, float]
    heading: float
    curvature: float  # 1/m, 0 = straight

    def point(self, s: np.ndarray, offset: float | np.ndarray = 0.0) -> np.ndarray:
        """Point at arc length ``s`` along the road, ``offset`` metres to the left of its centre."""
        s = np.asarray(s, np.float64)
        th = self.heading + self.curvature * s
        if abs(self.curvature) < 1e-12:
            x = self.origin[0] + s * np.cos(self.heading)
            y = self.origin[1] + s * np.sin(self.heading)
        else:
            k = self.curvature
            x = self.origin[0] + (np.sin(th) - np.sin(self.heading)) / k
            y = self.origin[1] - (np.cos(th) - np.cos(self.heading)) / k
        off = np.asarray(offset, np.float64)
        return np.stack([x - off * np.sin(th), y + off * np.cos(th)], axis=-1)

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        return self.heading + self.curvature * np.asarray(s, np.float64)


@dataclass
class Lane:
    lane_id: int
    road: int
    lane: int  # 0 = leftmost
    centerline: np.ndarray  # (N, 2)
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    predecessors: list[int] = field(default_factory=list)
    successors: list[int] = field(default_factory=list)
    left_neighbor: int | None = None
    right_neighbor: int | None = None
    is_intersection: bool = False
    turn_direction: str = "NONE"
    has_traffic_control: bool = False


def lane_offset(lane: int, num_lanes: int) -> float:
    return ((num_lanes - 1) / 2 - lane) * LANE_WIDTH_M


def make_lanes(rng: np.random.Generator, roads: list[Road], *, lanes_per_road: int = 3, segments: int = 5,
               seg_len_m: float = 20.0, points: tuple[int, int] = (10, 20), id_base: int = 1_000_000,
               dangling: bool = True) -> list[Lane]:
    """Lane segments of ``roads``: ``lanes_per_road`` parallel lanes, each cut into ``segments``.

    Links: successor = next segment of the same lane, predecessor = previous; left/right = the
    parallel lane's segment at the same place. With ``dangling``, the first and last segments link
    to lane ids that are not in the map (as AV2's local maps do).
    """
    out = []
    for r, road in enumerate(roads):
        for ln in range(lanes_per_road):
            off = lane_offset(ln, lanes_per_road)
            for sg in range(segments):
                lid = id_base + r * 1000 + ln * 100 + sg
                n = int(rng.integers(points[0], points[1] + 1))
                s = np.linspace(sg * seg_len_m, (sg + 1) * seg_len_m, n)
                lane = Lane(lid, r, ln, road.point(s, off), road.point(s, off + LANE_WIDTH_M / 2),
                            road.point(s, off - LANE_WIDTH_M / 2))
                if sg > 0:
                    lane.predecessors.append(lid - 1)
                elif dangling:
                    lane.predecessors.append(9_000_000 + lid)
                if sg < segments - 1:
                    lane.successors.append(lid + 1)
                elif dangling:
                    lane.successors.append(9_100_000 + lid)
                lane.left_neighbor = lid - 100 if ln > 0 else None
                lane.right_neighbor = lid + 100 if ln < lanes_per_road - 1 else None
                out.append(lane)
    return out


def random_roads(rng: np.random.Generator, n: int, center: tuple[float, float], spread_m: float = 150.0,
                 curved: bool = True) -> list[Road]:
    roads = []
    for i in range(n):
        o = (center[0] + rng.uniform(-spread_m, spread_m), center[1] + rng.uniform(-spread_m, spread_m))
        roads.append(Road(o, float(rng.uniform(-np.pi, np.pi)), float(rng.uniform(-0.004, 0.004)) if curved else 0.0))
    return roads


def drive(road: Road, lane: int, lanes_per_road: int, s0: float, speed: float, steps: np.ndarray, dt: float,
          accel: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions, headings, velocities of a vehicle along a lane at the given time steps."""
    t = steps * dt
    s = s0 + speed * t + 0.5 * accel * t ** 2
    xy = road.point(s, lane_offset(lane, lanes_per_road))
    th = road.heading_at(s)
    v = speed + accel * t
    return xy, th, np.stack([v * np.cos(th), v * np.sin(th)], axis=1)


def _uuid(rng: np.random.Generator) -> str:
    h = rng.bytes(16).hex()
    return f"{h[:8]}-{h[8:12]}-{h[12:16]}-{h[16:20]}-{h[20:]}"


# ----------------------------------------------------------------------------------------------
# Argoverse 2

AV2_SCHEMA = [("observed", "bool_"), ("track_id", "string"), ("object_type", "string"),
              ("object_category", "int64"), ("timestep", "int64"), ("position_x", "float64"),
              ("position_y", "float64"), ("heading", "float64"), ("velocity_x", "float64"),
              ("velocity_y", "float64"), ("scenario_id", "string"), ("start_timestamp", "int64"),
              ("end_timestamp", "int64"), ("num_timestamps", "int64"), ("focal_track_id", "string"),
              ("city", "string")]


@dataclass
class Av2Scenario:
    scenario_id: str
    parquet: Path
    map_json: Path
    focal: str
    tracks: dict[str, dict[str, Any]]  # track id -> steps, xy, heading, type, category
    lanes: list[Lane]
    centerline_written: dict[int, bool]


def av2_scenario(rng: np.random.Generator, *, num_tracks: int = 60, num_roads: int = 10, segments: int = 5,
                 points: tuple[int, int] = (10, 20), num_steps: int = 110, focal_type: str = "vehicle",
                 focal_lane: int = 1, focal_accel: float = 0.0, center: tuple[float, float] = (3000.0, 1500.0)
                 ) -> tuple[dict[str, dict[str, Any]], str, list[Lane]]:
    """Tracks (about ``num_tracks``, 110 steps) and lanes (roads x 3 lanes x segments) of one scenario."""
    roads = random_roads(rng, num_roads, center)
    lanes = make_lanes(rng, roads, segments=segments, points=points)
    steps_all = np.arange(num_steps)
    tracks: dict[str, dict[str, Any]] = {}
    focal = str(int(rng.integers(10_000, 99_999)))
    xy, th, vel = drive(roads[0], focal_lane, 3, 5.0, float(rng.uniform(6, 9)), steps_all, 0.1, focal_accel)
    tracks[focal] = dict(steps=steps_all, xy=xy, heading=th, vel=vel, type=focal_type, category=3)
    xy, th, vel = drive(roads[0], 0, 3, 30.0, 7.0, steps_all, 0.1)  # the ego, beside the focal track
    tracks["AV"] = dict(steps=steps_all, xy=xy, heading=th, vel=vel, type="vehicle", category=1)
    types = ["vehicle"] * 6 + ["pedestrian", "cyclist", "bus", "static", "motorcyclist", "unknown"]
    while len(tracks) < num_tracks:
        tid = str(int(rng.integers(100_000, 999_999)))
        if tid in tracks:
            continue
        a = int(rng.integers(0, num_steps - 10)) if rng.random() < 0.6 else 0
        b = int(rng.integers(a + 5, num_steps + 1)) if rng.random() < 0.6 else num_steps
        road = int(rng.integers(0, num_roads))
        steps = np.arange(a, b)
        xy, th, vel = drive(roads[road], int(rng.integers(0, 3)), 3, float(rng.uniform(0, 80)),
                            float(rng.uniform(0, 12)), steps, 0.1)
        tracks[tid] = dict(steps=steps, xy=xy, heading=th, vel=vel, type=str(rng.choice(types)),
                           category=int(rng.choice([0, 1, 2])))
    return tracks, focal, lanes


def write_av2_parquet(path: Path, scenario_id: str, tracks: dict[str, dict[str, Any]], focal: str,
                      city: str = "PIT", types: dict[str, str] | None = None) -> None:
    """One ``scenario_<id>.parquet`` with AV2's columns, rows grouped by track then timestep."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols: dict[str, list] = {name: [] for name, _ in AV2_SCHEMA}
    n_steps = 0
    for tid, tr in tracks.items():
        n = len(tr["steps"])
        n_steps = max(n_steps, int(tr["steps"].max()) + 1 if n else 0)
        cols["observed"] += list(tr["steps"] <= 49)
        cols["track_id"] += [tid] * n
        cols["object_type"] += [tr["type"]] * n
        cols["object_category"] += [tr["category"]] * n
        cols["timestep"] += list(tr["steps"])
        cols["position_x"] += list(tr["xy"][:, 0])
        cols["position_y"] += list(tr["xy"][:, 1])
        cols["heading"] += list(tr["heading"])
        cols["velocity_x"] += list(tr["vel"][:, 0])
        cols["velocity_y"] += list(tr["vel"][:, 1])
    rows = len(cols["track_id"])
    start = 1_600_000_000_000_000_000
    cols["scenario_id"] = [scenario_id] * rows
    cols["start_timestamp"] = [start] * rows
    cols["end_timestamp"] = [start + (n_steps - 1) * 100_000_000] * rows
    cols["num_timestamps"] = [n_steps] * rows
    cols["focal_track_id"] = [focal] * rows
    cols["city"] = [city] * rows
    types = types or {}
    arrays = [pa.array(cols[name], type=getattr(pa, types.get(name, typ))()) for name, typ in AV2_SCHEMA]
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(arrays, names=[n for n, _ in AV2_SCHEMA]), path)


def _pts(a: np.ndarray) -> list[dict[str, float]]:
    return [{"x": float(x), "y": float(y), "z": 0.0} for x, y in a]


def write_av2_map(path: Path, lanes: list[Lane], centerline: str | set[int] = "all") -> dict[int, bool]:
    """``log_map_archive_<id>.json``; ``centerline`` "all", "none" or the set of lane ids that get one."""
    segs, written = {}, {}
    for ln in lanes:
        has = centerline == "all" or (isinstance(centerline, set) and ln.lane_id in centerline)
        seg = {"id": ln.lane_id, "is_intersection": ln.is_intersection, "lane_type": "VEHICLE",
               "left_lane_boundary": _pts(ln.left_boundary), "left_lane_mark_type": "DASHED_WHITE",
               "left_neighbor_id": ln.left_neighbor, "predecessors": ln.predecessors,
               "right_lane_boundary": _pts(ln.right_boundary), "right_lane_mark_type": "SOLID_WHITE",
               "right_neighbor_id": ln.right_neighbor, "successors": ln.successors}
        if has:
            seg["centerline"] = _pts(ln.centerline)
        segs[str(ln.lane_id)] = seg
        written[ln.lane_id] = has
    doc = {"pedestrian_crossings": {}, "lane_segments": segs,
           "drivable_areas": {"1": {"area_boundary": _pts(lanes[0].left_boundary[:3]), "id": 1}}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc))
    return written


def write_av2_scenario(split_dir: Path, rng: np.random.Generator, *, centerline: str | set[int] = "all",
                       parquet_types: dict[str, str] | None = None, **kw) -> Av2Scenario:
    """One scenario folder ``<split_dir>/<id>/`` with its parquet and map archive."""
    sid = _uuid(rng)
    tracks, focal, lanes = av2_scenario(rng, **kw)
    folder = split_dir / sid
    pq_path, map_path = folder / f"scenario_{sid}.parquet", folder / f"log_map_archive_{sid}.json"
    write_av2_parquet(pq_path, sid, tracks, focal, types=parquet_types)
    written = write_av2_map(map_path, lanes, centerline)
    return Av2Scenario(sid, pq_path, map_path, focal, tracks, lanes, written)


def av2_corrupt(sc: Av2Scenario, kind: str) -> int | None:
    """Rewrite the scenario's parquet malformed; returns the 1-based table row of the problem."""
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    t = pq.read_table(sc.parquet)
    row = None
    if kind == "missing_column":
        t = t.drop_columns(["heading"])
    elif kind == "wrong_type":
        t = t.set_column(t.column_names.index("position_x"), "position_x",
                         pc.cast(t.column("position_x"), pa.string()))
    elif kind in ("nan", "inf"):
        row = 17
        x = t.column("position_y").to_numpy().copy()
        x[row - 1] = np.nan if kind == "nan" else np.inf
        t = t.set_column(t.column_names.index("position_y"), "position_y", pa.array(x))
    elif kind == "duplicate":
        t = pa.concat_tables([t, t.slice(5, 1)])
        row = t.num_rows
    elif kind == "no_target":
        t = t.set_column(t.column_names.index("focal_track_id"), "focal_track_id",
                         pa.array(["no-such-track"] * t.num_rows))
    elif kind == "jump":  # one sample 5 km away: finite, corrupt
        row = 17
        x = t.column("position_x").to_numpy().copy()
        x[row - 1] += 5000.0
        t = t.set_column(t.column_names.index("position_x"), "position_x", pa.array(x))
    elif kind == "huge_num_timestamps":  # a corrupt integer that would size terabytes of arrays
        row = 1
        t = t.set_column(t.column_names.index("num_timestamps"), "num_timestamps",
                         pa.array([2_000_000_000] * t.num_rows, pa.int64()))
    elif kind == "float_timestamps":  # valid: AV2 start/end_timestamp may be float64
        for name in ("start_timestamp", "end_timestamp"):
            t = t.set_column(t.column_names.index(name), name, pc.cast(t.column(name), pa.float64(), safe=False))
    else:
        raise ValueError(kind)
    pq.write_table(t, sc.parquet)
    return row


def write_av2_root(root: Path, split: str, n: int, seed: int = 0, **kw) -> list[Av2Scenario]:
    rng = np.random.default_rng(seed)
    return [write_av2_scenario(root / split, rng, **kw) for _ in range(n)]


# ----------------------------------------------------------------------------------------------
# Argoverse 1

@dataclass
class Av1Scenario:
    path: Path
    timestamps: np.ndarray  # (F,) sorted unique
    tracks: dict[str, dict[str, Any]]  # track id -> type, frames (indices), xy
    agent: str
    city: str


def av1_tracks(rng: np.random.Generator, *, num_frames: int = 50, num_others: int = 12,
               center: tuple[float, float] = (2230.0, 770.0), road: Road | None = None,
               agent_lane: int = 1) -> tuple[np.ndarray, dict[str, dict[str, Any]], str]:
    """Timestamps (steps 0.09-0.135 s) and tracks: AGENT and AV with every frame, OTHERS partial with gaps."""
    steps = rng.uniform(0.09, 0.135, size=num_frames - 1)
    ts = 315_969_887.9760753 + np.concatenate([[0.0], np.cumsum(steps)])
    road = road or Road(center, float(rng.uniform(-np.pi, np.pi)), 0.002)
    frames = np.arange(num_frames)
    t_rel = ts - ts[0]
    agent = "00000000-0000-0000-0000-0000000%05d" % int(rng.integers(0, 99_999))
    tracks = {
        AV1_AV_ID: dict(type="AV", frames=frames, xy=road.point(30 + 8.0 * t_rel, lane_offset(0, 3))),
        agent: dict(type="AGENT", frames=frames, xy=road.point(10 + 9.0 * t_rel, lane_offset(agent_lane, 3))),
    }
    for _ in range(num_others):
        tid = _uuid(rng)
        a = int(rng.integers(0, num_frames - 1))
        b = int(rng.integers(a + 1, num_frames + 1))
        fr = np.arange(a, b)
        if len(fr) > 6:  # a gap in the middle
            g = int(rng.integers(1, len(fr) - 3))
            fr = np.delete(fr, [g, g + 1])
        s = float(rng.uniform(-40, 60)) + float(rng.uniform(0, 12)) * t_rel[fr]
        tracks[tid] = dict(type="OTHERS", frames=fr, xy=road.point(s, lane_offset(int(rng.integers(0, 3)), 3)))
    return ts, tracks, agent


def write_av1_csv(path: Path, ts: np.ndarray, tracks: dict[str, dict[str, Any]], city: str = "PIT") -> None:
    """Rows grouped by timestamp (AV, AGENT, then OTHERS), header as the dataset ships it."""
    lines = [AV1_HEADER]
    order = sorted(tracks, key=lambda k: {"AV": 0, "AGENT": 1}.get(tracks[k]["type"], 2))
    for f, t in enumerate(ts):
        for tid in order:
            tr = tracks[tid]
            hit = np.nonzero(tr["frames"] == f)[0]
            if hit.size:
                x, y = tr["xy"][hit[0]]
                lines.append(f"{float(t)!r},{tid},{tr['type']},{float(x)!r},{float(y)!r},{city}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")


def write_av1_scenario(path: Path, rng: np.random.Generator, city: str = "PIT", **kw) -> Av1Scenario:
    ts, tracks, agent = av1_tracks(rng, **kw)
    write_av1_csv(path, ts, tracks, city)
    return Av1Scenario(path, ts, tracks, agent, city)


def av1_corrupt(path: Path, kind: str) -> int | None:
    """Rewrite an Argoverse 1 CSV malformed; returns the 1-based line of the problem (None: whole file)."""
    lines = path.read_text().splitlines()
    line = None
    if kind == "missing_column":
        lines = [",".join(c for i, c in enumerate(ln.split(",")) if i != 4) for ln in lines]
        line = 1
    elif kind in ("unparsable", "nan", "inf", "wrong_type", "huge_coordinate"):
        line = 7
        cells = lines[line - 1].split(",")
        if kind == "huge_coordinate":  # finite, but it would make the physical limits infinite
            cells[3] = "1e300"
        elif kind == "wrong_type":
            cells[0] = "2019-05-01T12:00:00"  # a date string where TIMESTAMP must be a float
        else:
            cells[3] = {"unparsable": "12.3.4", "nan": "NaN", "inf": "inf"}[kind]
        lines[line - 1] = ",".join(cells)
    elif kind == "duplicate":
        lines.insert(9, lines[8])
        line = 10
    elif kind == "no_target":
        lines = [ln.replace(",AGENT,", ",OTHERS,") for ln in lines]
    elif kind == "bad_type_value":
        line = 4
        cells = lines[line - 1].split(",")
        cells[2] = "CAR"
        lines[line - 1] = ",".join(cells)
    else:
        raise ValueError(kind)
    path.write_text("\n".join(lines) + "\n")
    return line


def write_av1_map(path: Path, lanes: list[Lane]) -> None:
    """An Argoverse 1 vector map: ``<node id x y height>`` children first, then ``<way lane_id>``."""
    out = ["<ArgoverseVectorMap>"]
    refs: dict[int, list[int]] = {}
    nid = 0
    for ln in lanes:
        refs[ln.lane_id] = []
        for x, y in ln.centerline:
            out.append(f'  <node id="{nid}" x="{float(x)!r}" y="{float(y)!r}" height="0.0" />')
            refs[ln.lane_id].append(nid)
            nid += 1
    for ln in lanes:
        out.append(f'  <way lane_id="{ln.lane_id}">')
        out.append(f'    <tag k="has_traffic_control" v="{ln.has_traffic_control}" />')
        out.append(f'    <tag k="turn_direction" v="{ln.turn_direction}" />')
        out.append(f'    <tag k="is_intersection" v="{ln.is_intersection}" />')
        out.append(f'    <tag k="l_neighbor_id" v="{ln.left_neighbor}" />')
        out.append(f'    <tag k="r_neighbor_id" v="{ln.right_neighbor}" />')
        out += [f'    <nd ref="{r}" />' for r in refs[ln.lane_id]]
        out += [f'    <tag k="predecessor" v="{p}" />' for p in ln.predecessors]
        out += [f'    <tag k="successor" v="{s}" />' for s in ln.successors]
        out.append("  </way>")
    out.append("</ArgoverseVectorMap>")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(out) + "\n")


def av1_map_lanes(rng: np.random.Generator, center: tuple[float, float], *, roads: list[Road] | None = None,
                  segments: int = 4) -> list[Lane]:
    """Lanes with 10 centreline points each (as Argoverse 1's), tags set on a few of them."""
    roads = roads or [Road(center, 0.3, 0.002), Road((center[0] + 400.0, center[1] + 400.0), 1.0, 0.0)]
    lanes = make_lanes(rng, roads, segments=segments, points=(10, 10), id_base=9_600_000, dangling=False)
    for ln in lanes:
        if ln.lane % 3 == 0 and ln.lane_id % 100 == segments - 1:
            ln.turn_direction, ln.is_intersection, ln.has_traffic_control = "LEFT", True, True
        if ln.lane == 2 and ln.lane_id % 100 == 0:
            ln.turn_direction = "RIGHT"
    return lanes


# ----------------------------------------------------------------------------------------------
# ApolloScape

@dataclass
class ApolloFile:
    path: Path
    rows: np.ndarray  # (R, 10) as written, in file order


def apollo_rows(rng: np.random.Generator, *, num_frames: int = 30, vehicles: int = 4, others: int = 4) -> np.ndarray:
    """Rows ``frame id type x y z l w h heading``: full-length vehicles, partial and gappy others."""
    rows = []
    road = Road((rng.uniform(-50, 50), rng.uniform(-50, 50)), float(rng.uniform(-np.pi, np.pi)), 0.004)
    for k in range(vehicles + others):
        oid = 10 + 7 * k
        if k < vehicles:
            typ, frames = 1 + (k % 2), np.arange(num_frames)
        else:
            typ = int(rng.choice([3, 4, 5, 1]))
            a = int(rng.integers(0, num_frames - 3))
            frames = np.arange(a, int(rng.integers(a + 2, num_frames + 1)))
            if len(frames) > 5:
                frames = np.delete(frames, len(frames) // 2)
        s = rng.uniform(0, 30) + rng.uniform(1, 8) * 0.5 * frames
        xy = road.point(s, lane_offset(k % 3, 3))
        th = road.heading_at(s)
        for f, (x, y), h in zip(frames, xy, th):
            rows.append([f, oid, typ, round(x, 3), round(y, 3), 37.9, 4.2, 1.8, 1.5, round(float(h), 3)])
    rows.sort(key=lambda r: (r[0], r[1]))
    return np.array(rows, np.float64)


def write_apollo_txt(path: Path, rows: np.ndarray) -> ApolloFile:
    """Space-separated, no header, CRLF, ten columns (integers for frame, id and type)."""
    lines = [f"{int(r[0])} {int(r[1])} {int(r[2])} " + " ".join(repr(float(v)) for v in r[3:]) for r in rows]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode())
    return ApolloFile(path, rows)


def apollo_corrupt(path: Path, kind: str) -> int:
    """Rewrite an ApolloScape file malformed; returns the 1-based line of the problem."""
    lines = path.read_bytes().decode().split("\r\n")
    line = 5
    cells = lines[line - 1].split(" ")
    if kind == "missing_column":
        cells = cells[:9]
    elif kind == "unparsable":
        cells[3] = "x12"
    elif kind == "nan":
        cells[4] = "nan"
    elif kind == "inf":
        cells[3] = "-inf"
    elif kind == "duplicate":
        lines.insert(line, lines[line - 1])
        line += 1
    elif kind == "bad_type_value":
        cells[2] = "9"
    elif kind == "jump":  # one sample 5 km away: finite, corrupt
        cells[3] = repr(float(cells[3]) + 5000.0)
    elif kind == "huge_frame":  # a corrupt integer that would size terabytes of dense arrays
        cells[0] = "2000000000"
    else:
        raise ValueError(kind)
    if kind != "duplicate":
        lines[line - 1] = " ".join(cells)
    path.write_bytes("\r\n".join(lines).encode())
    return line


def main(argv: list[str] | None = None) -> None:
    """``python tests/fixtures_real.py av2 DIR [--n 200] [--split train] [--centerline none]``: a
    root of real-size Argoverse 2 fixture scenarios (about 60 tracks x 110 steps, 150 lane
    segments), e.g. for ``bench perf data --dataset argoverse2 --root DIR``."""
    import argparse

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("dataset", choices=["av2"])
    ap.add_argument("root", type=Path)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--split", default="train")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--centerline", choices=["all", "none"], default="all",
                    help="none: lanes with boundaries only, as in the released map archives")
    args = ap.parse_args(argv)
    write_av2_root(args.root, args.split, args.n, seed=args.seed, centerline=args.centerline)
    print(f"wrote {args.n} Argoverse 2 fixture scenarios under {args.root / args.split}")


if __name__ == "__main__":
    main()
