"""The record of the numerical environment, and which of its entries decide the bits of a reward."""
import copy
import json

from approxik.environment import NUMERICAL_PACKAGES, numerical_environment, numerics_differences, same_numerics


def test_the_record_is_plain_data_with_versions_and_cpu():
    env = numerical_environment()
    assert json.loads(json.dumps(env)) == env
    assert set(env["packages"]) == set(NUMERICAL_PACKAGES) and env["packages"]["numpy"]
    assert env["cpu"]["llvm_host"] and isinstance(env["cpu"]["features"], list)
    assert same_numerics(env, copy.deepcopy(env)) and numerics_differences(env, env) == []


def test_versions_cpu_model_and_math_features_decide_other_entries_do_not():
    env = numerical_environment()
    for path, value in ((("packages", "numba"), "0.1"), (("cpu", "llvm_host"), "another-cpu"),
                        (("cpu", "features"), ["sse4.1"]), (("machine",), "aarch64"), (("python",), "3.99")):
        other = copy.deepcopy(env)
        target = other
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
        assert not same_numerics(env, other), path
        assert any(d.startswith(".".join(path)) for d in numerics_differences(env, other)), path
    other = copy.deepcopy(env)
    other["cpu"]["blas"] = {"internal_api": "openblas", "version": "0", "architecture": "Prescott"}
    assert not same_numerics(env, other)  # CMA-ES's linear algebra
    other = copy.deepcopy(env)
    other["cpu"]["numba_target"] = "generic"  # measured not to change a result
    other["cpu"]["numpy_simd"] = ["SSE2"]
    assert same_numerics(env, other)


def test_the_summary_records_the_environment(tmp_path):
    from coordinator.experiment import ExperimentConfig
    from coordinator.service import Coordinator

    cfg = ExperimentConfig(problem="viapoint", spaces=["joint"], runs=1, episodes=21)
    coord = Coordinator(cfg, str(tmp_path), progress=False)
    data = coord.finish(coord.run_in_process())
    assert same_numerics(data["environment"], numerical_environment())
    assert json.loads((tmp_path / "summary.json").read_text())["environment"] == data["environment"]
