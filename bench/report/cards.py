"""Model cards: what a leaderboard entry says about where its numbers come from (RobustBench-style).

Each entry of :func:`trajrobust.report.leaderboard.build_entries` carries a ``card``: the
defense's registry source (built-in, or the plugin's distribution and version), its paper, the
predictor and its size, the training data and whether semantic labels were used, the threat model
the numbers were measured under, and the runs and commits behind them. ``card.schema.json`` (beside
this module) is the JSON Schema every written entry must satisfy (checked when written and by the
tests on every committed card).
"""

from __future__ import annotations

import json
import math
import re
from functools import lru_cache
from pathlib import Path
from typing import Any

from trajrobust.registry import DEFAULT_PREDICTOR, DEFENSES, MODELS
from trajrobust.report.certified import SETTINGS
from trajrobust.report.data import predictor_label
from trajrobust.runkey import at_key_precision
from trajrobust.store import schema as S

CARD_FORMAT = "trajrobust-card/1"
SCHEMA_PATH = Path(__file__).with_name("card.schema.json")


_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
#: ``bench verify --record`` writes ``<card stem>.verified.json`` beside the card: not a card
VERIFIED_SUFFIX = ".verified.json"


def safe_name(value: Any, what: str) -> str:
    """``value`` if it can be one path component (letters, digits, ``._-``, not starting with a dot);
    names come from run tags anyone with access to the store can set, so a ``../`` must not reach a
    path."""
    name = str(value)
    if not _SAFE_NAME.match(name) or ".." in name:
        raise ValueError(f"{what} {name!r} cannot be a file name (letters, digits, '.', '_', '-' only); "
                         f"refusing to write a leaderboard card for it")
    return name


def preset_dir(label: str) -> str:
    """A preset label as one folder name: ``quick``, or ``smoke[train.epochs=6]`` -> ``smoke_train.epochs_6_``."""
    return safe_name(re.sub(r"[^A-Za-z0-9._-]", "_", str(label)), "preset")


def entry_dir(out: Path, dataset: str, preset: str, model: str = DEFAULT_PREDICTOR) -> Path:
    """``out/leaderboard/<dataset>/<preset>/``, ``<preset>-<model>`` for a predictor other than
    LaneGCN (whose folders keep their names), so entries of two predictors never share a file."""
    folder = preset_dir(preset) if model == DEFAULT_PREDICTOR else preset_dir(f"{preset}-{safe_name(model, 'model')}")
    return Path(out) / "leaderboard" / safe_name(dataset, "dataset") / folder


def entry_model(entry: dict[str, Any]) -> str:
    return str(((entry.get("card") or {}).get("predictor") or {}).get("name") or DEFAULT_PREDICTOR)


def card_for(data: Any, dataset: str, defense: str) -> dict[str, Any]:
    """The card of one (dataset, defense) entry, from its cells' runs and their logged configs."""

    cells = data.cells[(data.cells["dataset"] == dataset) & (data.cells["defense"] == defense)]
    cells = cells.sort_values(["seed", "train_attack", "run_id"], kind="mergesort")
    spec = (data.source.config(str(cells["run_id"].iloc[0])) or {}).get("spec") or {} if len(cells) else {}
    preset = spec.get("preset") or {}
    params = S.run_metric("num_parameters")
    n_params = cells[params].dropna() if params in cells else []
    kind = DEFENSES.get(defense).model_kind if defense in DEFENSES else None
    model = getattr(data, "model", DEFAULT_PREDICTOR)
    label_fraction = spec.get("label_fraction")
    facts = data.facts.of(defense)
    return {
        "format": CARD_FORMAT,
        "source": DEFENSES.source(defense) if defense in DEFENSES else "not installed where the tables were made",
        "paper": facts["paper"],
        "numbers": "re-run by trajrobust (the paper's own numbers, where it has this dataset, are under 'reported')",
        "predictor": {"name": model,
                      "head": f"ssat ({predictor_label(model)} features + AAE head)" if kind == "ssat" else model,
                      "source": MODELS.source(model) if model in MODELS else "not installed where the tables were made",
                      "num_parameters": int(n_params.iloc[0]) if len(n_params) else None,
                      # the predictor's code (part of its model key): another version is another model
                      "code_version": spec.get("model_code_version")},
        "training": {"dataset": dataset, "train_scenarios": (preset.get("sizes") or {}).get("train"),
                     # the dataset's version and split as the cache keys them (adapter, files, sizes)
                     "dataset_version": spec.get("dataset_cache_keys"),
                     "extra_data": False, "semantic_labels": bool(facts["uses_labels"]),
                     "label_fraction": label_fraction if facts["uses_labels"] else None,
                     # what the defense was trained at, chosen per dataset on validation (docs/BUDGETS.md)
                     "budget": training_budget(spec, defense),
                     **_compute(spec, cells)},
        "threat_model": threat_model(spec),
        "run_ids": [str(r) for r in cells["run_id"]],
        # each cell's trained model by content hash (bench verify re-evaluates the shipped ones)
        "models": _models(data, cells),
        # for links to the runs on a tracking server (bench leaderboard --site --mlflow-url)
        "experiment_id": _one(cells.get("experiment_id")),
        "commits": sorted({str(c) for c in cells.get(S.tag("git_commit"), []) if str(c)}),
    }


