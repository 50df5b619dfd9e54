"""Hardening round 2: numeric options and addresses that used to change a measurement in silence."""

from __future__ import annotations

import math

import pytest

from trajrobust.audit import AuditSettings
from trajrobust.cli import main
from trajrobust.runner import RunConfig, Runner


@pytest.mark.parametrize("argv, option", [
    (["run", "--tau", "nan"], "--tau"),  # was: success 0 for every attack
    (["run", "--tau", "-1"], "--tau"),  # was: success 1
    (["run", "--tau", "inf"], "--tau"),
    (["matrix", "--tau", "0"], "--tau"),
    (["audit", "--margin", "nan"], "--margin"),  # was: check G off
    (["audit", "--margin", "-1"], "--margin"),  # was: check G forced
    (["audit", "--margin", "x"], "--margin"),
])
def test_numeric_options_are_refused_at_the_command_line(argv, option, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {option}" in err and ("finite number" in err or "not a number" in err)


@pytest.mark.parametrize("tau", [math.nan, -1.0, 0.0, math.inf, True])
def test_the_python_api_refuses_a_bad_success_threshold(tau):
    with pytest.raises(ValueError, match="success_tau_m"):
        Runner(RunConfig(preset="smoke", success_tau_m=tau, progress=False))


@pytest.mark.parametrize("field", ["margin_m", "rising_share", "fd_tolerance", "fd_step_m"])
def test_audit_settings_refuse_non_finite_or_negative_numbers(field):
    for bad in (math.nan, -0.5):
        with pytest.raises(ValueError, match="audit settings"):
            AuditSettings(**{field: bad})
    with pytest.raises(ValueError, match="fd_step_m"):
        AuditSettings(fd_step_m=0.0)
    AuditSettings(margin_m=0.0)  # zero is a valid margin


def test_bench_list_prints_no_control_characters_from_a_plugin(monkeypatch, capsys):
    """A distribution's version string with an ANSI escape reached the terminal raw."""
    from trajrobust.registry import DEFENSES, Entry, printable

    class Evil:
        """Looks \x1b[2J harmless."""

    DEFENSES.names()  # loaded first, so the fake entry is not overwritten by discovery
    monkeypatch.setitem(DEFENSES._entries, "evil", Entry("evil", Evil, "evil-dist 1.0\x1b[31m"))
    assert main(["list", "defenses"]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "evil-dist 1.0\\x1b[31m" in out and "Looks \\x1b[2J harmless." in out
    assert printable("a\tb\nc\u200bd é") == "a\\tb\\nc\\u200bd é"


# -- the site reads only valid, finite cards and pictures that are regular files -----------------

import json  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
from pathlib import Path  # noqa: E402

from trajrobust.report.site import load_cards  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _smoke_cards(tmp_path: Path) -> tuple[Path, Path]:
    dest = tmp_path / "cards"
    shutil.copytree(ROOT / "results" / "smoke" / "leaderboard", dest / "leaderboard")
    card = sorted((dest / "leaderboard").glob("*/*/ssat.json"))[0]
    return dest, card


def _edit(card: Path, fn) -> None:
    data = json.loads(card.read_text())
    fn(data)
    card.write_text(json.dumps(data))


@pytest.mark.parametrize("text, message", [
    ("[]", "a card is a JSON object, not list"),
    ('{"rank": ', "not JSON"),
    (b"\xff\xfe", "not UTF-8"),
])
def test_a_malformed_card_file_is_one_line_naming_it(tmp_path, text, message):
    folder, card = _smoke_cards(tmp_path)
    card.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ValueError, match=message) as exc:
        load_cards(folder)
    assert str(card) in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize("edit, where", [
    (lambda c: c.update(rank="1"), "rank"),
    (lambda c: c.update(seeds=None), "seeds"),
    (lambda c: c.update(metrics=None), "metrics"),
    (lambda c: c["robust_error"].update(mean=float("inf")), "robust_error/mean"),
    (lambda c: c["mitigation_pct"].update(mean=float("nan")), "mitigation_pct/mean"),
])
def test_a_card_against_the_schema_or_with_a_non_finite_number_is_refused(tmp_path, edit, where):
    """These gave a traceback, or (Infinity, NaN: Python's json writes them) a blank page with rc 0."""
    folder, card = _smoke_cards(tmp_path)
    _edit(card, edit)
    with pytest.raises(ValueError, match=where) as exc:
        load_cards(folder)
    assert str(card) in str(exc.value)


def test_links_are_not_followed_and_devices_not_read(tmp_path):
    folder, card = _smoke_cards(tmp_path)
    card.unlink()
    os.symlink("/dev/zero", card)  # was: MemoryError
    with pytest.raises(ValueError, match="regular file"):
        load_cards(folder)
    folder, card = _smoke_cards(tmp_path / "b")
    secret = tmp_path / "secret.png"
    secret.write_bytes(b"\x89PNG\r\n\x1a\n" + b"private")
    picture = card.with_suffix(".png")
    if picture.exists():
        picture.unlink()
    os.symlink(secret, picture)  # was: embedded and published
    with pytest.raises(ValueError, match="regular file"):
        load_cards(folder)


def test_the_site_checks_that_a_boards_cards_measure_the_same_thing(tmp_path, capsys):
    folder, card = _smoke_cards(tmp_path)
    _edit(card, lambda c: c["card"]["threat_model"]["optimizer_settings"].update(step_m=0.01))
    assert main(["leaderboard", "--site", str(tmp_path / "site"), "--cards", str(folder)]) == 2
    err = capsys.readouterr().err
    assert "not comparable" in err and "optimizer_settings.step_m" in err and not (tmp_path / "site").exists()


# -- a model that fails under attack fails the run ------------------------------------------------

import torch  # noqa: E402

from trajrobust.attacks.contract_fixtures import ContractPredictor, contract_batch  # noqa: E402
from trajrobust.attacks.pgd import NonFiniteOutput, run_attack  # noqa: E402
from trajrobust.datasets.limits import PhysicalLimits  # noqa: E402
from trajrobust.presets import AttackBudget  # noqa: E402

LOOSE = PhysicalLimits(1e3, 1e4, 1e4, 1e6, 1e6, source="test: loose")


class _NanGrad(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        return x.clone()

    @staticmethod
    def backward(ctx, grad):
        return grad * float("nan")


class NanUnderAttack(torch.nn.Module):
    """A plugin that returns NaN for any perturbed history (it looked robust: attacked = benign, success 0)."""

    def __init__(self, grad_nan: bool = False):
        super().__init__()
        self.inner, self.grad_nan = ContractPredictor(seed=0).double(), grad_nan

    def forward(self, batch, hist):
        pred = self.inner(batch, hist)
        if self.grad_nan:  # finite output, NaN input gradient
            return self.inner(batch, _NanGrad.apply(hist))
        moved = (hist - batch.hist).abs().flatten(1).amax(1) > 0
        return type(pred)(traj=torch.where(moved[:, None, None, None], torch.nan, pred.traj), scores=pred.scores)


@pytest.mark.parametrize("grad_nan, what", [(False, "prediction"), (True, "input gradient")])
def test_non_finite_output_under_attack_fails_naming_the_scenario(grad_nan, what):
    batch = contract_batch(n=4)
    budget = AttackBudget(iterations=3, restarts=1, subset=None)
    with pytest.raises(NonFiniteOutput, match=f"{what} is not finite for scenario '{batch.scenario_id[0]}'"):
        run_attack(NanUnderAttack(grad_nan), batch, "ade", budget, LOOSE, seed=0)
    res = run_attack(ContractPredictor(seed=0).double(), batch, "ade", budget, LOOSE, seed=0)  # a sound model passes
    assert torch.isfinite(res.adv_hist).all()


# -- replay files are validated before use --------------------------------------------------------

import io  # noqa: E402
import zipfile  # noqa: E402

import numpy as np  # noqa: E402

from trajrobust.replay import check_bound, load_replay  # noqa: E402

IDS, HIST = np.array(["s0", "s1"]), np.zeros((2, 6, 2))


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def _huge_header(path: Path) -> None:
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (10**12, 6, 2)})
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("scenario_id.npy", _npy(IDS))
        z.writestr("hist.npy", header.getvalue() + b"\0" * 64)
        z.writestr("adv_hist.npy", header.getvalue())


