"""The paper's Figures 2 and 3 from the store (matplotlib, Agg backend), each with the CSV of the
numbers it draws.

- ``fig2.png`` / ``fig2.csv``: benign vs adversarial history of the target and the predictions
  they cause, one panel per attack (rows: datasets), for the ``original`` model at the lowest seed.
  The scenario shown is, among the logged handful (:data:`schema.EXPORT_SCENARIOS`, the same for
  every defense), a typical one: the scenario whose prediction shift (mean distance between the
  benign and the attacked prediction) is the median of the handful, so the figure shows the usual
  effect rather than the most extreme (for example a vehicle coming to a stop, whose perceived
  heading a 1 m wiggle can reverse); positions are relative to the last benign observed point.
- ``fig3.png`` / ``fig3.csv``: bars of Original / Standard AT / SSAT under each test attack (the
  table metric of that attack), one panel per train attack (rows: datasets); error bars are the
  standard deviation over seeds; a missing value is drawn as no bar and labelled "missing".
- ``fig_mixup.png`` / ``fig_mixup.csv`` (only when the store holds Mixup-SSAT at two mixup ratios or
  more, e.g. from ``bench run --defense mixup-ssat --option mixup_ratio=R``): benign ADE vs robust
  error per ratio, the paper's robustness/accuracy knob, with reference points.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import numpy as np

from trajrobust.io import atomic_write_bytes, atomic_write_text
from trajrobust.report.data import ATTACKS3, TRAIN_ATTACKS3, ReportData, cell, fmt_csv
from trajrobust.report.tables import threat_model_note
from trajrobust.store import schema as S

FIG3_METHODS = ("original", "standard-at", "ssat")
SERIES = ("hist", "adv_hist", "fut", "pred_benign", "pred_adv")
STYLE = {"hist": dict(color="tab:blue", lw=2, label="benign history"),
         "adv_hist": dict(color="tab:red", lw=2, label="adversarial history"),
         "fut": dict(color="black", lw=1.5, ls=":", label="ground truth"),
         "pred_benign": dict(color="tab:blue", lw=1.5, ls="--", label="prediction (benign)"),
         "pred_adv": dict(color="tab:red", lw=1.5, ls="--", label="prediction (attacked)")}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _csv(fields: list[str], rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    return buf.getvalue()


def _save(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def pick_scenario(arrays: dict[str, np.ndarray]) -> int | None:
    """Index of the exported scenario with the median prediction shift (ties: first by id)."""
    if len(arrays.get("scenario_id", [])) == 0:
        return None
    shift = np.linalg.norm(arrays["pred_adv"] - arrays["pred_benign"], axis=-1).mean(-1)
    order = np.lexsort((arrays["scenario_id"], np.round(shift, 9)))  # ascending shift
    return int(order[(len(order) - 1) // 2])


def fig2_runs(data: ReportData) -> list[tuple[str, str]]:
    """The (run id, attack) pairs whose exported arrays Figure 2 draws: ``original``, first seed."""
    out = []
    for ds in data.datasets:
        seeds = data.seeds(ds)
        for attack in ATTACKS3:
            run = data.run_for(ds, "original", "none", seeds[0], attack) if seeds else None
            if run is not None:
                out.append((run, attack))
    return out


def fig2(data: ReportData, out: Path) -> list[Path]:
    """``fig2.png``/``.csv``: per dataset two rows, as the paper draws it: the observed history
    zoomed to the perturbation's scale (benign vs adversarial, frame markers), then the predictions
    they cause with the ground truth. One scenario per attack: the exported scenario with the median
    prediction shift (:func:`pick_scenario`); theta and the mean deviation in the caption."""
    plt = _plt()
    datasets = data.datasets or ["(none)"]
    fig, axes = plt.subplots(2 * len(datasets), len(ATTACKS3), figsize=(4.4 * len(ATTACKS3), 7.4 * len(datasets)),
                             squeeze=False)
    rows: list[dict[str, Any]] = []
    for i, ds in enumerate(datasets):
        seeds = data.seeds(ds) if data.datasets else []
        for j, attack in enumerate(ATTACKS3):
            top, bottom = axes[2 * i][j], axes[2 * i + 1][j]
            top.set_title(f"{ds}: {attack} attack, observed history", fontsize=10)
            bottom.set_title("predictions (3 s) and ground truth", fontsize=10)
            run = data.run_for(ds, "original", "none", seeds[0], attack) if seeds else None
            arrays = _export(data, run, attack)
            k = pick_scenario(arrays) if arrays else None
            if k is None:
                for ax in (top, bottom):
                    ax.text(0.5, 0.5, "missing", ha="center", va="center", transform=ax.transAxes)
                    ax.set_xticks([]), ax.set_yticks([])
                continue
            rows += draw_attack(top, bottom, arrays, k, {"dataset": ds, "attack": attack, "seed": seeds[0]})
    handles, labels = [], []
    for ax in axes.flat:
        h, lab = ax.get_legend_handles_labels()
        for a, b in zip(h, lab):
            if b not in labels:
                handles.append(a)
                labels.append(b)
    if handles:
        fig.legend(handles, labels, loc="lower center", ncol=5, fontsize=8, frameon=False)
    fig.suptitle("Figure 2: benign vs adversarial history (top, zoomed) and the predictions they cause "
                 "(bottom); original model" + _setting_suffix(data), fontsize=11)
    fig.tight_layout(rect=(0, 0.04, 1, 0.96))
    png = out / "fig2.png"
    _save(fig, png)
    plt.close(fig)
    path = out / "fig2.csv"
    atomic_write_text(path, _csv(["dataset", "attack", "seed", "scenario_id", "series", "t", "x_m", "y_m"],
                                 rows))
    return [png, path]


def draw_attack(top: Any, bottom: Any, arrays: dict[str, np.ndarray], k: int,
                label: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Draw exported scenario ``k`` as Figure 2 does (``top``: the observed histories in the frame of
    travel, lateral axis stretched; ``bottom``: the predictions and the ground truth, relative to the
    last benign observed point); returns the CSV rows of what it drew (``label`` prefixes each)."""
    rows: list[dict[str, Any]] = []
    origin = arrays["hist"][k][-1]
    sid = str(arrays["scenario_id"][k])
    travel = arrays["hist"][k][-1] - arrays["hist"][k][0]
    u = travel / max(float(np.linalg.norm(travel)), 1e-9)
    frame = np.array([[u[0], u[1]], [-u[1], u[0]]])  # rows: along travel, to the left
    for name in SERIES:
        xy = arrays[name][k] - origin
        for t, (x, y) in enumerate(xy):
            rows.append({**(label or {}), "scenario_id": sid, "series": name, "t": t, "x_m": fmt_csv(float(x)),
                         "y_m": fmt_csv(float(y))})
        if name in ("hist", "adv_hist"):
            # the top row in the frame of travel, its lateral axis stretched: a 1 m
            # perturbation on a 30 m history is otherwise invisible
            local = xy @ frame.T
            top.plot(local[:, 0], local[:, 1], marker=".", ms=4, **STYLE[name])
            bottom.plot(xy[:, 0], xy[:, 1], **STYLE[name])
            continue
        start = (arrays["adv_hist"] if name == "pred_adv" else arrays["hist"])[k][-1] - origin
        xy_draw = np.concatenate([start[None], xy])  # a future starts at its history's end
        bottom.plot(xy_draw[:, 0], xy_draw[:, 1], **STYLE[name])
    dev = np.linalg.norm(arrays["adv_hist"][k] - arrays["hist"][k], axis=-1)
    theta = float(arrays["theta"][k]) if "theta" in arrays else float("nan")
    top.set_xlabel(f"along the direction of travel (m)\n{sid}: theta {theta:.2f}, deviation mean "
                   f"{dev.mean():.2f} m, max {dev.max():.2f} m", fontsize=8)
    top.set_ylabel("lateral (m, stretched)")
    top.grid(alpha=0.3)
    bottom.set_xlabel("x (m), relative to the last observed benign position", fontsize=8)
    bottom.set_ylabel("y (m)")
    bottom.set_aspect("equal", adjustable="datalim")
    bottom.grid(alpha=0.3)
    return rows


