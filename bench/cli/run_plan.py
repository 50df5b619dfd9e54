"""What ``bench run`` prints before it starts: each model it will load or train (stage, model key,
cached or not) and the threat model its test attacks run under, in one line."""

from __future__ import annotations

from typing import Any

from trajrobust.runplan import CACHED, RESUMES, stages

#: what a budget's ``over_limits`` rule does with a scenario whose benign trace is already over the limits
OVER_LIMITS_SAID = {"exclude": "left out of the draw",
                    "strict": "kept in the draw, where no perturbation of them is feasible: they keep their benign history",
                    "raise": "attacked, each limit raised to the trace's own maximum"}
FEASIBILITY_SAID = {"joined": "the perturbed history joined to the real future", "history": "the perturbed history"}
STATE_SAID = {CACHED: "cached, loaded from {weights}", RESUMES: "to train, resuming from its checkpoints",
              "trains": "to train"}


def format_plan(runner: Any) -> str:
    """The stages, dependencies first, and the threat model line."""
    cfg = runner.cfg
    lines = [f"Plan: {cfg.defense} on {cfg.dataset} (preset {cfg.preset}, seed {cfg.seed}, predictor {cfg.model})"]
    for i, s in enumerate(stages(runner, cfg.defense, cfg.train_attack), 1):
        attack = f", under the {s.train_attack} attack" if s.train_attack != "none" else ""
        lines.append(f"  {i}. {s.defense} ({s.label}{attack}): model {s.model_key}, "
                     + STATE_SAID[s.state].format(weights=s.weights))
    if not getattr(runner.preset, "beat_constant_velocity", True):
        # smoke's models are a plumbing check: without this line its numbers read as results
        lines.append(f"Note: preset {cfg.preset} checks the plumbing only: its models are trained too briefly to beat "
                     "constant velocity, and the guard that refuses such a model is off. Its numbers are not results.")
    lines.append(threat_line(runner, list(cfg.test_attacks)))
    return "\n".join(lines)


def threat_line(runner: Any, test_attacks: list[str]) -> str:
    """Bound, feasibility and limits, iterations and draw, success threshold and settings, in one line."""
    if not test_attacks:
        return "Threat model: none (--test-attack none: benign evaluation only)"
    p, test = runner.preset, runner.split("test")
    b = p.eval_attack
    usable = sum(1 for s in test.scenarios if s.has_future)
    drawn = (f"a seeded draw of up to {b.subset} of the test split's {usable} scenarios" if b.subset is not None and b.subset < usable
             else f"all {usable} test scenarios")
    attacked = {s: attacked_count(runner, s) for s in p.eval_settings}
    settings = {"default": f"default ({b.optimizer} optimiser; benign traces over the limits "
                           f"{OVER_LIMITS_SAID[b.over_limits]}: {attacked.get('default')})",
                "paper": f"paper (Zhang et al.'s optimiser and fixed limits: {attacked.get('paper')})"}
    return (f"Threat model: {', '.join(test_attacks)} on the target's observed history, at most {b.eps_m:g} m per "
            f"frame, feasible ({FEASIBILITY_SAID[b.feasibility]}) under the test split's limits "
            f"({test.limits.source or 'no source'}); {b.iterations} iterations x {b.restarts} restarts on {drawn}; "
            f"success: moved by more than {runner.cfg.success_tau_m:g} m; settings: "
            + ", ".join(settings.get(s, s) for s in p.eval_settings))


def attacked_count(runner: Any, setting: str) -> str:
    """How many test scenarios ``setting`` attacks, known before any work: its budget's seeded draw
    after the over-limits rule (``exclude`` leaves those out first), as the evaluation draws it."""
    from trajrobust.evaluate import attack_population
    from trajrobust.settings import setting_budget

    budget = setting_budget(runner.preset.eval_attack, setting)
    drawn, _, over, flags = attack_population(runner.split("test"), budget, runner.cfg.seed)
    if budget.over_limits == "exclude":
        return f"{over} left out, {len(drawn)} attacked"
    return f"{len(drawn)} attacked, {int(flags[drawn].sum())} of them over the limits"