@pytest.mark.parametrize("make, message", [
    (lambda p: p.write_bytes(b""), "not a bench run --export file"),  # each of these was a traceback
    (lambda p: p.write_bytes(_npy(HIST)), "not a bench run --export file"),  # a .npy named .npz
    (lambda p: np.savez(p, scenario_id=IDS, hist=np.full((2, 6, 2), "x"), adv_hist=HIST), "floating-point"),
    (lambda p: (np.savez(p, scenario_id=IDS, hist=HIST, adv_hist=HIST), p.write_bytes(p.read_bytes()[:300])),
     "not a bench run --export file"),
    (_huge_header, "claims shape"),  # was an allocation of 96 TB
    (lambda p: np.savez(p, scenario_id=np.array(["s0"] * 2), hist=HIST, adv_hist=HIST), "appears more than once"),
    (lambda p: np.savez(p, scenario_id=np.arange(2), hist=HIST, adv_hist=HIST), "array of strings"),
])
def test_a_bad_replay_file_is_one_line_naming_it(tmp_path, make, message):
    path = tmp_path / "ade.npz"
    make(path)
    with pytest.raises(ValueError, match=message) as exc:
        load_replay(path)
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)


def test_a_replayed_perturbation_beyond_the_bound_is_refused(tmp_path):
    np.savez(tmp_path / "ade.npz", scenario_id=IDS, hist=HIST, adv_hist=HIST + np.array([0.6, 0.0]))
    check_bound(load_replay(tmp_path / "ade.npz"), 1.0, "ade.npz")  # 0.6 m: within
    np.savez(tmp_path / "far.npz", scenario_id=IDS, hist=HIST, adv_hist=HIST + np.array([50.0, 0.0]))
    with pytest.raises(ValueError, match="s0's perturbation moves a frame 50 m, beyond the 1 m bound"):
        check_bound(load_replay(tmp_path / "far.npz"), 1.0, "far.npz")


