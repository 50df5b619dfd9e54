"""Scene generation: one road map, population and simulated scenario per (seed, split, index).

Every scene draws from its own random stream, ``SeedSequence([seed, split code, index, version])``,
and the simulation itself draws nothing, so scene ``i`` of a split is the same whatever the split's
size or batching (a 96-scenario train split is a prefix of the 2400 one) and splits never share a
scene. Scenes are simulated CHUNK at a time in one vectorised run.
"""

from __future__ import annotations

from typing import Iterable, Iterator

import numpy as np

from trajrobust.datasets.limits import PhysicalLimits, limits_from_tracks
from trajrobust.datasets.scenario import Scenario
from trajrobust.datasets.synthetic.intersection import intersection_map
from trajrobust.datasets.synthetic.lanegraph import dilate_many
from trajrobust.datasets.synthetic.population import Population, populate
from trajrobust.datasets.synthetic.roads import RoadMap, merge_map, road_map
from trajrobust.datasets.synthetic.scenes import T_FUT, T_HIST, ExtractOptions, make_scenario, scene_truth
from trajrobust.datasets.synthetic.traffic import DT_S, SimRecord, simulate

GEN_VERSION = 3  # bump whenever generated content changes: it is part of the seed and the cache key
WARMUP = 30  # steps simulated before the recorded 50
STEPS = WARMUP + T_HIST + T_FUT
SPLIT_CODE = {"train": 0, "val": 1, "test": 2}
ROAD_MIX = {"straight": 0.2, "curve": 0.3, "intersection": 0.35, "merge": 0.15}
CHUNK = 128  # scenes per vectorised simulation
GROUP = 1024  # scenes whose populations are sorted by size before chunking (less padding)


def scene_rng(seed: int, split: str, index: int) -> np.random.Generator:
    if split not in SPLIT_CODE:
        raise ValueError(f"synthetic dataset: unknown split {split!r}; splits: {', '.join(SPLIT_CODE)}")
    return np.random.default_rng(np.random.SeedSequence([int(seed) % 2 ** 63, SPLIT_CODE[split], int(index),
                                                         GEN_VERSION]))


def new_scene(rng: np.random.Generator) -> tuple[RoadMap, Population]:
    kind = str(rng.choice(list(ROAD_MIX), p=list(ROAD_MIX.values())))
    if kind == "intersection":
        road = intersection_map(rng)
    elif kind == "merge":
        road = merge_map(rng)
    else:
        road = road_map(rng, kind)
    return road, populate(rng, road, WARMUP)


def _chunks(items: list[int], n: int) -> Iterator[list[int]]:
    for i in range(0, len(items), n):
        yield items[i:i + n]


def simulate_scenes(seed: int, split: str, indices: Iterable[int]
                    ) -> Iterator[tuple[list[int], list[np.random.Generator], list[RoadMap], list[Population], SimRecord]]:
    """Chunks of (indices, their random streams, maps, populations, simulation record).

    Scenes with similar vehicle counts share a chunk (every scene gets as many vehicle slots as
    the largest), so chunks come in no particular index order; results do not depend on it.
    """
    for group in _chunks(list(indices), GROUP):
        rngs = {i: scene_rng(seed, split, i) for i in group}
        scenes = {i: new_scene(rngs[i]) for i in group}
        order = sorted(group, key=lambda i: (len(scenes[i][1]), i))
        for chunk in _chunks(order, CHUNK):
            roads, pops = [scenes[i][0] for i in chunk], [scenes[i][1] for i in chunk]
            yield chunk, [rngs[i] for i in chunk], roads, pops, simulate(roads, pops, STEPS)


def generate(seed: int, split: str, n: int, opts: ExtractOptions, progress=None, keep_tracks: int = 0
             ) -> tuple[list[Scenario], list[np.ndarray], dict[str, int]]:
    """``n`` scenarios of ``split``; for the first ``keep_tracks`` scenes the noisy 50-frame tracks
    of every vehicle on the map throughout ((V_full, 50, 2) per scene, for physical limits); and
    how often the target choice fell back."""
    scenarios: dict[int, Scenario] = {}
    tracks: dict[int, np.ndarray] = {}
    found: dict[str, int] = {}
    for chunk, rngs, roads, pops, rec in simulate_scenes(seed, split, range(n)):
        graphs = []
        for k, idx in enumerate(chunk):
            sc, truth, sel = make_scenario(f"synthetic-{split}-{idx}", roads[k], pops[k], rec, k, WARMUP, rngs[k],
                                           opts, dilate=False)
            graphs.append(sc.lanes)
            scenarios[idx] = sc
            if idx < keep_tracks:
                tracks[idx] = truth.noisy[truth.full]
            found[sel["found"]] = found.get(sel["found"], 0) + 1
        dilate_many(graphs, opts.num_scales)
        if progress is not None:
            progress.update(len(chunk))
    return [scenarios[i] for i in range(n)], [tracks[i] for i in range(min(n, keep_tracks))], found


def track_sample(seed: int, split: str, n: int) -> list[np.ndarray]:
    """The same noisy full tracks :func:`generate` returns, without building scenarios."""
    tracks = []
    for chunk, rngs, roads, pops, rec in simulate_scenes(seed, split, range(n)):
        for k in range(len(chunk)):
            truth = scene_truth(roads[k], rec, k, len(pops[k]), WARMUP, rngs[k])
            tracks.extend(truth.noisy[truth.full])
    return tracks


def limits_of(tracks: list[np.ndarray], n_scenes: int, percentile: float | None) -> PhysicalLimits:
    """Limits over ``tracks`` (a list of (T, 2) tracks) of the first ``n_scenes`` train scenes."""
    how = "max" if percentile is None else f"p{percentile:g}"
    return limits_from_tracks(tracks, [DT_S] * len(tracks), percentile=percentile,
                              source=f"{how} over {len(tracks)} vehicle tracks of the first {n_scenes} train scenes")
