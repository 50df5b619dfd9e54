"""The run key changes with everything that determines a result, and only with that."""

from dataclasses import replace

from trajrobust.runkey import RunSpec, run_key


def _spec(**kw):
    base = RunSpec(dataset="synthetic", dataset_cache_keys={"train": "a", "val": "b", "test": "c"},
                   preset={"name": "quick", "sizes": {}, "model": {"width": 48}, "train": {}, "extra": {}},
                   seed=0, model_code_version="v1", defense="ssat", defense_config={"tau": 0.5},
                   train_attack="ade", train_budget={"iterations": 5}, limits={"speed": 30.0},
                   eval_budget={"iterations": 30}, success_tau_m=0.5)
    return replace(base, **kw)


def test_model_key_ignores_evaluation_but_result_key_does_not():
    a, b = _spec(), _spec(eval_budget={"iterations": 100})
    assert run_key(a, "model") == run_key(b, "model")
    assert run_key(a, "result", "ade") != run_key(b, "result", "ade")
    assert run_key(a, "result", "ade") != run_key(a, "result", "lateral")


def test_every_training_input_changes_the_model_key():
    k = run_key(_spec(), "model")
    for change in (dict(seed=1), dict(defense_config={"tau": 0.4}), dict(train_attack="lateral"),
                   dict(train_budget={"iterations": 6}), dict(limits={"speed": 31.0}), dict(model_code_version="v2"),
                   dict(dataset_cache_keys={"train": "z", "val": "b", "test": "c"}), dict(label_fraction=0.5)):
        assert run_key(_spec(**change), "model") != k, change


def test_no_train_attack_ignores_its_budget():
    a = _spec(train_attack="none", train_budget={"iterations": 5})
    b = _spec(train_attack="none", train_budget={"iterations": 9})
    assert run_key(a, "model") == run_key(b, "model")