#: the train-time attack's fields a card states: its strength (the rest is the evaluation's threat model)
TRAIN_ATTACK_FIELDS = ("iterations", "restarts", "eps_m", "optimizer")


def training_budget(spec: dict[str, Any], defense: str) -> dict[str, Any] | None:
    """The budget a cell's spec says its defense was trained at: the resolved training schedule (the
    fine-tuning rate, adversarial epochs, ...), the train-time attack's strength where the defense
    trains under one, and its options (``benign_weight``, ...). None for runs that did not log it."""
    train = (spec.get("preset") or {}).get("train")
    if not isinstance(train, dict):
        return None
    uses_attack = DEFENSES.get(defense).uses_train_attack if defense in DEFENSES else spec.get("train_attack") != "none"
    attack = spec.get("train_budget") if uses_attack else None
    return {"train": dict(sorted(train.items())),
            "train_attack": {k: attack.get(k) for k in TRAIN_ATTACK_FIELDS} if isinstance(attack, dict) else None,
            "options": dict(sorted((spec.get("defense_config") or {}).items()))}


def threat_model(spec: dict[str, Any]) -> dict[str, Any]:
    """The threat model a card declares, from a cell's logged spec (bench verify re-creates it from
    the card's configuration and compares)."""
    budget, preset = spec.get("eval_budget") or {}, spec.get("preset") or {}
    return {"eps_m": budget.get("eps_m"), "feasibility": budget.get("feasibility"),
            "limits": spec.get("limits"), "optimizer": budget.get("optimizer"),
            "iterations": budget.get("iterations"), "restarts": budget.get("restarts"),
            "subset": budget.get("subset"), "success_tau_m": spec.get("success_tau_m"),
            # every optimiser setting the number depends on: a weaker step or an early stop
            # is a weaker attack (bench leaderboard --add compares them)
            "optimizer_settings": optimizer_settings(budget),
            # what runs from before the evaluation settings did not log is left out
            **({"setting": "default", "over_limits": budget["over_limits"],
                "limits_source": spec.get("limits_source") or None,
                "also_evaluated": [x for x in preset.get("eval_settings") or [] if x != "default"]}
               if "over_limits" in budget else {})}


def _compute(spec: dict[str, Any], cells: Any) -> dict[str, Any]:
    """Where the weights were computed (part of the model key) and the CPU kernels' instruction set
    (trajrobust.kernels), where the runs recorded it: a card rebuilt from runs made before the
    kernels were recorded stays as it was made."""
    found = sorted({str(v) for v in (cells.get(S.tag("kernels")) if S.tag("kernels") in cells else [])
                    if v is not None and str(v) not in ("", "nan")})
    if not found:
        return {}
    # one value, or every kernel set its cells were trained under (a card of mixed machines says so)
    return {"compute": spec.get("compute"), "kernels": found[0] if len(found) == 1 else "mixed: " + ", ".join(found)}


def _models(data: Any, cells: Any) -> list[dict[str, Any]]:
    digests = data.source.weights_digests([str(r) for r in cells["run_id"]]) if len(cells) else {}
    return [{"seed": int(r["seed"]), "train_attack": str(r["train_attack"]), "model_key": str(r["model_key"]),
             "weights_sha256": digests.get(str(r["model_key"]))} for r in cells.to_dict("records")]


#: the evaluation budget's optimiser fields a card states (AttackBudget; the audit's at their defaults
#: where a run's logged budget leaves them out)
OPTIMIZER_FIELDS = ("step", "step_m", "smooth_frames", "halve_after", "sign_gradient", "patience", "min_grad_sum",
                    "gradient", "spsa_samples", "spsa_probe_m", "eot_samples")


def optimizer_settings(budget: dict[str, Any]) -> dict[str, Any]:
    """The optimiser's settings of a logged evaluation budget (its JSON leaves the audit's fields out
    at their defaults)."""
    from trajrobust.presets import AUDIT_FIELD_DEFAULTS

    return {k: budget.get(k, AUDIT_FIELD_DEFAULTS.get(k)) for k in OPTIMIZER_FIELDS}


def _one(values: Any) -> str | None:
    """The single non-empty value of a column, else None (runs from two experiments have no one id)."""
    found = {str(v) for v in (values if values is not None else []) if v is not None and str(v) not in ("", "nan")}
    return found.pop() if len(found) == 1 else None


@lru_cache(maxsize=1)
def card_schema() -> dict[str, Any]:
    return json.loads(SCHEMA_PATH.read_text())


