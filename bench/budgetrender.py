"""The budget study's table, picture and choice, from its rows (scripts/budget_study.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from trajrobust import budgetstudy as study


def load_rows(out: Path, folder: str = "rows", scale: float | None = None, **expect: Any) -> list[dict[str, Any]]:
    """The study's measurements (``rows/``) or its training-guard results (``guard/``), each checked
    (``budgetstudy.check_record``): a bad one is an error naming its file, never skipped."""
    rows = []
    for path in sorted((Path(out) / folder).glob("*.json")):
        try:
            rec = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not JSON ({exc.msg}); delete it to measure that row again") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: unreadable ({exc})") from None
        problem = study.check_record(path.name, rec, folder, scale, **expect)
        if problem:
            raise ValueError(f"{path}: {problem}; delete it to measure that row again")
        rows.append(rec)
    return rows


def _mark(row: dict[str, Any], pick: dict[str, Any] | None, failed: dict[str, str]) -> str:
    """The table's last column for one candidate: chosen (and flagged why), failed the guard, over the bound."""
    parts = []
    if pick and row["candidate"] == pick["candidate"]:
        parts.append("**chosen**" + ("" if pick["admissible"] else f", flagged: {pick['flag']}"))
    if row["candidate"] in failed:
        parts.append(f"failed the training guard ({failed[row['candidate']]})")
    elif not parts and row["benign_cost"] > study.MAX_BENIGN_COST:
        parts.append("over the bound")
    return ", ".join(parts)


def _fmt_seeds(values: list[float]) -> str:
    return " / ".join(f"{v:.2f}" for v in values)


def render(out: Path, seeds: list[int], defenses: list[str], *, dataset: str, preset: str,
           command: str, scale: float | None = None, **expect: Any) -> list[Path]:
    """Write ``study.md``, ``study.png`` and ``chosen.json`` into ``out``; returns their paths.
    ``scale`` and ``expect`` check the records (``load_rows``)."""
    expect = {"dataset": dataset, "preset": preset, **expect}
    summary = study.summarise(load_rows(out, "rows", scale, **expect), seeds)
    # the second phase is the rows' (Standard AT's, wherever measured), not --defenses': the SSAT family's
    # choice is the same whichever defenses are rendered
    extra = study.attack_budgets_that_matter(summary)
    guard = load_rows(out, "guard", scale, **expect)
    failed = {d: study.guard_failures(guard, d) for d in defenses}
    chosen = {d: study.choose(summary, d, extra if d != "standard-at" else (), failed[d]) for d in defenses}
    lines = [f"# Budget study: {dataset}, preset `{preset}`, seeds {', '.join(map(str, seeds))}", "",
             f"Made by `{command}`. Validation split only; the rule (docs/BUDGETS.md) was fixed before",
             "the study ran: the lowest robust error (ADE under the ADE attack, default setting) whose benign",
             f"validation ADE is at most {study.MAX_BENIGN_COST:g}x Original's, means over the seeds; within "
             f"{study.TIE_SHARE:.0%} of the lowest, the cheaper candidate.", ""]
    orig = summary[0]
    lines += [f"Original: benign validation ADE {orig['val_ade']:.3f} m ({_fmt_seeds(orig['val_ade_seeds'])}), "
              f"robust error {orig['val_robust']:.3f} m ({_fmt_seeds(orig['val_robust_seeds'])}).", ""]
    if extra:
        lines += [f"Second phase: on Standard AT, {', '.join(c.name for c in extra)} beat \"rate x16\" (the same rate "
                  f"at the preset's train-time attack) by more than {study.TIE_SHARE:.0%}, so the SSAT family tried "
                  "them too.", ""]
    elif "standard-at" in defenses:
        lines += ["Second phase: on Standard AT no train-time attack budget beat \"rate x16\" by more than "
                  f"{study.TIE_SHARE:.0%}, so the SSAT family kept the preset's attack budget.", ""]
    if guard:
        passed = sorted({(r["defense"], r["candidate"]) for r in guard} - {(d, c) for d in failed for c in failed[d]})
        lines += [f"Training guard: each adversarial defense's chosen candidate trained under the "
                  f"{' and '.join(study.GUARD_TRAIN_ATTACKS)} attacks for every seed; a model worse than constant "
                  "velocity on validation makes its candidate inadmissible and the rule chooses again. "
                  + "; ".join([*(f"{d} / {c}: failed ({w})" for d in defenses for c, w in failed[d].items()),
                               *(f"{d} / {c}: passed" for d, c in passed)]) + ".", ""]
        if any(r.get("checked") is False for r in guard):
            lines += ["**The guard checked nothing here**: this preset does not require a model to beat constant "
                      "velocity (`beat_constant_velocity` off), so \"passed\" only means the model trained.", ""]
    lines += ["| defense | candidate | budget | benign ADE (m) | benign cost | robust error (m) | per seed | "
              "mitigation | train s | chosen |", "|---|---|---|---|---|---|---|---|---|---|"]
    for d in defenses:
        pick = chosen[d]
        names = [c.name for c in study.grid(d, extra if d != "standard-at" else ())]
        for r in sorted((r for r in summary if r["defense"] == d and r["candidate"] in names),
                        key=lambda r: names.index(r["candidate"])):
            mark = _mark(r, pick, failed[d])
            budget = ", ".join([*r["budget"]["set"], *(f"{k}={v}" for k, v in r["budget"]["options"].items())]) or "preset"
            lines.append(f"| {d} | {r['candidate']} | `{budget}` | {r['val_ade']:.3f} | {r['benign_cost']:.3f}x | "
                         f"{r['val_robust']:.3f} | {_fmt_seeds(r['val_robust_seeds'])} | "
                         f"{1 - r['val_robust'] / orig['val_robust']:.1%} | {r.get('train_seconds', float('nan')):.0f} | {mark} |")
    missing = [d for d in defenses if chosen[d] is None]
    if missing:
        lines += ["", f"Not yet measured on every seed: {', '.join(missing)}."]
    flagged = {d: chosen[d]["flag"] for d in defenses if chosen[d] and not chosen[d]["admissible"]}
    if flagged:
        lines += ["", "**Flagged** (chosen by the rule's fallback, not an admissible candidate: see chosen.json's "
                  "\"flagged\"):", "", *(f"- {d}: {why}." for d, why in flagged.items())]
    md = out / "study.md"
    md.write_text("\n".join(lines) + "\n")
    table = {dataset: {d: chosen[d]["budget"] for d in defenses if chosen[d]}}
    js = out / "chosen.json"
    js.write_text(json.dumps({"defense_budgets": table, "candidates": {d: chosen[d]["candidate"] for d in defenses
                                                                         if chosen[d]},
                              **({"flagged": flagged} if flagged else {})}, indent=1, sort_keys=True) + "\n")
    return [md, _picture(out / "study.png", summary, chosen, defenses, dataset, preset), js]


