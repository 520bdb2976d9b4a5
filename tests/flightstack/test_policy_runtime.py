"""The onboard ONNX runtime refuses files it cannot fly (garbage, foreign, unknown or mismatching spec) and
runs the ones it can on one thread; `load_policy`, which every command uses, turns a name or a file into a
policy with one kind of refusal; `sim-bullet eval` and `flightstack fly --policy FILE.onnx` refuse a file
built for another scenario's specs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from flightstack.action import ActionSpec
from flightstack.baseline import FLOCKING_VARIANTS, FlockingBaseline
from flightstack.config import ConfigError
from flightstack.observation import ObservationSpec
from flightstack.policy_runtime import (
    POLICY_FORMAT,
    OnnxPolicy,
    PolicyFileError,
    check_policy,
    load_policy,
    resolve_policy,
)
from flightstack.scenario import load_scenario
from flightstack.zones import ZoneRadii
from sim_bullet import cli
from sim_bullet.env import SwarmEnvCore

SPEC = ObservationSpec(neighbour_slots=5, rays=12)
ACTION = ActionSpec()


def linear_tanh_model(obs_size: int, action_dims: int, metadata: dict[str, str] | None) -> onnx.ModelProto:
    """A tiny policy: tanh(obs @ W), batch axis dynamic, with the given metadata entries."""
    weights = np.random.default_rng(0).normal(0.0, 0.3, (obs_size, action_dims)).astype(np.float32)
    graph = helper.make_graph(
        [helper.make_node("MatMul", ["observation", "W"], ["z"]), helper.make_node("Tanh", ["z"], ["action"])],
        "policy",
        [helper.make_tensor_value_info("observation", TensorProto.FLOAT, ["batch", obs_size])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", action_dims])],
        initializer=[numpy_helper.from_array(weights, "W")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=9)
    for key, value in (metadata or {}).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    return model


def policy_metadata(obs_spec: ObservationSpec = SPEC, action_spec: ActionSpec = ACTION) -> dict[str, str]:
    return {"format": POLICY_FORMAT, **obs_spec.to_metadata(), **action_spec.to_metadata()}


def write_policy(path: Path, metadata: dict[str, str] | None, obs_size: int = SPEC.size) -> Path:
    onnx.save(linear_tanh_model(obs_size, ACTION.dims, metadata), str(path))
    return path


def test_random_bytes_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "garbage.onnx"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(PolicyFileError, match="not a loadable ONNX model"):
        OnnxPolicy(path, SPEC, ACTION)


def test_a_missing_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(PolicyFileError):
        OnnxPolicy(tmp_path / "absent.onnx", SPEC, ACTION)


def test_a_valid_onnx_file_without_the_format_entry_is_refused(tmp_path: Path) -> None:
    graph = helper.make_graph(
        [helper.make_node("Identity", ["x"], ["y"])],
        "identity",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", SPEC.size])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["batch", SPEC.size])],
    )
    path = tmp_path / "identity.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=9), str(path))
    with pytest.raises(PolicyFileError, match="format"):
        OnnxPolicy(path, SPEC, ACTION)


def test_a_foreign_format_is_refused_even_with_specs(tmp_path: Path) -> None:
    path = write_policy(tmp_path / "foreign.onnx", {**policy_metadata(), "format": "someone-elses-v1"})
    with pytest.raises(PolicyFileError, match="someone-elses-v1"):
        OnnxPolicy(path, SPEC, ACTION)


def test_a_mismatching_observation_spec_is_refused_naming_both_ids(tmp_path: Path) -> None:
    other = ObservationSpec(neighbour_slots=2, rays=12)
    path = write_policy(tmp_path / "k2.onnx", policy_metadata(other), obs_size=other.size)
    with pytest.raises(PolicyFileError) as caught:
        OnnxPolicy(path, SPEC, ACTION)
    assert other.spec_id in str(caught.value) and SPEC.spec_id in str(caught.value)


def test_a_mismatching_action_spec_is_refused_naming_both_ids(tmp_path: Path) -> None:
    path = write_policy(tmp_path / "fast.onnx", policy_metadata(action_spec=ActionSpec(max_speed_xy_m_s=2.0)))
    with pytest.raises(PolicyFileError) as caught:
        OnnxPolicy(path, SPEC, ACTION)
    assert ActionSpec(max_speed_xy_m_s=2.0).spec_id in str(caught.value) and ACTION.spec_id in str(caught.value)


@pytest.mark.parametrize("key", ["observation.version", "action.version"])
def test_an_unknown_spec_version_is_refused(tmp_path: Path, key: str) -> None:
    path = write_policy(tmp_path / "future.onnx", {**policy_metadata(), key: "swarm-future-v9"})
    with pytest.raises(PolicyFileError, match="swarm-future-v9"):
        OnnxPolicy(path, SPEC, ACTION)


@pytest.mark.parametrize("key", ["observation.spec_id", "observation.rays", "action.dims"])
def test_missing_spec_entries_are_refused_naming_them(tmp_path: Path, key: str) -> None:
    metadata = policy_metadata()
    del metadata[key]
    path = write_policy(tmp_path / "partial.onnx", metadata)
    with pytest.raises(PolicyFileError, match=key):
        OnnxPolicy(path, SPEC, ACTION)


def test_a_matching_policy_loads_runs_on_one_thread_and_checks_shapes(tmp_path: Path) -> None:
    policy = OnnxPolicy(write_policy(tmp_path / "ok.onnx", policy_metadata()), SPEC, ACTION)
    assert policy.obs_spec == SPEC and policy.action_spec == ACTION
    options = policy.session.get_session_options()
    assert options.intra_op_num_threads == 1
    assert policy.session.get_providers() == ["CPUExecutionProvider"]
    for batch in (1, 37):
        obs = np.random.default_rng(batch).uniform(-1, 1, (batch, SPEC.size))  # float64 is converted
        actions = policy(obs)
        assert actions.shape == (batch, ACTION.dims) and actions.dtype == np.float32
        assert np.all(np.abs(actions) <= 1.0)
    for bad in (np.zeros(SPEC.size), np.zeros((3, SPEC.size + 1)), np.zeros((2, 3, SPEC.size))):
        with pytest.raises(ValueError, match=str(SPEC.size)):
            policy(bad)


def test_no_expected_spec_takes_the_files_own(tmp_path: Path) -> None:
    policy = OnnxPolicy(write_policy(tmp_path / "ok.onnx", policy_metadata()))
    assert policy.obs_spec.spec_id == SPEC.spec_id and policy.action_spec.spec_id == ACTION.spec_id


# -- load_policy: a name or a file, one kind of refusal -----------------------------------------------------
ZONES = ZoneRadii(too_close_m=0.15, good_inner_m=0.3, good_outer_m=0.6, sense_m=2.0)


@pytest.mark.parametrize("name", sorted(FLOCKING_VARIANTS))
def test_a_flocking_variant_loads_by_name_with_its_gains_and_spacing(name: str) -> None:
    policy = load_policy(name, SPEC, ACTION, ZONES)
    assert isinstance(policy, FlockingBaseline) and policy.gains == FLOCKING_VARIANTS[name]
    expected = FlockingBaseline.from_zones(SPEC, ACTION, ZONES, FLOCKING_VARIANTS[name])
    obs = np.random.default_rng(1).uniform(-1, 1, (4, SPEC.size))
    np.testing.assert_array_equal(policy(obs), expected(obs))


def test_an_exported_file_loads_as_the_runtime_and_its_path_resolves(tmp_path: Path, monkeypatch) -> None:
    write_policy(tmp_path / "ok.onnx", policy_metadata())
    monkeypatch.chdir(tmp_path)
    assert resolve_policy("ok.onnx") == str(tmp_path / "ok.onnx")  # valid from another working directory
    policy = load_policy("ok.onnx", SPEC, ACTION, ZONES)
    assert isinstance(policy, OnnxPolicy) and policy.obs_spec == SPEC


@pytest.mark.parametrize(
    ("given", "reason"),
    [
        ("ppo-latest", "neither a policy name nor an existing file"),
        ("{tmp}/absent.onnx", "neither a policy name nor an existing file"),
        ("{tmp}", "a directory"),
    ],
)
def test_an_unknown_name_or_missing_file_says_what_is_accepted(tmp_path: Path, given: str, reason: str) -> None:
    given = given.format(tmp=tmp_path)
    with pytest.raises(ConfigError) as caught:
        load_policy(given, SPEC, ACTION, ZONES, argument="--policy")
    error = caught.value
    assert (error.source, error.key) == ("--policy", given)
    assert reason in error.reason and "['baseline', 'chain']" in error.reason and ".onnx" in error.reason


@pytest.mark.parametrize(
    ("write", "reason"),
    [
        (lambda path: path.write_bytes(np.random.default_rng(0).bytes(4096)), "not a loadable ONNX model"),
        (lambda path: write_policy(path, {**policy_metadata(), "format": "someone-elses-v1"}), "someone-elses-v1"),
        (lambda path: write_policy(path, policy_metadata(ObservationSpec(2, 12)), ObservationSpec(2, 12).size), "/K2/"),
    ],
)
def test_a_file_the_runtime_refuses_is_one_error_with_the_runtimes_reason(tmp_path: Path, write, reason) -> None:
    path = tmp_path / "policy.onnx"
    write(path)
    with pytest.raises(ConfigError) as caught:
        load_policy(str(path), SPEC, ACTION, ZONES, argument="onboard config policy")
    error = caught.value
    assert (error.source, error.key) == ("onboard config policy", str(path))
    assert error.reason.startswith("policy refused: ") and reason in error.reason
    assert isinstance(error.__cause__, PolicyFileError)


def test_check_policy_refuses_a_bad_file_but_not_a_foreign_spec(tmp_path: Path) -> None:
    """Before a command starts: the file must open; whether its specs fit is known only once the drones are."""
    other = ObservationSpec(neighbour_slots=2, rays=12)
    fits_elsewhere = write_policy(tmp_path / "k2.onnx", policy_metadata(other), obs_size=other.size)
    assert check_policy(str(fits_elsewhere)) == str(fits_elsewhere)
    assert check_policy("chain") == "chain"
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"\x00" * 64)
    with pytest.raises(ConfigError, match="not a loadable ONNX model"):
        check_policy(str(garbage))


# -- sim-bullet eval and flightstack fly --policy FILE.onnx -------------------------------------------------
@pytest.fixture(scope="module")
def formation_policy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny ONNX policy built for the shipped formation scenario's specs (6 drones: K = 5)."""
    core = SwarmEnvCore(load_scenario("formation"), areas=1)
    obs_spec, action_spec = core.obs_spec, core.action_spec
    core.close()
    assert obs_spec.neighbour_slots == 5
    path = tmp_path_factory.mktemp("policy") / "formation.onnx"
    onnx.save(linear_tanh_model(obs_spec.size, action_spec.dims, policy_metadata(obs_spec, action_spec)), str(path))
    return path