def test_a_bad_replay_folder_fails_before_any_training(tmp_path, monkeypatch, capsys):
    """An empty replay folder failed only after the whole run was done."""
    from trajrobust import runner as R

    def no_training(self, *a, **k):
        raise AssertionError("trained before checking --replay")

    monkeypatch.setattr(R.Runner, "run", no_training)
    (tmp_path / "rep").mkdir()
    argv = ["run", "--preset", "smoke", "--replay", str(tmp_path / "rep"), "--no-track", "--cache-dir", str(tmp_path / "c")]
    assert main(argv) == 2 and "no <attack>.npz files" in capsys.readouterr().err
    hist20 = np.zeros((2, 20, 2))  # smoke's history length
    np.savez(tmp_path / "rep" / "ade.npz", scenario_id=IDS, hist=hist20, adv_hist=hist20 + 3.0)
    assert main(argv) == 2 and "beyond the 1 m bound" in capsys.readouterr().err


# -- a run export's manifest and arrays are checked on open ---------------------------------------

from trajrobust.store.source import ExportSource  # noqa: E402


def _export(tmp_path: Path) -> Path:
    dest = tmp_path / "runs"
    shutil.copytree(ROOT / "results" / "smoke" / "runs", dest)
    return dest


@pytest.mark.parametrize("edit, message", [
    (lambda m: [], "a manifest must be a JSON object, not list"),  # each was a traceback
    (lambda m: {**m, "files": list(m["files"])}, "'files' must map names to strings"),
    (lambda m: {**m, "records": {"r": 3}}, "'records' must map names to strings"),
    (lambda m: {**m, "files": {**m["files"], "../../etc/passwd": "0" * 64}}, "is not a file name of this folder"),
    # the audits' records (bench verify re-evaluates them): files of this folder, hashed like the rest
    (lambda m: {**m, "audit_records": {"r": 3}}, "'audit_records' must map names to strings"),
    (lambda m: {**m, "audit_records": {"r": "../audit.parquet"}}, "is not a file name of this folder"),
    (lambda m: {**m, "audit_records": {"r": "audit-records-0.parquet"}}, "'files' does not list audit-records-0"),
])
def test_a_malformed_export_manifest_is_one_line_naming_it(tmp_path, edit, message):
    folder = _export(tmp_path)
    manifest = folder / "manifest.json"
    manifest.write_text(json.dumps(edit(json.loads(manifest.read_text()))))
    with pytest.raises(ValueError, match=message) as exc:
        ExportSource(folder)
    assert str(manifest) in str(exc.value)


