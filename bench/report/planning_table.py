"""``table_planning``: what each attack does to the road, per defense (lane invasion and off-road
rates at 1, 2 and 3 s; the rule is :mod:`trajrobust.planning`'s, documented in docs/PLANNING.md)."""

from __future__ import annotations

from trajrobust.planning import PlanningRule, horizon_label
from trajrobust.report.data import ATTACK_HEAD, ATTACKS3, MISSING, ReportData, Stat, cell
from trajrobust.report.tables import Table, _csv_row, paper_rows
from trajrobust.store import schema as S


def _percent(stats: list[Stat]) -> str:
    """``57 / 87 / 86`` (percent, mean over train attacks and seeds) with missing horizons as —."""
    return " / ".join(MISSING if s.missing else f"{100 * s.mean:.0f}" for s in stats)


def table_planning(data: ReportData, rule: PlanningRule | None = None) -> Table:
    rule = rule or PlanningRule()
    hs = [horizon_label(h) for h in rule.horizons_s]
    span = "/".join(h[:-1] for h in hs) + " s"
    header = ["Dataset", "Method", f"Benign vs truth: invasion {span}", f"Benign: off-road {span}"]
    for a in ATTACKS3:
        header += [f"{ATTACK_HEAD[a]}: invasion {span}", f"{ATTACK_HEAD[a]}: off-road {span}"]
    rows, csv_rows = [], []
    for ds in data.datasets:
        for d in paper_rows(data):
            ta = "mean" if data.facts.uses_train_attack(d) else "none"
            row = [ds, data.facts.label(d)]
            # the benign rates of the ADE attack's subset (every attack runs on the same seeded subset)
            for column in ("benign_lane_invasion", "benign_offroad"):
                stats = [cell(data, ds, d, S.attack_metric("ade", f"{column}_{h}")) for h in hs]
                row.append(_percent(stats))
                csv_rows += [_csv_row(data.facts, "table_planning", ds, d, ta, "none", f"{column}_{h}", "rate", st)
                             for h, st in zip(hs, stats)]
            for a in ATTACKS3:
                for column in ("lane_invasion", "offroad"):
                    stats = [cell(data, ds, d, S.attack_metric(a, f"{column}_{h}")) for h in hs]
                    row.append(_percent(stats))
                    csv_rows += [_csv_row(data.facts, "table_planning", ds, d, ta, a, f"{column}_{h}", "rate", st)
                                 for h, st in zip(hs, stats)]
            rows.append(row)
    note = (f"Percent of the attacked scenarios the rule can measure, at each horizon after the last observed frame "
            "(mean over seeds and, for defenses trained under an attack, the three train attacks). Invasion under an "
            f"attack: the attacked top-1 prediction is more than {rule.invasion_m:g} m across the lane the benign prediction follows "
            "from it (displacement along the lane does not count); benign vs truth: the benign prediction against the "
            f"ground truth's lane, the same test. Off-road: farther than {rule.corridor_half_width_m:g} m from every lane centreline of the "
            "scenario's lane graph. A horizon is measured only where the reference point lies on a lane pointing its "
            "way (invasion) or inside the cropped map (off-road); the shares are logged as "
            "`v1/<attack>/measured_<rate>`. Rule and pictures: docs/PLANNING.md. "
            f"{MISSING} = not in the store (runs made before the rule existed, or a dataset without lanes).")
    return Table("table_planning", "Planning impact: lane invasion and off-road rates (%)", header, rows, csv_rows,
                 note=note)
