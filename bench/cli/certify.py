"""``bench certify``: certified bounds of a trained defense by randomised (median) smoothing.

    bench certify --preset quick --defense original
    bench certify --preset quick --defense standard-at --train-attack lateral --sigma 0.5 --samples 512
    bench certify --preset smoke --defense all --train-attack ade --scenarios 8 --check-scenarios 4

Trains (or loads from the cache) each model as ``bench run`` does, certifies the preset's seeded
evaluation subset of the test split (``trajrobust.certify``), prints the certified table (per l2
radius: the certified ADE bound, the share certified within ``--within`` m, the lateral and
longitudinal bounds, and the smoothed and base models' benign ADE), writes ``certify.json``,
``certify.md`` and ``records.parquet`` under ``--out`` and logs a ``certify`` run to MLflow.
``--check-scenarios K`` also attacks the smoothed model at every radius on K scenarios
(``trajrobust.certcheck``) and reports how many leave their box. docs/CERTIFIED.md.
"""

from __future__ import annotations

import argparse
import io
import json
import math
from pathlib import Path
from typing import Any

from tabulate import tabulate

from trajrobust.cli.args import add_common_options, add_run_options, integer_in, positive_metres
from trajrobust.cli.cells import cell_params, cell_runners, default_out, model_cells

def radii_list(text: str) -> tuple[float, ...]:
    try:  # an empty item ("0.1,,0.2") is a typo, not a radius to leave out
        out = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: needs a comma list of radii in metres") from None
    if not out or any(not (math.isfinite(r) and r >= 0) for r in out):
        raise argparse.ArgumentTypeError(f"{text!r}: needs finite radii >= 0 m")
    if len({f"{r:g}" for r in out}) != len(out):  # each radius keys its records and metrics once
        raise argparse.ArgumentTypeError(f"{text!r}: names a radius twice")
    return out


def open_fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"{text!r}: needs a number between 0 and 1 (exclusive)")
    return value


def settings_from_args(args: argparse.Namespace) -> Any:
    from trajrobust.certify import CertifySettings

    return CertifySettings(sigma_m=args.sigma, samples=args.samples, alpha=args.alpha, radii_m=args.radii,
                           aggregate=args.aggregate, clamp_m=args.clamp_m, within_m=args.within)


def cmd_certify(args: argparse.Namespace) -> int:
    settings = settings_from_args(args)  # a bad option fails before any training
    for runner, defense, train_attack in cell_runners(args, model_cells(args, "certify")):
        _certify_one(runner, args, settings, defense, train_attack)
    return 0


def _certify_one(runner: Any, args: argparse.Namespace, settings: Any, defense: str, train_attack: str) -> None:
    from trajrobust.certify import certify_cell
    from trajrobust.runkey import run_key

    cfg, p = runner.cfg, runner.preset
    spec = runner.spec(defense, train_attack)
    certified = args.scenarios if args.scenarios is not None else p.eval_attack.subset
    if args.check_scenarios and certified is not None and args.check_scenarios > certified:
        # the check attacks the first K of the certified draw: more would attack scenarios the table never shows
        raise ValueError(f"--check-scenarios {args.check_scenarios} is more than the {certified} scenarios certified "
                         f"(--scenarios, default the preset's eval_attack.subset); give at most {certified}")
    label = f"{defense} ({train_attack}), {args.dataset}/{args.preset}, seed {cfg.seed}"
    out = Path(args.out or default_out(args, defense, train_attack, "certify"))

    def work() -> Any:
        result = certify_cell(runner, defense, train_attack, settings, scenarios=args.scenarios)
        checks = _checks(runner, defense, train_attack, settings, args.check_scenarios) if args.check_scenarios else []
        for path in write_certify(result, checks, out, label):
            print(f"wrote {path}")
        print(render(result, checks, label))
        return result, checks

    if args.no_track:
        work()
        return
    from trajrobust import store
    from trajrobust.store import schema as S

    uri = store.resolve_uri(args.tracking_uri)
    params = {**cell_params(args, cfg, defense, train_attack, run_key(spec, "model")),
              "sigma_m": str(settings.sigma_m), "samples": str(settings.samples),
              "alpha": str(settings.alpha), "radii_m": ",".join(f"{r:g}" for r in settings.radii_m),
              "aggregate": settings.aggregate, "clamp_m": str(settings.clamp_m), "within_m": str(settings.within_m),
              "scenarios": str(args.scenarios if args.scenarios is not None else p.eval_attack.subset),
              "eval_budget": json.dumps(p.eval_attack.to_json(), sort_keys=True)}
    tags = {**store.environment_tags(str(cfg.device)), S.tag("kind"): store.KIND_CERTIFY,
            S.tag("model_key"): params["model_key"],
            "mlflow.note.content": f"`bench certify` of **{defense}** ({train_attack}), preset `{params['preset']}`, "
                                   f"seed {cfg.seed}, sigma {settings.sigma_m} m, N {settings.samples}: running"}
    run_id = store.start_run(uri, store.ensure_experiment(uri, args.dataset),
                             run_name=f"certify {defense} {train_attack} s{cfg.seed}", params=params, tags=tags)

    def finish(done: Any, _: int) -> None:
        result, checks = done
        c = store.client(uri)
        c.log_artifacts(run_id, str(out))
        c.set_tag(run_id, "mlflow.note.content",
                  f"`bench certify` of **{defense}** ({train_attack}), preset `{params['preset']}`, seed {cfg.seed}: "
                  f"{result.counts['scenarios']} scenarios, sigma {settings.sigma_m} m, N {settings.samples}")
        store.end_run(uri, run_id, run_metrics(result, checks), ok=True)

    store.tracked(uri, run_id, work, finish)
    print(f"tracked in {args.tracking_uri} (run {run_id})")