def test_an_exports_array_with_forged_dimensions_is_refused_before_reading(tmp_path):
    import hashlib

    folder = _export(tmp_path)
    _huge_header(folder / "exports.npz")
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["files"]["exports.npz"] = hashlib.sha256((folder / "exports.npz").read_bytes()).hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))
    source = ExportSource(folder)
    with pytest.raises(ValueError, match="claims shape"):
        source.export("any", "ade")


def test_a_symlink_planted_in_an_output_folder_is_replaced_not_followed(tmp_path):
    """bench audit --out and fig_budget.png overwrote the file a planted symlink pointed to."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from trajrobust.io import atomic_write_figure, atomic_write_text

    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    out = tmp_path / "out"
    out.mkdir()
    for name in ("audit.json", "fig_budget.png"):
        os.symlink(victim, out / name)
    atomic_write_text(out / "audit.json", "{}")
    fig = plt.figure()
    atomic_write_figure(out / "fig_budget.png", fig)
    plt.close(fig)
    assert victim.read_text() == "keep me"
    assert not (out / "audit.json").is_symlink() and (out / "fig_budget.png").read_bytes()[:4] == b"\x89PNG"


# -- the runtime check before a run's results are stored ------------------------------------------

from trajrobust.api import Prediction, ScenarioSet  # noqa: E402
from trajrobust.attacks.contract_fixtures import contract_scenarios  # noqa: E402
from trajrobust.model.contract import ModelCheckFailed, runtime_check  # noqa: E402


def _contract_set() -> ScenarioSet:
    scen = contract_scenarios(4)
    return ScenarioSet(dataset="contract", split="test", scenarios=scen, limits=LOOSE, dt_s=0.1,
                       t_hist=scen[0].t_hist, t_fut=scen[0].t_fut, has_map=False)


class _Wrapped:
    def __init__(self, fn):
        self.model, self.fn = ContractPredictor(seed=0).double(), fn

    def __call__(self, batch, hist):
        return self.fn(self.model(batch, hist.double()), batch, hist)


@pytest.mark.parametrize("fn, message", [
    (lambda p, b, h: Prediction(traj=p.traj[:, :, :1], scores=p.scores), "traj has shape"),  # a one-step future
    (lambda p, b, h: Prediction(traj=p.traj[:, :1], scores=p.scores[:, :1]), "traj has shape"),  # K = 1
    (lambda p, b, h: Prediction(traj=p.traj.detach(), scores=p.scores), "input gradient on a benign history is missing"),
    (lambda p, b, h: Prediction(traj=p.traj.detach() + 0 * h.sum(), scores=p.scores), "is zero"),
    (lambda p, b, h: Prediction(traj=torch.where((h - b.hist).abs().amax() > 0, torch.nan, p.traj), scores=p.scores),
     "non-finite outputs on a perturbed history"),
])
def test_a_model_that_cannot_be_measured_fails_before_anything_is_stored(fn, message):
    with pytest.raises(ModelCheckFailed, match=message):
        runtime_check(_Wrapped(fn), _contract_set(), num_modes=3, num_scales=2)
    runtime_check(_Wrapped(lambda p, b, h: p), _contract_set(), num_modes=3, num_scales=2)  # a sound model passes


@pytest.mark.parametrize("make", ["file", "symlink", "under-a-file"])
def test_audit_refuses_an_unwritable_out_before_any_training(make, tmp_path, capsys, monkeypatch):
    """Case 19: `bench audit --out FILE` used to fail only after the model was trained and audited."""
    import trajrobust.runner as R

    target = tmp_path / "out"
    if make == "file":
        target.write_text("x")
    elif make == "symlink":
        (tmp_path / "real").mkdir()
        target.symlink_to(tmp_path / "real")
    else:
        target.write_text("x")
        target = target / "inner"
    monkeypatch.setattr(R.Runner, "model", lambda *a, **k: pytest.fail("trained before checking --out"))
    rc = main(["audit", "--preset", "smoke", "--out", str(target), "--no-track", "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert f"--out {target}" in err and ("symlink" in err or "is a file" in err)


def test_a_bare_missing_key_is_reported_as_a_missing_field_with_where_it_was_looked_up():
    """Case 18: a lookup in a file's record printed just `'seed'`."""
    from trajrobust.cli import error_line

    def read(record):
        return record["seed"]

    try:
        read({})
    except KeyError as exc:
        line = error_line(exc)
    assert line == "a record has no field 'seed': the input this command read lacks it"
    assert "unknown defense 'x'; have: a, b" in error_line(KeyError("unknown defense 'x'; have: a, b"))


