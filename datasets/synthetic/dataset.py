"""The embedded default dataset, ``synthetic`` (docs/METHOD.md §6): generated from a seed, no download.

Options (``DatasetOptions``): ``seed``; ``sizes[split]`` scenarios (None: train 2400, val 200,
test 300); ``limits_percentile``; ``extra``: ``num_scales`` (pre/suc dilations, default 6),
``lane_radius_m`` (lane graph radius around the target, default 70), ``segment_m`` (lane segment
length, default 2.5), ``max_neighbours`` (default 16), ``limits_scenes`` (how many of the first
train scenes the physical limits come from, default 400).

Physical limits come from the train split for every split: the noisy 50-frame tracks of all
vehicles on the map throughout the first ``limits_scenes`` train scenes (whatever the train split's
size), with the percentile rule of :mod:`trajrobust.datasets.limits`; they are the same scenes
whichever split is built (see :mod:`~trajrobust.datasets.synthetic.generator`).
"""

from __future__ import annotations

from typing import Any

from tqdm import tqdm

from trajrobust.datasets.base import Dataset, DatasetOptions, ScenarioSet, progress_off, register_dataset
from trajrobust.datasets.limits import PhysicalLimits
from trajrobust.datasets.scenario import LAT_NAMES
from trajrobust.datasets.synthetic.generator import GEN_VERSION, ROAD_MIX, WARMUP, generate, limits_of, track_sample
from trajrobust.datasets.synthetic.scenes import MIX, ExtractOptions

DEFAULT_SIZES = {"train": 2400, "val": 200, "test": 300}
PROGRESS_FROM = 500  # show a progress bar for splits at least this large
LIMITS_SCENES = 400  # the first train scenes whose vehicle tracks give the physical limits


_LIMITS: dict[tuple[int, int, float | None], PhysicalLimits] = {}  # within a process: (seed, scenes, pct)


def train_limits(seed: int, n_scenes: int, percentile: float | None) -> PhysicalLimits:
    """Limits of the first ``n_scenes`` train scenes of ``seed`` (regenerated once per process)."""
    key = (int(seed), int(n_scenes), percentile)
    if key not in _LIMITS:
        _LIMITS[key] = limits_of(track_sample(seed, "train", n_scenes), n_scenes, percentile)
    return _LIMITS[key]


@register_dataset
class SyntheticDataset(Dataset):
    """Simulated traffic on straight and curved multi-lane roads, intersections and merges."""

    name = "synthetic"
    version = str(GEN_VERSION)
    dt_s = 0.1
    t_hist = 20
    t_fut = 30
    splits = ("train", "val", "test")

    @staticmethod
    def size(split: str, opts: DatasetOptions) -> int:
        n = opts.sizes.get(split)
        n = DEFAULT_SIZES[split] if n is None else int(n)
        if n < 1:
            raise ValueError(f"synthetic dataset: size of split {split!r} must be >= 1, got {n}")
        return n

    @staticmethod
    def extract_options(opts: DatasetOptions) -> ExtractOptions:
        ex = opts.extra
        return ExtractOptions(radius_m=float(ex.get("lane_radius_m", 70.0)), segment_m=float(ex.get("segment_m", 2.5)),
                              num_scales=int(ex.get("num_scales", 6)), max_neighbours=int(ex.get("max_neighbours", 16)))

    def limits_scenes(self, opts: DatasetOptions) -> int:
        """Train scenes the limits come from: a fixed number, whatever the train split's size, so a
        preset's size cap never changes the limits (scene i is the same in every split size)."""
        n = int(opts.extra.get("limits_scenes", LIMITS_SCENES))
        if n < 1:
            raise ValueError(f"synthetic dataset: limits_scenes must be >= 1, got {n}")
        return n

    def fingerprint(self, split: str, opts: DatasetOptions) -> dict[str, Any]:
        return {"generator": "trajrobust-synthetic", "version": GEN_VERSION, "seed": int(opts.seed),
                "size": self.size(split, opts), "limits_scenes": self.limits_scenes(opts),
                "limits_percentile": opts.limits_percentile, "warmup_steps": WARMUP,
                "extract": vars(self.extract_options(opts)), "road_mix": ROAD_MIX, "maneuver_mix": MIX}

    def build(self, split: str, opts: DatasetOptions) -> ScenarioSet:
        if split not in self.splits:
            raise ValueError(f"synthetic dataset: unknown split {split!r}; splits: {', '.join(self.splits)}")
        n = self.size(split, opts)
        n_lim = self.limits_scenes(opts)
        # disable None: tqdm draws the bar on a terminal only (a log gets no escape codes)
        with tqdm(total=n, desc=f"synthetic {split}", disable=True if n < PROGRESS_FROM or progress_off() else None,
                  leave=False) as bar:
            scenarios, _, found = generate(opts.seed, split, n, self.extract_options(opts), bar)
        # always the first n_lim train scenes simulated on their own: a train split of another size
        # batches its scenes otherwise, which moves the limits in their last bits
        limits = train_limits(int(opts.seed), n_lim, opts.limits_percentile)
        return ScenarioSet(dataset=self.name, split=split, scenarios=scenarios, limits=limits, dt_s=self.dt_s,
                           t_hist=self.t_hist, t_fut=self.t_fut, has_map=True, report=_report(scenarios, found))


def _report(scenarios, found: dict[str, int]) -> dict[str, Any]:
    def count(values) -> dict[str, int]:
        out: dict[str, int] = {}
        for v in values:
            out[v] = out.get(v, 0) + 1
        return dict(sorted(out.items()))

    return {"maneuver": count(s.diagnostics["maneuver"] for s in scenarios),
            "road": count(s.diagnostics["road"] for s in scenarios),
            "lateral_label": count(LAT_NAMES[s.lat_label] for s in scenarios),
            "headway_labels": sum(1 for s in scenarios if s.headway_s == s.headway_s),
            "target_choice": dict(sorted(found.items()))}