def test_eval_refuses_a_policy_built_for_another_spec(
    formation_policy: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["eval", "--policy", str(formation_policy), "--scenario", "formation", "--episodes", "1"]
    code = cli.main([*args, "--set", "swarm.drones=3", "--set", "episode_s=1"])
    captured = capsys.readouterr()
    assert code == 2
    assert captured.err.startswith(f"sim-bullet: configuration error: --policy: {formation_policy}: policy refused:")
    assert "/K5/" in captured.err and "/K2/" in captured.err
    assert "episodes" not in captured.out


def test_fly_refuses_a_policy_built_for_another_spec_before_any_drone_flies(
    formation_policy: Path, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    from flightstack import cli as flightstack_cli

    out = tmp_path / "run"
    argv = ["fly", "--scenario", "formation", "--drones", "3", "--policy", str(formation_policy), "--out", str(out)]
    assert flightstack_cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"flightstack: configuration error: --policy: {formation_policy}: policy refused:")
    assert "/K5/" in err and "/K2/" in err and "Traceback" not in err
    assert not list(out.glob("drone_*.jsonl"))


def test_eval_flies_a_matching_policy_and_prints_metrics(
    formation_policy: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["eval", "--policy", str(formation_policy), "--scenario", "formation", "--episodes", "2"]
    assert cli.main([*args, "--set", "episode_s=1", "--set", "areas=1"]) == 0
    out = capsys.readouterr().out
    assert f"formation / {formation_policy}, 2 episodes" in out
    assert "| formation_success |" in out and "| drones_lost_fraction |" in out


def test_the_demo_refuses_a_policy_built_for_another_spec_before_any_process_starts(
    formation_policy: Path, tmp_path: Path
) -> None:
    from flightstack.ground.demo import DemoOptions, make_plan

    out = tmp_path / "demo"
    with pytest.raises(ConfigError, match=r"policy refused: built for observation spec .*/K5/.*/K2/") as caught:
        make_plan(DemoOptions(out=out, short=True, policy=str(formation_policy)))  # 3 drones: K = 2
    assert caught.value.source == "--policy"
    assert not out.exists()
