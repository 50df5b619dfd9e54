"""Tracker-noise calibration: per-frame motion statistics of real and synthetic vehicle tracks.

Prints, for each source, the median, p90 and p99 of the five per-frame quantities of
:func:`trajrobust.datasets.limits.motion_profile` (speed m/s, |lon acc| and |lat acc| m/s^2,
|lon jerk| and |lat jerk| m/s^3), and the ratios of the synthetic medians to the calibration
targets written in ``datasets/synthetic/scenes.py`` (``NOISE_TARGET_2HZ``, ``NOISE_TARGET_10HZ``).
docs/NOISE.md explains the sources, the resampling and the chosen constants.

Sources (read-only; nothing is copied):

* ApolloScape train-split vehicle tracks (types 1 and 2), 2 Hz: exactly the adapter's limit
  tracks (``datasets/apolloscape.py`` ``parse``: each run of >= 4 consecutive vehicle frames a
  track, dt 0.5 s), over the files whose ``split_of`` is ``train``.
* The Argoverse 1 sample scenario, 10 Hz nominal: rows read with the adapter's ``read_csv``, frames
  ranked by unique TIMESTAMP, each run of >= 4 consecutive frames of a track resampled to its own
  mean step with the adapter's ``resample_uniform`` (as ``datasets/argoverse1.py`` ``parse`` does
  for AGENT and AV), grouped by OBJECT_TYPE. OTHERS is every other tracked object (the format
  does not say which are vehicles).
* The synthetic world's noisy vehicle tracks (``generator.track_sample``: every vehicle on the
  map for all 50 frames), at 10 Hz and taken every 5th frame (2 Hz, dt 0.5 s).

Usage: ``python3 scripts/noise_calibration.py [--scenes 256] [--seed 0]``. Deterministic.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import trajrobust  # noqa: F401  (first: it holds the CPU kernels to AVX2 before numpy and torch load)
import numpy as np

from trajrobust.datasets import apolloscape, argoverse1
from trajrobust.datasets.limits import LIMIT_NAMES, motion_profile
from trajrobust.datasets.synthetic import generator, scenes

APOLLO_ROOT = Path("/work/shared/data/apolloscape")
AV1_SAMPLE = Path("/work/shared/samples/argoverse1_34586.csv")
PCTS = (50, 90, 99)


def per_frame(tracks: list[np.ndarray], dts: list[float]) -> dict[str, np.ndarray]:
    """Every per-frame value of each quantity over ``tracks`` (each with its own step)."""
    out: dict[str, list[np.ndarray]] = {k: [] for k in LIMIT_NAMES}
    for xy, dt in zip(tracks, dts):
        if len(xy) < 4:
            continue
        prof = motion_profile(np.asarray(xy, np.float64), float(dt))
        for k in LIMIT_NAMES:
            out[k].append(prof[k])
    return {k: np.concatenate(v) for k, v in out.items()}


def apollo_tracks(root: Path) -> tuple[list[np.ndarray], list[float], int]:
    files = [p for p in sorted((root / "prediction_train").glob("*.txt")) if apolloscape.split_of(p.name) == "train"]
    ctx = apolloscape.Context(root=root, lanes=False, stride=10 ** 9)  # one window per file: tracks only wanted
    tracks: list[np.ndarray] = []
    dts: list[float] = []
    for p in files:
        res = apolloscape.parse(p, ctx)
        tracks += res.tracks
        dts += res.dts
    return tracks, dts, len(files)


def argoverse_tracks(path: Path) -> dict[str, tuple[list[np.ndarray], list[float]]]:
    """AV, AGENT and OTHERS tracks of one scenario, resampled as ``argoverse1.parse`` resamples."""
    c = argoverse1.read_csv(path)
    uniq_ts, frame = np.unique(c["ts"], return_inverse=True)
    pos = np.full((len(c["track_ids"]), len(uniq_ts), 2), np.nan)
    pos[c["track"], frame] = c["xy"]
    ttype = c["type"][np.unique(c["track"], return_index=True)[1]]  # per-track type from its first row
    out: dict[str, tuple[list[np.ndarray], list[float]]] = {t: ([], []) for t in argoverse1.OBJECT_TYPES}
    for k in range(len(pos)):
        for a, b in argoverse1._runs(np.isfinite(pos[k, :, 0])):
            if b - a >= 4:
                xy, step = argoverse1.resample_uniform(uniq_ts[a:b], pos[k, a:b])
                out[str(ttype[k])][0].append(xy)
                out[str(ttype[k])][1].append(step)
    return out


def row(name: str, tracks: list[np.ndarray], dts: list[float]) -> tuple[str, dict[str, np.ndarray]]:
    vals = per_frame(tracks, dts)
    n_frames = sum(len(t) for t in tracks)
    cells = " | ".join(" ".join(f"{v:>7.4g}" for v in np.percentile(vals[k], PCTS)) for k in LIMIT_NAMES)
    return f"| {name:<36} | {len(tracks):>6} | {n_frames:>6} | {cells} |", vals


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", type=int, default=256, help="synthetic train scenes (default 256)")
    ap.add_argument("--seed", type=int, default=0, help="synthetic seed (default 0, the dataset default)")
    args = ap.parse_args()

    head = " | ".join(f"{k + ' p50 p90 p99':>23}" for k in LIMIT_NAMES)
    print(f"| {'source':<36} | {'tracks':>6} | {'frames':>6} | {head} |")
    print("|" + "|".join("-" * (w + 2) for w in (36, 6, 6) + (23,) * len(LIMIT_NAMES)) + "|")
    medians: dict[str, dict[str, float]] = {}

    def emit(name, tracks, dts):
        line, vals = row(name, tracks, dts)
        print(line)
        medians[name] = {k: float(np.median(v)) for k, v in vals.items()}

    tr, dts, n_files = apollo_tracks(APOLLO_ROOT)
    emit("ApolloScape train vehicles 2 Hz", tr, dts)
    av = argoverse_tracks(AV1_SAMPLE)
    steps = Counter(round(s, 4) for t in av.values() for s in t[1])
    for t in ("AV", "AGENT", "OTHERS"):
        emit(f"Argoverse 1 {AV1_SAMPLE.stem.split('_')[-1]} {t} 10 Hz", *av[t])
    tracked = (av["AGENT"][0] + av["OTHERS"][0], av["AGENT"][1] + av["OTHERS"][1])
    emit("Argoverse 1 AGENT+OTHERS 10 Hz", *tracked)
    syn = generator.track_sample(args.seed, "train", args.scenes)
    emit("synthetic noisy 10 Hz", syn, [generator.DT_S] * len(syn))
    emit("synthetic noisy every 5th frame 2 Hz", [t[::5] for t in syn], [5 * generator.DT_S] * len(syn))

    print(f"\nApolloScape: {n_files} train-split files; Argoverse 1 resampled steps "
          f"{min(steps):.4f}-{max(steps):.4f} s; synthetic: seed {args.seed}, {args.scenes} train scenes, "
          f"GEN_VERSION {generator.GEN_VERSION}")
    print(f"noise: NOISE_LON_M {scenes.NOISE_LON_M}, NOISE_LAT_M {scenes.NOISE_LAT_M}, "
          f"NOISE_AR_M {scenes.NOISE_AR_M}, NOISE_RHO {scenes.NOISE_RHO}")
    for label, syn_name, target in (("2 Hz (target: ApolloScape)", "synthetic noisy every 5th frame 2 Hz",
                                     scenes.NOISE_TARGET_2HZ),
                                    ("10 Hz (check: Argoverse 1 AGENT+OTHERS)", "synthetic noisy 10 Hz",
                                     scenes.NOISE_TARGET_10HZ)):
        parts = ", ".join(f"{k} {medians[syn_name][k]:.3g} / {v:.3g} = {medians[syn_name][k] / v:.2f}"
                          for k, v in target.items())
        print(f"synthetic median / target, {label}: {parts}")


if __name__ == "__main__":
    main()
