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