def validate_entry(entry: dict[str, Any], where_from: str | None = None) -> None:
    """Raise ``ValueError`` naming the entry (or ``where_from``, its file) and the first schema
    violation or non-finite number (JSON has none: a NaN or Infinity left the site's page blank)."""
    import jsonschema

    name = where_from or (f"leaderboard entry {entry.get('dataset')}/{entry.get('defense')}"
                          if isinstance(entry, dict) else "leaderboard entry")
    try:
        jsonschema.validate(entry, card_schema())
    except jsonschema.ValidationError as exc:
        where = "/".join(map(str, exc.absolute_path)) or "(top level)"
        raise ValueError(f"{name}: {where}: {exc.message}") from None
    bad = _non_finite(entry)
    if bad is not None:
        raise ValueError(f"{name}: {bad or '(top level)'}: not a finite number")


def _non_finite(obj: Any, path: str = "") -> str | None:
    """The path of the first NaN or infinity in a JSON-like object, else None."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return path
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        found = _non_finite(v, f"{path}/{k}" if path else str(k))
        if found is not None:
            return found
    return None


#: larger than any card (about 10 kB) or picture (about 100 kB) by far; a file beyond is refused
#: before it is read (a card symlinked to /dev/zero ran the site out of memory)
MAX_CARD_BYTES = 2_000_000
MAX_PICTURE_BYTES = 20_000_000


def read_regular(path: Path, limit: int, what: str) -> bytes:
    """The bytes of ``path``, a regular file (not a symlink) of at most ``limit`` bytes."""
    if path.is_symlink() or not path.is_file():
        raise ValueError(f"{path}: a {what} must be a regular file, not a link or a device")
    size = path.stat().st_size
    if size > limit:
        raise ValueError(f"{path}: {size} bytes, more than any {what} ({limit})")
    return path.read_bytes()


def read_card(path: Path) -> dict[str, Any]:
    """A card file, checked: a regular file of sane size, JSON without NaN or Infinity, the schema.
    Every error is one line naming the file."""
    raw = read_regular(path, MAX_CARD_BYTES, "card")
    try:  # NaN and Infinity parse here, and validate_entry names the field that holds one
        card = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
    except RecursionError:  # 200,000 nested arrays: no card is nested like that
        raise ValueError(f"{path}: nested too deeply to be a card") from None
    if not isinstance(card, dict):
        raise ValueError(f"{path}: a card is a JSON object, not {type(card).__name__}")
    claimed = sorted(k for k in card if str(k).startswith("_") or k == "verified")
    if claimed:  # the site's own fields: a card cannot set them (verification is bench verify's record)
        raise ValueError(f"{path}: field {claimed[0]!r} is not a card field (a card cannot claim its verification)")
    validate_entry(card, where_from=str(path))
    return card


#: threat-model fields two cards must share to be ranked together (bench leaderboard --add)
COMPARABLE = ("eps_m", "feasibility", "limits", "optimizer", "iterations", "restarts", "subset", "success_tau_m",
              "setting", "over_limits", "limits_source", "also_evaluated", "optimizer_settings")


def same_numbers_as(code_version: Any) -> Any:
    """The first of the code versions declared to give the same numbers (``SAME_NUMBERS``)."""
    from trajrobust.model.lanegcn import SAME_NUMBERS

    for group in SAME_NUMBERS:
        if code_version in group:
            return group[0]
    return code_version


def incomparable(entry: dict[str, Any], card: dict[str, Any]) -> list[str]:
    """What differs between two entries that must be ranked together: threat-model fields
    (:data:`COMPARABLE`; within ``optimizer_settings``, each differing setting), the seeds, and the
    audit (its members, or an audit on one side only: ranking by the worst case needs it on all), and
    the certified bounds' settings where both are certified."""
    # floats at the precision a run key holds them (limits computed on two CPUs differ in the last bits)
    a, b = at_key_precision(entry["card"]["threat_model"]), at_key_precision(card["card"]["threat_model"])
    out = []
    for k in COMPARABLE:
        if k == "optimizer_settings" and isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
            out += [f"optimizer_settings.{n}" for n in sorted(set(a[k]) | set(b[k])) if a[k].get(n) != b[k].get(n)]
        elif a.get(k) != b.get(k):
            out.append(k)
    for section, key in (("training", "dataset"), ("training", "dataset_version"), ("training", "train_scenarios"),
                         ("predictor", "name"), ("predictor", "code_version")):
        mine, theirs = (entry["card"].get(section) or {}).get(key), (card["card"].get(section) or {}).get(key)
        if key == "code_version":
            mine, theirs = same_numbers_as(mine), same_numbers_as(theirs)
        if mine != theirs:
            out.append(f"{section}.{key}")
    if entry.get("seeds") != card.get("seeds"):
        out.append("seeds")
    au_a, au_b = entry.get("audit"), card.get("audit")
    if bool(au_a) != bool(au_b):
        out.append("audit (on one side only)")
    elif au_a and sorted(au_a.get("members") or []) != sorted(au_b.get("members") or []):
        out.append("audit members")
    elif au_a and au_a.get("budget") != au_b.get("budget"):
        out.append("audit budget")
    cert_a, cert_b = entry.get("certified"), card.get("certified")  # one column: bounds of one smoothing
    if cert_a and cert_b and any(cert_a.get(k) != cert_b.get(k) for k in (*SETTINGS, "scenarios") if k != "radii_m"):
        out.append("certified settings")
    return out