def _checks(runner: Any, defense: str, train_attack: str, settings: Any, n: int) -> list[dict[str, Any]]:
    from trajrobust.certcheck import soundness_check
    from trajrobust.predictor import DefendedPredictor

    p = runner.preset
    predictor = DefendedPredictor(runner.model(defense, train_attack), runner.defense(defense))
    return [soundness_check(predictor, runner.split("test"), p.eval_attack, settings, float(r), seed=runner.cfg.seed,
                            batch_size=max(1, min(p.eval_batch_size, 4)), num_scales=p.model.num_scales,
                            device=runner.device, scenarios=n, progress=runner.cfg.progress)
            for r in settings.radii_m]


def run_metrics(result: Any, checks: list[dict[str, Any]]) -> dict[str, float]:
    """``certify.<name>`` and, per radius, ``certify.r<radius>.<bound>``: what the run logs."""
    d = result.to_dict()
    out = {"certify.benign_ade_smoothed": d["benign_ade_smoothed"], "certify.benign_ade_base": d["benign_ade_base"],
           "certify.scenarios": d["scenarios"], "certify.seconds": d["seconds"],
           "certify.seconds_per_scenario": d["seconds_per_scenario"]}
    for r, row in d["radii"].items():
        for k in ("ade_upper", "certified_within", "bounded_share", "lateral_upper", "lateral_lower",
                  "longitudinal_upper", "longitudinal_lower"):
            out[f"certify.r{r}.{k}"] = float(row[k])
    for c in checks:
        for k in ("point_violations", "confident_violations", "metric_violations", "allowed", "scenarios"):
            out[f"certify.r{c['radius_m']:g}.check_{k}"] = float(c[k])
    return out