# -- round 3 (a red team of the fixes): outputs, site, replay, audit, options ---------------------

@pytest.fixture(scope="module")
def smoke_test_split(tmp_path_factory):
    runner = Runner(RunConfig(preset="smoke", cache_dir=str(tmp_path_factory.mktemp("cache")), progress=False))
    return runner, runner.split("test")


def _replay_of(split, n: int = 4, shift=None) -> dict[str, np.ndarray]:
    sc = split.scenarios[:n]
    hist = np.stack([s.hist_xy_m for s in sc]).astype(np.float64)
    adv = hist + (shift(hist) if shift is not None else 0.0)
    return {"scenario_id": np.array([s.scenario_id for s in sc]), "hist": hist, "adv_hist": adv}


def test_a_replay_is_checked_against_the_split_before_training(smoke_test_split, tmp_path):
    """Replays of 0 scenarios, of an unknown attack's name, of another history length, and a
    within-bound zigzag no car can drive were scored (or failed after training, naming no file)."""
    from trajrobust.replay import check_replays

    runner, split = smoke_test_split
    budget, bs, ns = runner.preset.eval_attack, runner.preset.eval_batch_size, runner.preset.model.num_scales

    def check(name, arrays):
        path = tmp_path / f"{name}.npz"
        np.savez(path, **arrays)
        check_replays({name: (path, load_replay(path))}, split, budget, bs, ns)

    check("ade", _replay_of(split))  # the benign histories themselves: feasible
    smooth = lambda h: np.full_like(h, 0.05)  # noqa: E731 (a constant offset keeps every derivative)
    check("lateral", _replay_of(split, shift=smooth))
    zigzag = lambda h: 0.9 * np.stack([(-1.0) ** np.arange(h.shape[1]), np.zeros(h.shape[1])], axis=-1)[None]  # noqa: E731
    with pytest.raises(ValueError, match="breaks the .* limit .*its benign trace keeps it"):
        check("ade", _replay_of(split, shift=zigzag))
    with pytest.raises(ValueError, match="foo.npz: the file's name must be an attack's"):
        check("foo", _replay_of(split))
    short = {k: (v[:, :10] if k != "scenario_id" else v) for k, v in _replay_of(split).items()}
    with pytest.raises(ValueError, match="ade.npz: histories of 10 frames, this run's test split has 20"):
        check("ade", short)
    np.savez(tmp_path / "empty.npz", scenario_id=np.array([], dtype=str), hist=np.zeros((0, 20, 2)),
             adv_hist=np.zeros((0, 20, 2)))
    with pytest.raises(ValueError, match="empty.npz: holds no scenarios"):
        load_replay(tmp_path / "empty.npz")


