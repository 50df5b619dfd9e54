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


def test_limits_computed_on_another_cpu_give_the_same_key():
    """Issue 28: a second machine (AVX2, no AVX-512) computed the quick split's lateral-acceleration
    limit as 62.10671322821562 against 62.10671322821534 here, and every key differed."""
    from trajrobust.runkey import key_limits

    a = _spec(limits={"lat_acc": 62.10671322821562, "speed": 23.6})
    b = _spec(limits={"speed": 23.6, "lat_acc": 62.10671322821534})
    assert run_key(a, "model") == run_key(b, "model") and run_key(a) == run_key(b)
    assert key_limits(a.limits) == {"lat_acc": 62.1067, "speed": 23.6}
    # a limit that really differs still changes the key
    assert run_key(_spec(limits={"lat_acc": 62.2, "speed": 23.6}), "model") != run_key(a, "model")


PROBE = """
import json, sys
import trajrobust  # first, as the bench command: it pins the kernels before numpy and torch load
import numpy, torch
from trajrobust.runner import RunConfig, Runner
from trajrobust.runkey import run_key
r = Runner(RunConfig(dataset="synthetic", preset="smoke", seed=0, defense="original", cache_dir=sys.argv[1],
                     progress=False))
spec = r.spec("original", "none")
print(json.dumps({"key": run_key(spec, "model"), "torch_cpu": torch.backends.cpu.get_cpu_capability()}))
"""
#: other CPUs, emulated: torch's kernels without AVX2 / AVX-512, numpy without its AVX2-level
#: dispatch, OpenBLAS's kernels of an older core (docs/DETERMINISM.md)
EMULATED = {
    "this machine": {},
    "no AVX2 (torch default kernels, numpy baseline, OpenBLAS Sandybridge)":
        {"ATEN_CPU_CAPABILITY": "default", "NPY_DISABLE_CPU_FEATURES": "X86_V3,X86_V4",
         "OPENBLAS_CORETYPE": "Sandybridge"},
    "AVX2 (torch avx2 kernels, OpenBLAS Haswell)": {"ATEN_CPU_CAPABILITY": "avx2", "OPENBLAS_CORETYPE": "Haswell"},
}


def test_one_configuration_has_one_key_under_every_emulated_cpu(tmp_path):
    """Each emulated CPU computes the smoke split's limits afresh (its own cache) and the model key
    from them: the key is the same on every CPU with AVX2 kernels. (The limits themselves agree
    here; key_limits absorbs the last-bit differences a real AVX-512 machine showed.)"""
    import json
    import os
    import subprocess
    import sys

    procs = {}
    for i, (name, env) in enumerate(EMULATED.items()):
        from trajrobust import kernels

        # every kernel variable cleared first: this test may itself run under an emulated CPU
        full = {k: v for k, v in os.environ.items() if k not in kernels.PINNED and k != kernels.SWITCH}
        procs[name] = subprocess.Popen([sys.executable, "-c", PROBE, str(tmp_path / f"cache{i}")], env={**full, **env},
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out = {}
    for name, p in procs.items():
        stdout, stderr = p.communicate(timeout=600)
        assert p.returncode == 0, f"{name}: {stderr[-2000:]}"
        out[name] = json.loads(stdout.strip().splitlines()[-1])
    no_avx2 = "no AVX2 (torch default kernels, numpy baseline, OpenBLAS Sandybridge)"
    assert out[no_avx2]["torch_cpu"] == "DEFAULT"
    assert out["this machine"]["torch_cpu"] == "AVX2"  # pinned (trajrobust.kernels), whatever this CPU has
    # every CPU with AVX2 or later runs the pinned kernels: one key; a CPU without AVX2 trains
    # another model, so its runs are keyed apart (the compute tag names its kernels)
    assert out["this machine"]["key"] == out["AVX2 (torch avx2 kernels, OpenBLAS Haswell)"]["key"]
    assert out[no_avx2]["key"] != out["this machine"]["key"]
