"""Argoverse 1 vector maps (``pruned_argoverse_<CITY>_<id>_vector_map.xml``, docs/DATASETS.md): parsed
once per process, cropped around the target to a LaneGCN lane graph.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from trajrobust.datasets.lanegraph import build_lane_graph
from trajrobust.datasets.raw import DatasetFormatError, list_files
from trajrobust.datasets.scenario import LaneGraph

MAP_NAME = re.compile(r"pruned_argoverse_([A-Z]+)_\d+_vector_map\.xml$")
DEFAULT_MAP_RADIUS_M = 80.0


# ----------------------------------------------------------------------------------------------
# Vector map

_MAPS: dict[str, dict[str, Any]] = {}  # xml path, size, mtime -> parsed city map (per process)


def _bool_tag(path: Path, lane: int, key: str, value: str) -> float:
    if value not in ("True", "False"):
        raise DatasetFormatError(path, None, f"lane {lane}: tag {key} is {value!r}, expected True or False",
                                 kind="bad map")
    return 1.0 if value == "True" else 0.0


def load_vector_map(path: Path) -> dict[str, Any]:
    """Parse an Argoverse 1 ``*_vector_map.xml`` with iterparse into flat arrays (cached per process)."""
    import xml.etree.ElementTree as ET

    st = path.stat()
    key = f"{path}\0{st.st_size}\0{st.st_mtime_ns}"  # a rewritten map file is parsed again
    if key in _MAPS:
        return _MAPS[key]
    nodes: dict[str, tuple[float, float]] = {}
    lane_ids, polylines, turn, control, inter = [], [], [], [], []
    pre, suc, left, right = [], [], [], []
    try:
        for _, el in ET.iterparse(path, events=("end",)):
            if el.tag == "node":
                a = el.attrib
                nodes[a["id"]] = (float(a["x"]), float(a["y"]))
                el.clear()
            elif el.tag == "way":
                lid = int(el.attrib["lane_id"])
                tags: dict[str, str] = {}
                refs: list[str] = []
                for child in el:
                    if child.tag == "nd":
                        refs.append(child.attrib["ref"])
                    elif child.tag == "tag":
                        k, v = child.attrib["k"], child.attrib["v"]
                        if k == "predecessor":
                            pre.append((len(lane_ids), int(v)))
                        elif k == "successor":
                            suc.append((len(lane_ids), int(v)))
                        else:
                            tags[k] = v
                try:
                    pts = np.array([nodes[r] for r in refs], np.float64)
                except KeyError as exc:
                    raise DatasetFormatError(path, None, f"lane {lid}: nd ref {exc.args[0]} names no earlier node",
                                             kind="bad map") from None
                if len(pts) < 2:
                    raise DatasetFormatError(path, None, f"lane {lid}: {len(pts)} nd point(s), need 2", kind="bad map")
                td = tags.get("turn_direction", "NONE")
                if td not in ("LEFT", "RIGHT", "NONE"):
                    raise DatasetFormatError(path, None, f"lane {lid}: turn_direction {td!r} is not LEFT, RIGHT or "
                                             "NONE", kind="bad map")
                turn.append((float(td == "LEFT"), float(td == "RIGHT")))
                control.append(_bool_tag(path, lid, "has_traffic_control", tags.get("has_traffic_control", "False")))
                inter.append(_bool_tag(path, lid, "is_intersection", tags.get("is_intersection", "False")))
                for side, out in (("l_neighbor_id", left), ("r_neighbor_id", right)):
                    v = tags.get(side, "None")
                    if v != "None":
                        out.append((len(lane_ids), int(v)))
                lane_ids.append(lid)
                polylines.append(pts)
                el.clear()
    except ET.ParseError as exc:
        raise DatasetFormatError(path, exc.position[0], f"not valid XML ({exc})", kind="unparsable") from None
    except (KeyError, ValueError) as exc:
        if isinstance(exc, DatasetFormatError):
            raise
        raise DatasetFormatError(path, None, f"bad node or way attribute ({type(exc).__name__}: {exc})",
                                 kind="bad map") from None
    from scipy.spatial import cKDTree

    from trajrobust.datasets.lanegraph import links_to_pairs

    ids = np.array(lane_ids, np.int64)

    def pairs(links: list[tuple[int, int]]) -> np.ndarray:
        a = np.array(links, np.int64).reshape(-1, 2)
        return links_to_pairs(ids, a[:, 0], a[:, 1])

    npts = np.array([len(p) for p in polylines], np.int64)
    pts = np.concatenate(polylines) if polylines else np.zeros((0, 2))
    parsed = {"lane_ids": ids, "pts": pts, "pt_lane": np.repeat(np.arange(len(ids)), npts),
              "offsets": np.concatenate([[0], np.cumsum(npts)]), "turn": np.array(turn).reshape(-1, 2),
              "control": np.array(control), "intersect": np.array(inter), "pre": pairs(pre), "suc": pairs(suc),
              "left": pairs(left), "right": pairs(right), "tree": cKDTree(pts) if len(pts) else None}
    _MAPS[key] = parsed
    return parsed


def crop_lane_graph(m: dict[str, Any], center: np.ndarray, radius_m: float, num_scales: int) -> LaneGraph:
    """Lane graph of the lanes with a centreline point within ``radius_m`` of ``center``."""
    if m["tree"] is None:
        return build_lane_graph([], *(np.zeros((2, 0), np.int64),) * 4, np.zeros((0, 2)), np.zeros(0), np.zeros(0),
                                num_scales)
    near = m["tree"].query_ball_point(center, radius_m)
    sel = np.unique(m["pt_lane"][np.asarray(near, np.int64)])
    local = np.full(len(m["lane_ids"]), -1, np.int64)
    local[sel] = np.arange(len(sel))

    def inside(p: np.ndarray) -> np.ndarray:
        li, lj = local[p[0]], local[p[1]]
        ok = (li >= 0) & (lj >= 0)
        return np.stack([li[ok], lj[ok]])

    off = m["offsets"]
    return build_lane_graph([m["pts"][off[i]:off[i + 1]] for i in sel], inside(m["pre"]), inside(m["suc"]),
                            inside(m["left"]), inside(m["right"]), m["turn"][sel], m["control"][sel],
                            m["intersect"][sel], num_scales)


def map_files(root: Path) -> dict[str, Path]:
    """City -> vector-map XML under ``<root>/map_files``."""
    out = {}
    for p in list_files(root / "map_files", "*_vector_map.xml"):
        m = MAP_NAME.search(p.name)
        if m:
            out[m.group(1)] = p
    return out
