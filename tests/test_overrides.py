"""``--set FIELD=VALUE``: typed, checked against the field it replaces, typos named."""

from __future__ import annotations

import pytest

from trajrobust.overrides import apply_overrides
from trajrobust.presets import get_preset

QUICK = get_preset("quick")


@pytest.mark.parametrize("item, message", [
    ("train.epochs=abc", "epochs takes a whole number, got 'abc'"),
    ("train.epochs=2.5", "epochs takes a whole number"),
    ("train.epochs=null", "epochs cannot be null"),
    ("train.lr_steps=4", "lr_steps takes a list"),
    ("sizes.trian=3", "sizes has train, val and test, not 'trian'"),
    ("sizes.train=0", "a size is a positive whole number"),
    ("train.epchs=3", "train has no field 'epchs' (it has: epochs, batch_size"),
    ("eval_attack.eps_m=-1", "eps_m must be > 0"),
    ("eval_attack.sign_gradient=1", "sign_gradient takes true or false"),
])
def test_bad_overrides_are_refused_with_what_is_wrong(item, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        apply_overrides(QUICK, [item])


def test_good_overrides_take_the_fields_type():
    p = apply_overrides(QUICK, ["train.lr=1", "train.lr_steps=[4,5]", "eval_attack.subset=null", "sizes.train=400"])
    assert p.train.lr == 1.0 and isinstance(p.train.lr, float)
    assert p.train.lr_steps == (4, 5) and p.eval_attack.subset is None and p.sizes["train"] == 400


def test_bench_run_reports_a_bad_override_in_one_line(capsys):
    from trajrobust.cli import main

    assert main(["run", "--preset", "smoke", "--set", "train.epochs=abc", "--no-track", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bench: error: preset override 'train.epochs=abc': epochs takes a whole number")
    assert "Traceback" not in err


def test_unknown_defense_options_and_train_attacks_list_the_valid_ones(capsys):
    from trajrobust.cli import main

    assert main(["run", "--preset", "smoke", "--defense", "mixup-ssat", "--option", "mixup_ration=2", "--no-track"]) == 2
    err = capsys.readouterr().err
    assert "has no option 'mixup_ration'; its options: " in err and "mixup_ratio (default 2.0)" in err
    assert main(["run", "--preset", "smoke", "--defense", "original", "--train-attack", "adee", "--no-track"]) == 2
    assert "unknown attack 'adee'; valid: " in capsys.readouterr().err


def test_a_bad_cache_dir_or_tracking_uri_fails_before_any_work(tmp_path, capsys):
    from trajrobust.cli import main

    afile = tmp_path / "a-file"
    afile.write_text("x")
    base = ["run", "--preset", "smoke", "--test-attack", "none", "--quiet"]
    assert main([*base, "--no-track", "--cache-dir", str(afile)]) == 2
    assert f"--cache-dir {afile}: is a file, not a folder" in capsys.readouterr().err
    assert main([*base, "--cache-dir", str(tmp_path / "c"), "--tracking-uri", "garbage://x"]) == 2
    assert "--tracking-uri 'garbage://x': cannot be used" in capsys.readouterr().err
    assert not (tmp_path / "c" / "models").exists()  # nothing was trained


def test_every_command_offers_every_builtin_preset():
    """The CLI lists the presets by hand (importing them would load torch for `bench --help`)."""
    from trajrobust.cli import build_parser
    from trajrobust.presets import BUILTIN_PRESETS

    parser = build_parser()
    for command in (["run"], ["perf", "attack"]):
        sub = parser
        for name in command:
            sub = next(a for a in sub._actions if isinstance(a, __import__("argparse")._SubParsersAction)).choices[name]
        preset = next(a for a in sub._actions if a.dest == "preset")
        assert list(preset.choices) == list(BUILTIN_PRESETS), command