def test_nan_mode_scores_under_attack_fail_the_attack_naming_the_scenario():
    """Only the trajectories were checked: NaN scores picked an arbitrary top mode and were stored."""
    import torch

    from trajrobust.attacks.passes import NonFiniteOutput, require_finite

    class B:
        scenario_id = ["a", "b"]

    class A:
        name = "ade"

    scores = torch.tensor([[0.1, 0.9], [float("nan"), 0.2]])
    with pytest.raises(NonFiniteOutput, match="mode scores is not finite for scenario 'b'"):
        require_finite(scores, B(), A(), "mode scores")


def test_the_audit_reads_a_nan_finite_difference_check_as_failed_not_passed():
    from trajrobust.audit import _flags

    per_member = {"pgd": __import__("pandas").DataFrame({"attack_metric_benign": [1.0, 1.0]})}
    summary = [{"objective": "ade", "member": "pgd", "attacked": 2.0}]
    curves = {"pgd": {"iterations": [2.0, 2.0, 2.0, 2.0]}}
    s = AuditSettings()
    nan = _flags("ade", summary, curves, {"median_rel_error": float("nan")}, per_member, 1.0, s)
    assert nan["gradient_mismatch"] is True
    ok = _flags("ade", summary, curves, {"median_rel_error": 0.01}, per_member, 1.0, s)
    assert ok["gradient_mismatch"] is False
    skipped = {"median_rel_error": float("nan"), "skipped": "randomized defense"}
    assert _flags("ade", summary, curves, skipped, per_member, 1.0, s)["gradient_mismatch"] is False


