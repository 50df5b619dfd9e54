"""``table_certified.md`` / ``.csv`` and ``fig_certified.png``: the certified bounds of ``bench certify``
beside the attacks' empirical numbers, written only when the report holds certify runs.

Rows are Table 2's defenses; the numbers are each entry's ``certified`` block
(:func:`trajrobust.report.certified.certified_block`), so the table, the cards and the site show
one computation. Beside them, the defense's attacked ADE under the default ADE attack: Table 2's
own cell (every seed; a defense trained under an attack: the mean over the three train attacks).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from trajrobust.io import atomic_write_text
from trajrobust.report.certified import certified_block
from trajrobust.report.data import MISSING, ReportData, Stat, cell, fmt_csv
from trajrobust.report.figures import _plt, _save
from trajrobust.report.tables import Table, _csv_row, table2_metric, table2_rows


def _text(per_seed: dict[str, float | None]) -> str:
    """mean ± std over seeds, "inf" where some seed's bound is not finite."""
    vals = list(per_seed.values())
    return "inf" if any(v is None for v in vals) else Stat.of(vals).text()


def _bound_fields(per_seed: dict[str, float | None]) -> dict[str, Any]:
    """A bound's CSV n_seeds, mean and std (not finite on some seed: mean ``inf``)."""
    vals = list(per_seed.values())
    if any(v is None for v in vals):
        return {"n_seeds": len(vals), "mean": "inf", "std": ""}
    st = Stat.of(vals)
    return {"n_seeds": st.n, "mean": fmt_csv(st.mean), "std": fmt_csv(st.std)}


def _trained(data: ReportData, defense: str, block: dict[str, Any]) -> str:
    """Which of a defense's models were certified, and on which seeds."""
    tas = ", ".join(block["train_attacks"]) if data.facts.uses_train_attack(defense) else "—"
    return f"{tas}; seeds {','.join(map(str, block['seeds']))}"


def _note(block: dict[str, Any]) -> str:
    t = int(block.get("t_hist") or 0)
    return (f"Certified bounds of each defense's median-smoothed model (`bench certify`, docs/CERTIFIED.md): noise "
            f"sigma {block['sigma_m']:g} m on the target's observed history, N = {block['samples']} noisy passes per "
            f"scenario, alpha {block['alpha']:g} per scenario (split over both sides of every output coordinate), "
            f"{block['scenarios']} scenarios of the evaluation subset per model. ADE bound: the mean over seeds and "
            "scenarios of the certified upper bound of the smoothed model's ADE under every perturbation of the "
            "whole observed history with l2 norm at most r (inf: some scenario has no finite bound there); within "
            f"{block['within_m']:g} m: the share of scenarios whose bound is at most that. The l2 radius is of the "
            f"whole history: the threat model's 1 m per-frame bound reaches sqrt(T) = {math.sqrt(t):.2f} m in l2 over "
            f"its T = {t} observed frames, beyond every radius here, so the attacked ADE beside it (Table 2's ADE "
            "attack cell) is not bounded by these; the physical limits are not certified. Smoothed and base benign "
            "ADE: the smoothed and the base model on the certified scenarios. Defenses trained under an attack: the "
            f"mean over the train attacks certified (column 2). {MISSING} = not certified.")