def render(result: Any, checks: list[dict[str, Any]], title: str = "") -> str:
    """The certified table (markdown), with the soundness check's counts when it ran."""
    s, d = result.settings, result.to_dict()
    lines = [f"# Certified robustness: {title}", "",
             f"Smoothed model: sigma {s['sigma_m']:g} m on the target's observed history (world frame), "
             f"N = {s['samples']} "
             f"noisy passes, {s['aggregate']} of the top-1 trajectory; bounds per scenario at confidence "
             f"{1 - s['alpha']:g} (alpha split over both sides of every coordinate); l2 radii of the whole history "
             f"perturbation (the 1 m per-frame bound over {s['t_hist']} frames is an l2 ball of radius "
             f"{math.sqrt(s['t_hist']):.2f} m at worst). {d['scenarios']} scenarios; benign ADE smoothed "
             f"{d['benign_ade_smoothed']:.3f} m, base model {d['benign_ade_base']:.3f} m; "
             f"{d['seconds_per_scenario']:.2f} s "
             f"per scenario.", ""]
    rows = []
    by_r = {c["radius_m"]: c for c in checks}
    for r in result.summary.to_dict(orient="records"):
        c = by_r.get(r["radius_m"])
        rows.append([f"{r['radius_m']:g}", r["scenarios"], f"{r['ade_upper']:.3f}",
                     f"{r['certified_within']:.2f}", f"{r['lateral_lower']:.3f} / {r['lateral_upper']:.3f}",
                     f"{r['longitudinal_lower']:.3f} / {r['longitudinal_upper']:.3f}", f"{r['bounded_share']:.2f}",
                     f"{r['benign_ade_smoothed']:.3f}", f"{r['benign_ade_base']:.3f}",
                     f"{c['confident_violations']} ({c['point_violations']}) / {c['scenarios']}, allowed {c['allowed']}"
                     if c else "—"])
    lines.append(tabulate(rows, tablefmt="github", headers=[
        "radius (m)", "n", "ADE bound (m)", f"ADE <= {s['within_m']:g} m", "lateral bound (lo / hi)",
        "longitudinal bound (lo / hi)", "finite", "smoothed ADE", "base ADE", "check: left the box"]))
    lines += ["", "ADE bound: the mean over scenarios of the certified upper bound of the smoothed model's ADE; "
              "lateral / longitudinal: of the certified lower and upper bound of the signed deviation (right, ahead "
              "positive; the benign directions of travel, as the metrics); finite: share of scenarios with a finite "
              "box. Check: scenarios whose attacked smoothed output left its box beyond its own confidence interval "
              "(as a point estimate in brackets).", ""]
    return "\n".join(lines)


def write_certify(result: Any, checks: list[dict[str, Any]], out_dir: Path, title: str = "") -> list[Path]:
    """certify.json (settings, summary, checks), certify.md and records.parquet under ``out_dir``."""
    from trajrobust.io import atomic_write_bytes, atomic_write_text

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "certify.json", out / "certify.md", out / "records.parquet"]
    doc = {**result.to_dict(), "counts": result.counts, "checks": checks}
    atomic_write_text(paths[0], json.dumps(doc, indent=1, sort_keys=True, default=float) + "\n")
    atomic_write_text(paths[1], render(result, checks, title))
    buf = io.BytesIO()
    result.records.to_parquet(buf, index=False)
    atomic_write_bytes(paths[2], buf.getvalue())
    return paths


def add_parser(sub: argparse._SubParsersAction) -> None:
    from trajrobust.certify import DEFAULT_ALPHA, DEFAULT_RADII, DEFAULT_SAMPLES, DEFAULT_SIGMA_M

    p = sub.add_parser("certify", help="certified bounds of a trained defense by randomised (median) smoothing",
                       description=__doc__.split("\n\n")[0])
    add_run_options(p, test_attack=False)
    p.set_defaults(defense="original", train_attack="ade")
    p.add_argument("--sigma", type=positive_metres, default=DEFAULT_SIGMA_M,
                   help="noise scale on each history coordinate (m; default %(default)s)")
    p.add_argument("--samples", type=integer_in(2, 1_000_000), default=DEFAULT_SAMPLES,
                   help="noisy forward passes N per scenario (default %(default)s)")
    p.add_argument("--alpha", type=open_fraction, default=DEFAULT_ALPHA,
                   help="a scenario's bounds hold together with probability 1 - alpha (default %(default)s)")
    p.add_argument("--radii", type=radii_list, default=DEFAULT_RADII,
                   help="comma list of l2 radii of the history perturbation (m; default 0.1,0.25,0.5,1)")
    p.add_argument("--aggregate", choices=["median", "mean"], default="median",
                   help="per-coordinate median (Chiang et al. 2020) or clamped mean (Bahari et al. 2025)")
    p.add_argument("--clamp-m", type=positive_metres, default=None,
                   help="the clamped mean's half-width around the last observed position "
                        "(default speed limit x horizon)")
    p.add_argument("--within", type=positive_metres, default=2.0,
                   help="report the share of scenarios whose certified ADE bound is at most this (m; default 2)")
    p.add_argument("--scenarios", type=integer_in(1, 10_000_000), default=None,
                   help="certify this many of the seeded evaluation subset's draw (default the preset's subset)")
    p.add_argument("--check-scenarios", type=integer_in(0, 10_000_000), default=0,
                   help="also attack the smoothed model at every radius on the first K of the certified scenarios "
                        "(at most --scenarios; default 0: no check)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default certify/<dataset>/<preset>/<cell>)")
    add_common_options(p)
    p.set_defaults(func=cmd_certify)
