"""What one ``bench matrix`` call asked for (:class:`MatrixConfig`) and each cell's run config from it;
its JSON form travels to worker processes and Slurm jobs."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from trajrobust.matrix.grid import ALL_DEFENSES, PAPER_TRAIN_ATTACKS
from trajrobust.registry import ATTACKS, DATASETS, DEFAULT_PREDICTOR, DEFENSES
from trajrobust.cachepaths import DEFAULT_CACHE

# ---------------------------------------------------------------------------------------------
# Configuration and tasks

@dataclass
class MatrixConfig:
    dataset: str = "synthetic"
    root: Path | None = None
    model: str = DEFAULT_PREDICTOR  # the predictor every cell trains (bench matrix --models runs one grid each)
    defenses: list[str] = field(default_factory=lambda: list(ALL_DEFENSES))
    train_attacks: list[str] = field(default_factory=lambda: list(PAPER_TRAIN_ATTACKS))
    test_attacks: list[str] = field(default_factory=lambda: list(PAPER_TRAIN_ATTACKS))
    preset: str = "quick"
    seeds: list[int] = field(default_factory=lambda: [0])
    device: str = "cpu"
    cache_dir: Path = Path(DEFAULT_CACHE)
    tracking_uri: str | None = None
    executor: str = "auto"  # "process" with one worker per free core on a CPU, else "sequential"
    jobs: int = 0  # 0 = cores // threads
    threads: int | None = None  # None = the preset's torch_threads
    label_fraction: float | None = None
    on_error: str = "raise"
    split_names: tuple[str, str, str] | None = None
    success_tau_m: float = 0.5
    overrides: list[str] = field(default_factory=list)  # preset overrides (bench run's --set)
    progress: bool = True
    # submitit
    submitit_folder: Path | None = None  # default <cache>/submitit
    timeout_min: int = 720
    slurm_partition: str | None = None
    gpus_per_node: int = 0
    slurm_extra: dict[str, Any] = field(default_factory=dict)


def run_config(mc: MatrixConfig, seed: int, threads: int):
    from trajrobust.runner import RunConfig

    return RunConfig(dataset=mc.dataset, root=mc.root, model=mc.model, test_attacks=list(mc.test_attacks), preset=mc.preset,
                     seed=seed, device=mc.device, cache_dir=Path(mc.cache_dir).resolve(),
                     label_fraction=mc.label_fraction, on_error=mc.on_error, split_names=mc.split_names,
                     success_tau_m=mc.success_tau_m, progress=False, threads=threads,
                     overrides=list(mc.overrides))


def _config_to_json(cfg) -> dict[str, Any]:
    d = asdict(cfg)
    for k in ("root", "cache_dir", "export_dir"):
        if d.get(k) is not None:
            d[k] = str(d[k])
    if d.get("split_names") is not None:
        d["split_names"] = list(d["split_names"])
    return d


def _config_from_json(d: dict[str, Any]):
    from trajrobust.runner import RunConfig

    d = dict(d)
    for k in ("root", "cache_dir", "export_dir"):
        if d.get(k) is not None:
            d[k] = Path(d[k])
    if d.get("split_names") is not None:
        d["split_names"] = tuple(d["split_names"])
    return RunConfig(**d)


def plugin_modules(dataset: str, defenses: list[str], attacks: list[str]) -> list[str]:
    """Modules outside the package that registered the dataset, defenses and attacks a matrix uses
    in this process (e.g. a script's own plugin): workers import them so that they see the same
    registries. A preset such a module adds to ``PRESETS`` travels with it."""

    objs = [DATASETS.get(dataset)] + [DEFENSES.get(d) for d in defenses] + [ATTACKS.get(a) for a in attacks]
    mods = {getattr(o, "__module__", "") or "" for o in objs}
    return sorted(m for m in mods if m and not m.startswith("trajrobust") and m != "__main__")