@pytest.mark.parametrize("argv, option", [
    (["run", "--label-fraction", "nan"], "--label-fraction"), (["run", "--label-fraction", "2"], "--label-fraction"),
    (["run", "--seed", "-1"], "--seed"), (["run", "--seed", "99999999999999999999"], "--seed"),
    (["run", "--threads", "-2"], "--threads"), (["matrix", "--threads", "0"], "--threads"),
    (["tables", "--out", "x", "--bootstrap", "-5"], "--bootstrap"),
    (["leaderboard", "--bootstrap", "10000000000"], "--bootstrap"),
])
def test_more_numeric_options_are_refused_at_the_command_line(argv, option, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and f"argument {option}" in capsys.readouterr().err


def test_a_plugins_import_error_reaches_the_terminal_without_its_escapes(monkeypatch):
    from trajrobust.registry import printable

    msg = printable("trajrobust: model plugin 'x' failed to load (ImportError: \x1b[2Jboom)")
    assert "\x1b" not in msg and "\\x1b[2Jboom" in msg
    import inspect

    from trajrobust import registry

    assert "msg = printable(" in inspect.getsource(registry)  # the warning goes through it


def _rehash(folder: Path) -> None:
    """A hostile editor's last step: the manifest's hashes recomputed for the edited files."""
    import hashlib

    m = json.loads((folder / "manifest.json").read_text())
    m["files"] = {n: hashlib.sha256((folder / n).read_bytes()).hexdigest() for n in m["files"]}
    (folder / "manifest.json").write_text(json.dumps(m))


def _edit_json(name, fn):
    def edit(folder):
        path = folder / name
        path.write_text(json.dumps(fn(json.loads(path.read_text()))))
    return edit


def _edit_runs(fn):
    import pandas as pd

    def edit(folder):
        df = pd.read_parquet(folder / "runs.parquet")
        fn(df).to_parquet(folder / "runs.parquet")
    return edit


def _first_metric(df):
    return next(c for c in df.columns if str(c).startswith("v1/"))


def _set(df, col, value):
    df = df.copy()
    df[col] = df[col].astype(object)
    df.loc[0, col] = value
    return df


@pytest.mark.parametrize("edit, when, message", [
    (lambda f: (f / "configs.json").write_text("{not json"), "open", "configs.json: not JSON"),
    (_edit_json("configs.json", lambda c: []), "open", "configs.json: the runs' configurations must be a JSON object"),
    (_edit_json("configs.json", lambda c: {}), "open", "configs.json: run .*: no configuration object"),
    (_edit_json("configs.json", lambda c: {k: {**v, "spec": {**v["spec"], "eval_budget": "x"}} for k, v in c.items()}),
     "open", "spec.eval_budget must be an object"),
    (_edit_json("matrix_runs.json", lambda m: {"a": 1}), "matrix", "matrix_runs.json: the matrix runs must be a JSON array"),
    (_edit_json("matrix_runs.json", lambda m: [{**m[0], "wall_seconds": "fast"}]), "matrix",
     "wall_seconds must be a finite number"),
    (_edit_runs(lambda df: df.drop(columns="seed")), "open", "runs.parquet: no column seed"),
    (_edit_runs(lambda df: df.assign(seed=df["seed"] + 0.5)), "open", "seed '0.5' is not a whole number"),
    (_edit_runs(lambda df: _set(df, _first_metric(df), float("inf"))), "open", "is infinite"),
    (_edit_json("manifest.json", lambda m: {**m, "runs": 999}), "open", "the manifest says 999"),
    (_edit_json("manifest.json", lambda m: {**m, "preset": "quick"}), "open", "the manifest says 'quick'"),
    (_edit_json("manifest.json", lambda m: {**m, "files": {}}), "open", "'files' does not list"),
    (lambda f: (f / "exports.npz").write_bytes(b"PK\x03\x04garbage"), "export", "exports.npz: not the export's arrays"),
])
def test_a_hostile_export_is_refused_naming_its_file(tmp_path, edit, when, message):
    """Each was a traceback, a cryptic line, or silently accepted (the red team of round 3)."""
    folder = _export(tmp_path)
    edit(folder)
    if "manifest" not in message and "'files'" not in message:
        _rehash(folder)
    with pytest.raises(ValueError, match=message) as exc:
        source = ExportSource(folder)
        cells = source.cells(None)
        if when == "matrix":
            source.matrix_runs(None, "smoke")
        if when == "export":
            source.export(str(cells["run_id"].iloc[0]), "ade")
    assert str(folder) in str(exc.value) and "\n" not in str(exc.value)


def test_an_exports_arrays_of_the_wrong_shape_or_a_planted_link_are_refused(tmp_path):
    import numpy as np

    folder = _export(tmp_path)
    with np.load(folder / "exports.npz") as z:
        arrays = {k: z[k] for k in z.files}
    key = next(k for k in arrays if k.endswith("/hist"))
    arrays[key] = arrays[key][..., :1]  # (n, T, 1): broadcast into nonsense before
    np.savez_compressed(folder / "exports.npz", **arrays)
    _rehash(folder)
    run, attack = key.split("/")[:2]
    with pytest.raises(ValueError, match="exports.npz: .*/hist has dtype float64 and shape"):
        ExportSource(folder).export(run, attack)
    (folder / "extra.parquet").symlink_to(folder / "runs.parquet")
    with pytest.raises(ValueError, match="extra.parquet: a link"):
        ExportSource(folder)


def test_a_card_nested_two_hundred_thousand_deep_is_one_line(tmp_path):
    from trajrobust.report.cards import read_card

    path = tmp_path / "deep.json"
    path.write_text("[" * 200_000 + "]" * 200_000)
    with pytest.raises(ValueError, match="deep.json: nested too deeply to be a card"):
        read_card(path)
