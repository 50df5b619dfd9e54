"""The versioned names of everything trajrobust writes to MLflow (metric schema ``v1``).

Every metric name starts with the schema version, so a later change of meaning gets new names
instead of silently mixing with old runs; each run also carries the tag
``trajrobust.metric_schema = v1``. All values are in metres (distances), seconds or fractions.

Metrics (``<attack>`` is a registered attack name, e.g. ``ade``, ``lateral``, ``longitudinal``;
``<m>`` is one of ``ade fde lateral longitudinal min_ade miss``):

=====================================  =============================================================
``v1/<attack>/<m>``                    mean of ``<m>`` under attack (top mode; ``min_ade`` is minADE_6,
                                       ``miss`` the miss rate) over the attack's seeded subset
``v1/<attack>/benign_<m>``             the same scenarios without attack
``v1/<attack>/attack_metric``          mean of the attack's own metric under attack (ADE for
                                       ``ade``/``fde``, the signed deviation in the attacked direction
                                       otherwise; docs/METHOD.md §2) and ``.../benign_attack_metric``
``v1/<attack>/success_rate``           share of scenarios whose attack succeeded (docs/METHOD.md §3)
``v1/<attack>/limited_share``          share with theta < 1 (the physical limits scaled the attack down)
``v1/<attack>/effective_deviation_m``  mean over scenarios of mean_t ||theta * delta_t||
``v1/<attack>/seconds``                wall time of the attack; ``.../seconds_per_scenario``
``v1/<attack>/scenarios``              number of attacked scenarios
``v1/<attack>/scenarios_over_limits``  of the test split's scenarios, how many benign traces (history
                                       joined to the whole future under the joined rule) already break
                                       the limits
``v1/<attack>/scenarios_unattacked``   of the test split's scenarios, how many were left out of the
                                       attack's draw (the over-limit ones under ``over_limits =
                                       "exclude"``; 0 under the other rules)
``v1/<attack>/lane_invasion_<h>``      share of the attacked scenarios whose attacked top-1 prediction
                                       at horizon ``<h>`` (``1s 2s 3s``) leaves the benign prediction's
                                       lane by more than 0.3 m laterally (:mod:`trajrobust.planning`);
                                       ``.../benign_lane_invasion_<h>``: the benign prediction against
                                       the ground truth's lane; ``.../offroad_<h>`` and
                                       ``.../benign_offroad_<h>``: off every lane corridor, attacked and
                                       benign; ``.../measured_<that name>``: the share of scenarios the
                                       rule could measure (a lane graph, a reference lane)
``v1/benign/<b>``                      benign metrics on the whole test split, ``<b>`` one of
                                       ``ade fde lateral longitudinal min_ade min_fde miss cv_ade
                                       cv_fde ade_over_cv min_ade_over_cv scenarios`` (``cv`` = the
                                       constant-velocity baseline)
``v1/benign.<group>/<b>``              the same per manoeuvre group (the dataset's ``maneuver_group``)
``v1/train.<stage>/<name>``            per-epoch training logs, MLflow step = epoch
``v1/run/<name>``                      ``wall_seconds``, ``train_seconds`` (training or loading),
                                       ``num_parameters``
=====================================  =============================================================

The paper's tables read: Table 1 "benign / attack" = ``v1/<a>/benign_<a's metric>`` /
``v1/<a>/<a's metric>`` for a in ``ade lateral longitudinal`` (``ade`` -> ``ade``, ``lateral`` ->
``lateral``, ``longitudinal`` -> ``longitudinal``), so both numbers describe the same scenarios;
Table 2 and Tables 3-5 = ``v1/<a>/<a's metric>``; Table 2's Benign column = ``v1/benign/ade``.

Params (immutable, set when a run starts): ``dataset preset seed defense train_attack test_attacks
result_key model_key label_fraction success_tau_m device`` and, at the end, ``num_parameters``.
``train_attack`` is ``none`` for defenses that do not train under one; ``preset`` is the preset's
name, followed by its ``--set`` overrides in brackets when there are any (``smoke[train.epochs=6]``).

Tags: ``trajrobust.kind`` (``cell`` for a trained model evaluated on its test attacks, ``matrix``
for one ``bench matrix`` invocation), ``trajrobust.metric_schema``, ``trajrobust.result_key``,
``trajrobust.model_key``, ``trajrobust.git_commit`` (and ``trajrobust.git_dirty``) when the code
is a git checkout, ``trajrobust.version``, ``trajrobust.torch_version``, ``trajrobust.mlflow_version``,
``trajrobust.python_version``, ``trajrobust.device``, ``trajrobust.kernels`` (the CPU kernels' instruction set,
trajrobust.kernels.describe), ``trajrobust.host``, ``trajrobust.pid``,
``trajrobust.heartbeat`` (unix time, refreshed while a cell runs), ``trajrobust.lock`` (the cell's
lock file), ``trajrobust.plugin.<kind>.<name>`` (the registry's source of each dataset, defense and
attack the run used: ``built-in`` or ``<distribution> <version>``), ``trajrobust.error`` on failure.

Artifacts: ``config.json`` (the resolved run configuration and run spec), ``records.parquet``
(one row per scenario and attack, the columns of :mod:`trajrobust.evaluate`), ``epoch_log.json``,
``exports/<attack>.npz`` (the ``bench run --export`` arrays of :data:`EXPORT_SCENARIOS` scenarios,
the same seeded choice for every defense).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Iterable

SCHEMA = "v1"
TAG_PREFIX = "trajrobust."
EXPORT_SCENARIOS = 8  # scenarios whose arrays are logged per attack (for figure 2)
EXPORT_SEED = 0

ATTACK_METRICS = ("ade", "fde", "lateral", "longitudinal", "min_ade", "miss")
ATTACK_EXTRAS = ("attack_metric", "benign_attack_metric", "success_rate", "limited_share", "effective_deviation_m",
                 "seconds", "seconds_per_scenario", "scenarios", "scenarios_over_limits", "scenarios_unattacked")
BENIGN_METRICS = ("ade", "fde", "lateral", "longitudinal", "min_ade", "min_fde", "miss", "cv_ade", "cv_fde",
                  "ade_over_cv", "min_ade_over_cv", "scenarios")
#: the planning rates' names (trajrobust.planning.COLUMNS with a horizon, and their measured shares)
PLANNING_PREFIXES = ("lane_invasion_", "benign_lane_invasion_", "offroad_", "benign_offroad_", "measured_")
RESERVED_SCOPES = ("benign", "run")  # no attack may be called this

# The metric each of the paper's attacks is judged by in its tables (docs/METHOD.md §7).
TABLE_METRIC = {"ade": "ade", "lateral": "lateral", "longitudinal": "longitudinal", "fde": "fde",
                "lateral-left": "lateral", "longitudinal-back": "longitudinal"}

_SAFE = re.compile(r"[^A-Za-z0-9_\-. ]")


def _clean(part: str) -> str:
    """MLflow allows letters, digits, ``_-. /``; anything else in a name part becomes ``_``."""
    return _SAFE.sub("_", str(part))


def attack_metric(attack: str, metric: str, benign: bool = False) -> str:
    """``v1/<attack>/<metric>`` (attacked) or ``v1/<attack>/benign_<metric>`` (same scenarios, benign)."""
    if attack in RESERVED_SCOPES or attack.startswith(("benign.", "train.")):
        raise ValueError(f"attack name {attack!r} clashes with the metric schema's scopes {RESERVED_SCOPES}")
    return f"{SCHEMA}/{_clean(attack)}/{'benign_' if benign else ''}{metric}"


def benign_metric(metric: str, group: str | None = None) -> str:
    """``v1/benign/<metric>`` (whole test split) or ``v1/benign.<group>/<metric>``."""
    scope = "benign" if group in (None, "all") else f"benign.{_clean(group)}"
    return f"{SCHEMA}/{scope}/{metric}"


def train_metric(stage: str, name: str) -> str:
    return f"{SCHEMA}/train.{_clean(stage)}/{_clean(name)}"


def run_metric(name: str) -> str:
    return f"{SCHEMA}/run/{name}"


def tag(name: str) -> str:
    return TAG_PREFIX + name


def table_value_metric(attack: str) -> str:
    """The adversarial number a table shows for ``attack`` (e.g. ``v1/lateral/lateral``)."""
    return attack_metric(attack, TABLE_METRIC.get(attack, "ade"))


def table_benign_metric(attack: str) -> str:
    """The benign number beside it in Table 1 (same attacked scenarios)."""
    return attack_metric(attack, TABLE_METRIC.get(attack, "ade"), benign=True)


@dataclass(frozen=True)
class MetricName:
    schema: str
    scope: str  # an attack name, "benign", "benign.<group>", "train.<stage>" or "run"
    name: str


def parse(metric: str) -> MetricName:
    """Split a schema metric name; ValueError naming it when it is not one."""
    parts = metric.split("/")
    if len(parts) != 3 or not parts[0].startswith("v"):
        raise ValueError(f"{metric!r} is not a trajrobust metric name (expected v<N>/<scope>/<name>)")
    return MetricName(*parts)


def result_metrics(benign: dict[str, dict[str, Any]], attacks: dict[str, dict[str, Any]],
                   extra: dict[str, float] | None = None) -> dict[str, float]:
    """Schema names -> values from a :class:`trajrobust.runner.RunResult`'s ``benign`` (per group,
    :func:`trajrobust.evaluate.summarise_benign`) and ``attacks`` (:func:`summarise_attack`) plus
    per-attack extras (``attack_metric``... computed from the records by the caller)."""
    out: dict[str, float] = {}
    for group, vals in benign.items():
        for m in BENIGN_METRICS:
            if m in vals:
                out[benign_metric(m, group)] = float(vals[m])
    for name, a in attacks.items():
        for m in ATTACK_METRICS:
            if f"{m}_adv" in a:
                out[attack_metric(name, m)] = float(a[f"{m}_adv"])
                out[attack_metric(name, m, benign=True)] = float(a[f"{m}_benign"])
        for key, metric in (("success_rate", "success_rate"), ("limited_share", "limited_share"),
                            ("effective_deviation_m", "effective_deviation_m"),
                            ("seconds_per_scenario", "seconds_per_scenario"), ("scenarios", "scenarios"),
                            ("seconds", "seconds"), ("attack_metric", "attack_metric"),
                            ("benign_attack_metric", "benign_attack_metric"),
                            ("scenarios_over_limits", "scenarios_over_limits"),
                            ("scenarios_unattacked", "scenarios_unattacked")):
            if key in a:
                out[attack_metric(name, metric)] = float(a[key])
        for key, value in a.items():
            if key.startswith(PLANNING_PREFIXES):
                out[attack_metric(name, key)] = float(value)
    out.update(extra or {})
    return out


def step_metrics(epoch_log: Iterable[dict[str, Any]]) -> list[tuple[str, float, int]]:
    """(name, value, step) per numeric entry of a runner's ``epoch_log`` (``stage``, ``epoch``, metrics)."""
    out = []
    for row in epoch_log:
        stage, step = str(row.get("stage", "train")), int(row.get("epoch", 0))
        for k, v in row.items():
            if k in ("stage", "epoch") or isinstance(v, bool) or not isinstance(v, (int, float)):
                continue
            out.append((train_metric(stage, k), float(v), step))
    return out


#: the fields of a row of a ``transfer`` run's ``transfer.json`` (trajrobust.transfer.run_transfer):
#: who attacked, who is attacked, the attack and its metric, the scenario count, then the values (m)
TRANSFER_ROW_FIELDS = ("source", "target", "attack", "metric", "n", "benign", "replayed", "white_box_target",
                       "white_box_source")