def render(data: ReportData, provenance: str = "") -> tuple[str, str]:
    """(the Markdown, the tidy CSV) of every dataset with certify runs."""
    lines = ["# Certified robustness by median smoothing, beside the empirical attack", ""]
    csv_rows: list[dict[str, Any]] = []
    facts = data.facts
    for ds in sorted({d["dataset"] for d in data.certified}):
        blocks = {d: certified_block(data, ds, d) for d in table2_rows(data)}
        first = next((b for b in blocks.values() if b), None)
        if first is None:  # certify runs of defenses outside Table 2 only
            continue
        radii, within = list(first["radii"]), first["within_m"]
        header = ["Defense", "Certified (train attacks; seeds)"]
        header += [h for r in radii for h in (f"r = {r} m: ADE bound (m)", f"r = {r} m: within {within:g} m")]
        header += ["Smoothed benign ADE (m)", "Base benign ADE (m)", "Attacked ADE, ADE attack (Table 2, m)"]
        lines += [f"## {ds} (preset {data.preset})", "", _note(first), "",
                  "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        for d, b in blocks.items():
            empirical = cell(data, ds, d, table2_metric("ade"))
            tas = "mean" if facts.uses_train_attack(d) else "none"
            csv_rows.append(_csv_row(facts, "table_certified", ds, d, tas, "ade", "ade", "attack", empirical))
            if b is None:
                lines.append("| " + " | ".join([facts.label(d), MISSING, *[MISSING] * (2 * len(radii) + 2),
                                                empirical.text()]) + " |")
                continue
            row = [facts.label(d), _trained(data, d, b)]
            certified = "+".join(b["train_attacks"])
            for r in radii:
                at = b["radii"][r]
                row += [_text(at["per_seed"]), Stat.of(at["certified_within_per_seed"].values()).text()]
                csv_rows += [{**_csv_row(facts, "table_certified", ds, d, certified, f"r{r}", "ade_upper", "certified",
                                         Stat.of([])), **_bound_fields(at["per_seed"])},
                             _csv_row(facts, "table_certified", ds, d, certified, f"r{r}", "certified_within",
                                      "certified", Stat.of(at["certified_within_per_seed"].values()))]
            for kind in ("smoothed", "base"):
                st = Stat.of(b[f"benign_ade_{kind}"]["per_seed"].values())
                row.append(st.text())
                csv_rows.append(_csv_row(facts, "table_certified", ds, d, certified, "none", "ade", kind, st))
            lines.append("| " + " | ".join([*row, empirical.text()]) + " |")
        lines.append("")
    if provenance:
        lines += [f"_{provenance}_", ""]
    table = Table("table_certified", "", [], [], csv_rows, model=data.model)
    return "\n".join(lines), table.csv()


def fig_certified(data: ReportData, out: Path) -> list[Path]:
    """``fig_certified.png``: per dataset, the certified ADE bound against the l2 radius, one line per
    certified defense, and its attacked ADE (Table 2's ADE attack cell) as a marker at the threat
    model's l2 reach, sqrt(T) x the per-frame bound (where that attack's perturbations lie)."""
    plt = _plt()
    datasets = sorted({d["dataset"] for d in data.certified})
    fig, axes = plt.subplots(1, len(datasets), figsize=(6.4 * len(datasets), 4.4), squeeze=False)
    for ax, ds in zip(axes[0], datasets):
        reach = None
        for d in table2_rows(data):
            b = certified_block(data, ds, d)
            if b is None:
                continue
            radii = sorted(b["radii"], key=float)
            ys = [b["radii"][r]["ade_upper"] for r in radii]
            unbounded = [r for r, y in zip(radii, ys) if y is None]  # no point: said in the legend
            label = data.facts.label(d) + (f" (no finite bound at r = {', '.join(unbounded)} m)" if unbounded else "")
            line, = ax.plot([float(r) for r in radii], [math.nan if y is None else y for y in ys], marker="o",
                            label=label)
            eps = next((x.get("eval_budget") or {} for x in data.certified if x["dataset"] == ds), {}).get("eps_m")
            empirical = cell(data, ds, d, table2_metric("ade"))
            if eps and not empirical.missing:
                reach = math.sqrt(int(b["t_hist"])) * float(eps)
                ax.plot([reach], [empirical.mean], marker="X", markersize=9, linestyle="none", color=line.get_color())
        if reach is not None:
            ax.axvline(reach, color="0.6", linestyle=":", linewidth=1)
            ax.annotate("ADE attack (X), at the per-frame\nbound's l2 reach", (reach, ax.get_ylim()[1]),
                        ha="right", va="top", fontsize=8, color="0.3")
        ax.set_title(f"{ds}: certified ADE bound of the smoothed model")
        ax.set_xlabel("l2 radius of the whole history perturbation (m)")
        ax.set_ylabel("ADE (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    path = out / "fig_certified.png"
    _save(fig, path)
    plt.close(fig)
    return [path]


def write_certified_report(data: ReportData, out: Path, provenance: str = "") -> list[Path]:
    """``table_certified.md``, ``.csv`` and ``fig_certified.png`` when ``data`` holds certify runs (else nothing)."""
    if not data.certified:
        return []
    md, csv = render(data, provenance)
    atomic_write_text(out / "table_certified.md", md)
    atomic_write_text(out / "table_certified.csv", csv)
    return [out / "table_certified.md", out / "table_certified.csv", *fig_certified(data, out)]
