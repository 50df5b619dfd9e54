"""The leaderboard rendered: the Markdown table and the static HTML page of the entries built by
:mod:`trajrobust.report.leaderboard` (columns, the ranking note, the paper setting's columns where
the entries have them)."""

from __future__ import annotations

from typing import Any

from trajrobust.report.certified import COLUMN_RADIUS
from trajrobust.report.data import MISSING


def _num(x: float | None, digits: int = 2) -> str:
    return MISSING if x is None else f"{x:.{digits}f}"


def _with_ci(st: dict[str, Any], digits: int = 2) -> str:
    if st["mean"] is None:
        return MISSING
    s = _num(st["mean"], digits) + (f" ± {_num(st['std'], digits)}" if st.get("std") is not None else "")
    if st.get("ci95"):
        s += f" [{_num(st['ci95'][0], digits)}, {_num(st['ci95'][1], digits)}]"
    return s


HEADER = ["Rank", "Defense", "Worst-case robust error (audit, m)", "Masking flag", "Robust error (m) [95% CI]", "Mitigation vs Original (%) [95% CI]",
          "Added error (m) [95% CI]", "Mitigation on added error (%) [95% CI]", "Rank by added error", "ADE atk", "Lat atk", "Lon atk", "Benign ADE",
          "Benign ADE (attacked subset)", f"Certified ADE bound, l2 r = {COLUMN_RADIUS} m (m)", "Paper: robust error",
          "Paper: mitigation (%)"]


def certified_bound(entry: dict[str, Any]) -> float | str | None:
    """The certified column's value: the entry's mean certified ADE bound at :data:`COLUMN_RADIUS`;
    ``"inf"`` where some scenario has no finite bound there; None where it was not certified at it."""
    at = ((entry.get("certified") or {}).get("radii") or {}).get(COLUMN_RADIUS)
    if not at:
        return None
    return at["ade_upper"] if at["ade_upper"] is not None else "inf"


def _certified_text(entry: dict[str, Any]) -> str:
    value = certified_bound(entry)
    return MISSING if value is None else value if isinstance(value, str) else _num(value)


def _header(entries: list[dict[str, Any]]) -> list[str]:
    if any(e.get("paper_setting") for e in entries):
        return HEADER[:6] + ["Robust error, paper setting (m)", "Mitigation, paper setting (%)",
                             "Mitigation on added error, paper setting (%)"] + HEADER[6:]
    return HEADER


def _rows(entries: list[dict[str, Any]]) -> list[list[str]]:
    rows = []
    paper = any(e.get("paper_setting") for e in entries)
    for e in entries:
        m, rep = e["metrics"], e["reported"] or {}
        ra = e.get("rank_added_error")
        au = e.get("audit")
        rows.append([str(e["rank"]) if e["rank"] else MISSING, e["name"],
                     _num(au["worst_case_robust_error"]) if au else MISSING,
                     ("FLAGGED" if au["flagged"] else "no") if au else MISSING, _with_ci(e["robust_error"]),
                     _with_ci(e["mitigation_pct"], 1) if e["defense"] != "original" else "(reference)",
                     _with_ci(e["added_error"]),
                     (_with_ci(e["mitigation_added_pct"], 1) if "mitigation_added_pct" in e else MISSING)
                     if e["defense"] != "original" else "(reference)", str(ra) if ra else MISSING,
                     _num(m["ade_attack"]["mean"]), _num(m["lateral_attack"]["mean"]),
                     _num(m["longitudinal_attack"]["mean"]), _num(m["benign_ade"]["mean"]),
                     _num(e["benign_ade_attacked_subset"]["mean"]), _certified_text(e),
                     _num(rep.get("robust_error")), _num(rep.get("mitigation_pct"), 1)])
        if paper:
            ps = e.get("paper_setting") or {}
            ref = e["defense"] == "original"
            rows[-1][6:6] = [_num((ps.get("robust_error") or {}).get("mean")),
                             "(reference)" if ref else _num((ps.get("mitigation_pct") or {}).get("mean"), 1),
                             "(reference)" if ref else _num((ps.get("mitigation_added_pct") or {}).get("mean"), 1)]
    return rows


NOTE = ("Ranked by the audit's worst-case robust error where every entry has a `bench audit` run (the strongest "
        "of an attack ensemble per scenario, averaged like robust error; table_audit.md), else by robust error: the "
        "mean over the ADE, lateral and longitudinal attacks of the defense's Table 2 cells (lower is more robust); "
        "each entry's `ranked_by` says which. A masking flag marks an entry whose audit found signs of gradient "
        "masking or an unspent budget. Mitigation, two ways: on the attacked metric (the paper's: 1 - robust "
        "error / Original's) and on the added error (1 - added error / Original's). Added error: attacked minus "
        "benign on the same scenarios, per attack in its own metric, averaged the same way (a merely biased "
        "defense cannot win by it); both ranks are shown. Values are mean ± std over seeds; 95% CIs: paired "
        "bootstrap, seeds then attacked scenarios. Certified ADE bound: of the defense's median-smoothed model (not "
        "the model ranked), the certified upper bound of its ADE under every l2 perturbation of the whole history "
        f"up to r = {COLUMN_RADIUS} m (`bench certify`; table_certified.md, docs/CERTIFIED.md); inf: some scenario "
        "has no finite bound. The paper's columns are the SSAT paper's own Table 2 numbers "
        "for the same dataset (reference only; empty where the paper has no such dataset).")


def render_markdown(entries: list[dict[str, Any]], provenance: str = "") -> str:
    out = ["# Leaderboard", "", NOTE, ""]
    for ds in dict.fromkeys(e["dataset"] for e in entries):
        group = [e for e in entries if e["dataset"] == ds]
        header = _header(group)
        out += [f"## {ds} (preset {group[0]['preset']})", "", "| " + " | ".join(header) + " |",
                "|" + "---|" * len(header)]
        out += ["| " + " | ".join(r) + " |" for r in _rows(group)]
        out.append("")
    if not entries:
        out += ["(no finished runs in the store)", ""]
    if provenance:
        out += [f"_{provenance}_", ""]
    return "\n".join(out)