def _export(data: ReportData, run_id: str | None, attack: str) -> dict[str, np.ndarray] | None:
    return None if run_id is None else data.source.export(run_id, attack)


def fig3(data: ReportData, out: Path) -> list[Path]:
    plt = _plt()
    datasets = data.datasets or ["(none)"]
    fig, axes = plt.subplots(len(datasets), len(TRAIN_ATTACKS3),
                             figsize=(4.4 * len(TRAIN_ATTACKS3), 3.4 * len(datasets)),
                             squeeze=False)
    rows: list[dict[str, Any]] = []
    width = 0.26
    colors = {"original": "tab:gray", "standard-at": "tab:orange", "ssat": "tab:green"}
    for i, ds in enumerate(datasets):
        for j, ta in enumerate(TRAIN_ATTACKS3):
            ax = axes[i][j]
            for m, method in enumerate(FIG3_METHODS):
                xs, means, stds = [], [], []
                for a_i, attack in enumerate(ATTACKS3):
                    st = (cell(data, ds, method, S.table_value_metric(attack),
                               train_attack=None if method == "original" else ta) if data.datasets else None)
                    x = a_i + (m - 1) * width
                    rows.append({"dataset": ds, "train_attack": ta, "test_attack": attack,
                                 "method": data.facts.label(method), "defense": method,
                                 "metric": S.TABLE_METRIC[attack], "n_seeds": st.n if st else 0,
                                 "mean": fmt_csv(st.mean if st else None), "std": fmt_csv(st.std if st else None)})
                    if st is None or st.missing:
                        ax.text(x, 0, "missing", rotation=90, ha="center", va="bottom", fontsize=7)
                        continue
                    xs.append(x)
                    means.append(st.mean)
                    stds.append(st.std or 0.0)
                ax.bar(xs, means, width, yerr=stds, color=colors[method], label=data.facts.label(method), capsize=2)
            ax.set_xticks(range(len(ATTACKS3)), [f"{a} attack" for a in ATTACKS3], fontsize=8)
            ax.set_title(f"{ds}: trained under the {ta} attack", fontsize=10)
            ax.set_ylabel("error under attack (m)")
            ax.axhline(0, color="black", lw=0.5)
            ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Figure 3: Original / Standard AT / SSAT under each test attack" + _setting_suffix(data), fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    png = out / "fig3.png"
    _save(fig, png)
    plt.close(fig)
    path = out / "fig3.csv"
    atomic_write_text(path, _csv(["dataset", "train_attack", "test_attack", "method", "defense", "metric", "n_seeds",
                                  "mean", "std"], rows))
    return [png, path]