def _picture(path: Path, summary: list[dict[str, Any]], chosen: dict[str, Any], defenses: list[str],
             dataset: str, preset: str) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(3, len(defenses))
    rows = -(-len(defenses) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows), squeeze=False)
    orig = summary[0]
    for ax, d in zip(axes.flat, defenses):
        cands = [r for r in summary if r["defense"] == d]
        for r in cands:
            lo, hi = min(r["val_robust_seeds"]), max(r["val_robust_seeds"])
            ax.errorbar(r["benign_cost"], r["val_robust"], yerr=[[r["val_robust"] - lo], [hi - r["val_robust"]]],
                        fmt="o", color="tab:blue", ms=5, capsize=2)
            ax.annotate(r["candidate"], (r["benign_cost"], r["val_robust"]), fontsize=6, xytext=(3, 3),
                        textcoords="offset points")
        pick = chosen.get(d)
        if pick:
            ax.plot(pick["benign_cost"], pick["val_robust"], "*", color="tab:red", ms=15, label="chosen")
        ax.plot(1.0, orig["val_robust"], "s", color="black", ms=6, label="Original")
        ax.axvline(study.MAX_BENIGN_COST, color="grey", ls="--", lw=1, label=f"{study.MAX_BENIGN_COST:g}x bound")
        ax.set_title(d, fontsize=10)
        ax.set_xlabel("benign cost (val ADE / Original's)")
        ax.set_ylabel("robust error (val ADE under ADE attack, m)")
        ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(defenses):]:
        ax.axis("off")
    fig.suptitle(f"Budget study on validation: {dataset}, {preset} (mean of seeds; bars: seed range)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