MIXUP_REFERENCE = ("original", "standard-at", "ssat")


def _robust_and_benign(row: Any) -> tuple[float, float]:
    """(benign ADE, robust error = mean of the three Table 2 attack metrics) of one run row."""
    benign = float(row.get(S.benign_metric("ade"), float("nan")))
    robust = float(np.mean([float(row.get(S.table_value_metric(a), float("nan"))) for a in ATTACKS3]))
    return benign, robust


def mixup_sweep(data: ReportData) -> list[dict[str, Any]]:
    """Mixup-SSAT per mixup ratio (the default runs of the tables and the option runs of a sweep,
    e.g. ``bench run --defense mixup-ssat --option mixup_ratio=4``), each on the (seed, train
    attack, dataset) triples that every ratio has, with Original, Standard AT and SSAT on the same."""
    rows: dict[float, dict[tuple[str, int, str], Any]] = {}  # ratio -> (dataset, seed, train attack) -> run
    mixup = [r for r in data.cells.to_dict("records") if r["defense"] == "mixup-ssat"]
    mixup += [r for r in data.option_runs.to_dict("records") if r.get("defense") == "mixup-ssat"]
    for r in mixup:
        cfg = (data.source.config(str(r["run_id"])) or {}).get("spec") or {}
        ratio = (cfg.get("defense_config") or {}).get("mixup_ratio")
        if ratio is not None:
            rows.setdefault(float(ratio), {})[(str(r["dataset"]), int(r["seed"]), str(r["train_attack"]))] = r
    if len(rows) < 2:
        return []
    common = sorted(set.intersection(*(set(v) for v in rows.values())))
    out = []
    for ratio, by_pair in sorted(rows.items()):
        vals = [_robust_and_benign(by_pair[p]) for p in common]
        out.append({"series": "mixup-ssat", "mixup_ratio": ratio, "pairs": len(common),
                    "benign_ade": float(np.mean([v[0] for v in vals])) if vals else None,
                    "robust_error": float(np.mean([v[1] for v in vals])) if vals else None})
    for defense in MIXUP_REFERENCE:
        vals = []
        for ds, seed, ta in common:
            r = data._row(ds, defense, "none" if defense == "original" else ta, seed)
            if r is not None:
                vals.append(_robust_and_benign(r.to_dict()))
        if vals:
            out.append({"series": defense, "mixup_ratio": None, "pairs": len(vals),
                        "benign_ade": float(np.mean([v[0] for v in vals])),
                        "robust_error": float(np.mean([v[1] for v in vals]))})
    return out


def fig_mixup(data: ReportData, out: Path) -> list[Path]:
    """``fig_mixup.png``/``.csv``: benign ADE vs robust error per mixup ratio (the paper's
    robustness/accuracy knob), only when the store holds Mixup-SSAT at two ratios or more."""
    rows = mixup_sweep(data)
    if not rows:
        return []
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.2, 4.0))
    sweep = [r for r in rows if r["series"] == "mixup-ssat"]
    ax.plot([r["benign_ade"] for r in sweep], [r["robust_error"] for r in sweep], "-o", color="tab:purple",
            label="Mixup-SSAT")
    # a flat sweep's points sit within a few centimetres: labels in a column to the right, with leaders
    for i, r in enumerate(sweep):
        ax.annotate(f"ratio {r['mixup_ratio']:g}", (r["benign_ade"], r["robust_error"]), textcoords="axes fraction",
                    xytext=(0.30, 0.62 - 0.07 * i), fontsize=8, color="tab:purple",
                    arrowprops={"arrowstyle": "-", "color": "tab:purple", "lw": 0.6, "alpha": 0.7})
    for r, marker in zip([r for r in rows if r["series"] != "mixup-ssat"], ("s", "^", "D")):
        ax.plot([r["benign_ade"]], [r["robust_error"]], marker, label=data.facts.label(r["series"]))
    ax.set_xlabel("benign ADE (m)")
    ax.set_ylabel("robust error (m, mean of the three attacks)")
    ax.set_title(f"Mixup ratio: accuracy vs robustness ({sweep[0]['pairs']} seed x train-attack cells)", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = out / "fig_mixup.png"
    _save(fig, png)
    plt.close(fig)
    path = out / "fig_mixup.csv"
    atomic_write_text(path, _csv(["series", "mixup_ratio", "pairs", "benign_ade", "robust_error"],
                                 [{**r, "benign_ade": fmt_csv(r["benign_ade"]), "robust_error": fmt_csv(r["robust_error"]),
                                   "mixup_ratio": "" if r["mixup_ratio"] is None else f"{r['mixup_ratio']:g}"}
                                  for r in rows]))
    return [png, path]


def write_figures(data: ReportData, out: str | Path) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return fig2(data, out) + fig3(data, out) + fig_mixup(data, out)


def _setting_suffix(data: ReportData) -> str:
    """``; default setting`` where the runs name their evaluation setting (earlier runs: nothing,
    so their figures rebuild byte for byte)."""

    return f"; {data.setting} setting" if threat_model_note(data) else ""
