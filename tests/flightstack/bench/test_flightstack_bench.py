"""`flightstack bench --quick --json` run for real: the JSON's structure, its numbers' sanity, and that the
targets block compares the right numbers; rows that cannot measure (a lone drone that hears nobody, a
process that fails, a policy that does not load) are reported with their reason and never stop the run.

The shipped policy has 5 neighbour slots, so the 15-neighbour case is measured with a 15-slot policy built
here: one tiny PPO rollout on a 16-drone formation scenario (the default 2 x 128 network, the shipped
policy's shape), exported through `sim_bullet.export` into a temporary folder.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from flightstack import cli
from flightstack.bench.jitter import JITTER_DRONES
from flightstack.bench.report import PLOT_PANELS, swarm_line, table
from flightstack.bench.swarm import SWARM_PLAN
from flightstack.bench.targets import TARGETS_MS


@pytest.fixture(scope="module")
def policy_15(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from flightstack.scenario import scenario_path
    from sim_bullet.export import export
    from sim_bullet.train import load_train_config, train

    folder = tmp_path_factory.mktemp("bench-policy")
    scenario = yaml.safe_load(scenario_path("formation").read_text())
    scenario["swarm"]["drones"] = 16
    scenario["episode_s"] = 2.0
    (folder / "formation_16.yaml").write_text(yaml.safe_dump(scenario, sort_keys=False))
    config = {
        "name": "tiny-bench",
        "curriculum": None,
        "scenario": str(folder / "formation_16.yaml"),
        "areas": 1,
        "total_steps": 1,
        "ppo": {"n_steps": 16, "batch_size": 16, "n_epochs": 1},
        "policy": {"net_arch": [128, 128]},
    }
    (folder / "train.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    run = train(load_train_config(folder / "train.yaml"), folder / "run", progress=io.StringIO())
    return Path(export(run / "final.zip", folder / "policy15.onnx", parity_observations=50)["onnx"])


@pytest.fixture(scope="module")
def plot_png(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("bench-plot") / "timelines.png"


@pytest.fixture(scope="module")
def result(policy_15: Path, plot_png: Path) -> dict[str, Any]:
    printed, progress = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(printed), contextlib.redirect_stderr(progress):
        code = cli.main(
            ["bench", "--quick", "--json", "--policy", str(policy_15), "--plot", str(plot_png)]
            + ["--realtime-priority", str(REALTIME_PRIORITY)]
        )
    assert code == 0
    assert "[bench 1/" in progress.getvalue()  # progress goes to stderr, the JSON alone to stdout
    assert "timelines plotted to" in progress.getvalue()
    return json.loads(printed.getvalue())


REALTIME_PRIORITY = 10


def granted_or_refused(scheduling: str) -> bool:
    """What `flightstack.loop.realtime(REALTIME_PRIORITY)` reports: granted, or refused with the reason."""
    return scheduling == f"SCHED_FIFO {REALTIME_PRIORITY}" or scheduling.startswith(
        f"normal (SCHED_FIFO {REALTIME_PRIORITY} refused"
    )


def check_percentiles(stats: dict[str, Any], what: str) -> None:
    assert stats["count"] > 0, (what, stats.get("reason"))
    values = [stats[k] for k in ("p50_ms", "p99_ms", "max_ms", "mean_ms")]
    assert all(isinstance(v, float) and math.isfinite(v) for v in values), (what, stats)
    assert 0 < stats["p50_ms"] <= stats["p99_ms"] <= stats["max_ms"], (what, stats)


@pytest.mark.slow
def test_header_and_machine(result, policy_15):
    assert result["benchmark"] == "flightstack.tick"
    assert result["quick"] is True and result["seconds_per_config"] > 0
    assert result["rate_hz"] == 50.0
    assert result["policy"] == str(policy_15)
    assert result["realtime_priority"] == REALTIME_PRIORITY
    machine = result["machine"]
    assert machine["cpu_count"] >= 1 and machine["python"].startswith("3.")
    assert machine["zenoh"][0].isdigit() and machine["onnxruntime"][0].isdigit()
    assert len(machine["load_average_start"]) == 3 and len(machine["load_average_end"]) == 3


STAGES = ("own_state", "neighbour_tracks", "observation", "policy", "safety_and_output")


@pytest.mark.slow
def test_compute_rows_time_the_drone_loops_own_tick(result):
    rows = {row["neighbours"]: row for row in result["compute"]}
    assert sorted(rows) == [5, 15]
    for n, row in rows.items():
        assert row["loop"] == "flightstack.loop.DroneLoop.tick" and "error" not in row
        assert row["policy_neighbour_slots"] == 15
        assert row["neighbours_tracked"] == n and row["neighbours_observed_median"] == n
        assert row["ticks"] > 0 and row["tick"]["count"] == row["ticks"]
        assert row["pose_fixes_fused"] > 0 and row["peer_messages_fused"] > 0
        # the loop flew the policy: every recorded tick nominal, none held by the safety monitor
        assert row["safety_states"] == {"nominal": row["ticks"]}
        for part in ("tick", "tick_cpu", "estimators", *STAGES):
            check_percentiles(row[part], f"{n} neighbours {part}")
        # the loop's stages add up to its own compute time, so the means add up (to the rounding)
        parts = sum(row[stage]["mean_ms"] for stage in STAGES)
        assert row["tick"]["mean_ms"] == pytest.approx(parts, abs=1e-3)
        assert row["estimators"]["mean_ms"] == pytest.approx(
            row["own_state"]["mean_ms"] + row["neighbour_tracks"]["mean_ms"], abs=1e-3
        )
    assert rows[15]["neighbour_tracks"]["mean_ms"] > 0


@pytest.mark.slow
def test_scheduler_floor(result):
    floor = result["scheduler_floor"]
    assert floor["loops"] == JITTER_DRONES
    assert granted_or_refused(floor["scheduling"])
    lateness = floor["lateness"]
    assert lateness["count"] > 0 and 0 <= lateness["p50_ms"] <= lateness["p99_ms"] <= lateness["max_ms"]


@pytest.mark.slow
def test_swarm_rows(result):
    rows = {(r["drones"], r["schedule"], r["tick"], r["processes"]): r for r in result["swarm"]}
    assert list(rows) == list(SWARM_PLAN)
    assert set(SWARM_PLAN) >= {
        (JITTER_DRONES, "independent", "full", 1),
        (JITTER_DRONES, "independent", "full", JITTER_DRONES),  # one process per drone, as drones fly
        (JITTER_DRONES, "aligned", "full", JITTER_DRONES),
        (16, "aligned", "link", 16),
        (16, "aligned", "full", 16),
    }
    # A row that could not measure (on a loaded host the 16-process rows can get the CPU only after their
    # window) names why, and has no numbers; the one-process row of the jitter swarm always measures.
    assert rows[(JITTER_DRONES, "independent", "full", 1)]["ticks"] > 0
    for key, row in rows.items():
        drones = row["drones"]
        if row["ticks"] == 0:
            assert row.get("error") or row["jitter"]["reason"], key
            assert row["age"]["count"] == row["jitter"]["count"] == 0, key
            continue
        assert row["jitter"]["count"] == row["ticks"], key
        assert 0 < row["neighbour_state_uses"] == row["age"]["count"] <= row["ticks"] * (drones - 1), key
        check_percentiles(row["age"], f"{key} age")
        check_percentiles(row["transport"], f"{key} transport")
        # a state is used after it arrived: no use is younger than its own transport
        assert row["transport"]["max_ms"] <= row["age"]["max_ms"], key
        assert row["transport"]["count"] + row["reused_states"] == row["age"]["count"], key
        jitter = row["jitter"]
        assert 0 <= jitter["p50_ms"] <= jitter["p99_ms"] <= jitter["max_ms"], key
        check_percentiles(row["tick_compute"], f"{key} compute")
        # every process of the row reported what its loops ran at
        assert row["scheduling"] and all(granted_or_refused(s) for s in row["scheduling"]), key
    for key, row in rows.items():
        link_loop = "flightstack.bench.swarm.link_drone"
        assert row["loop"] == ("flightstack.loop.DroneLoop" if key[2] == "full" else link_loop)
        assert (row["use_offset_ms"] > 0) is (key[1] == "aligned")
        if key[3] > 1 and row["ticks"]:  # spawned processes: every drone heard its neighbours from the others
            assert "frozen" in row["gc"], key
            # a quarter of every possible use: a busy host delays some states past their tick (16 drones on 2
            # cores used 47 % of them beside another test), a mesh that does not work gives none
            assert row["neighbour_state_uses"] > row["ticks"] * (key[0] - 1) // 4, key


@pytest.mark.slow
def test_targets_compare_the_right_numbers(result):
    compute = {row["neighbours"]: row for row in result["compute"]}
    swarm = {(r["drones"], r["schedule"], r["tick"], r["processes"]): r for r in result["swarm"]}
    expected = [
        ("compute_p99_15_neighbours", compute[15]["tick"]["p99_ms"]),
        ("age_p99_16_drones", swarm[(16, "independent", "link", 1)]["age"]["p99_ms"]),
        ("age_p99_16_drones", swarm[(16, "aligned", "link", 1)]["age"]["p99_ms"]),
        ("age_p99_16_drones", swarm[(16, "aligned", "link", 16)]["age"]["p99_ms"]),
        ("age_p99_16_drones", swarm[(16, "aligned", "full", 16)]["age"]["p99_ms"]),
        ("jitter_p99_6_loops", swarm[(JITTER_DRONES, "independent", "full", 1)]["jitter"]["p99_ms"]),
        ("jitter_p99_6_loops", swarm[(JITTER_DRONES, "independent", "full", JITTER_DRONES)]["jitter"]["p99_ms"]),
        ("jitter_p99_6_loops", swarm[(JITTER_DRONES, "aligned", "full", JITTER_DRONES)]["jitter"]["p99_ms"]),
    ]
    rows = result["targets"]
    assert [(r["target"], r["measured_ms"]) for r in rows] == expected
    for row in rows:
        assert row["target_ms"] == TARGETS_MS[row["target"]]
        assert row["met"] is met(row["measured_ms"], row["target_ms"])
        assert ("reason" in row) is (row["measured_ms"] is None)
    assert TARGETS_MS == {"compute_p99_15_neighbours": 1.0, "age_p99_16_drones": 10.0, "jitter_p99_6_loops": 2.0}
    assert "note" not in rows[0]  # a 15-slot policy: the full 15-neighbour case
    for row in rows[5:]:
        assert row["scheduler_floor_p99_ms"] == result["scheduler_floor"]["lateness"]["p99_ms"]
    assert all("one process per drone" in rows[i]["what"] for i in (4, 6, 7))


@pytest.mark.slow
def test_host_pauses_and_the_numbers_outside_them(result):
    host = result["host_pauses"]
    assert host["priority"] in ("normal", "SCHED_FIFO 99") and host["window_s"] > 5
    assert host["pauses"] >= 0 and 0 <= host["paused_share"] < 1 and 0 < host["probe_cpu_share"] < 1
    placed = [(row["tick"], row["outside_host_pauses"]["tick"]) for row in result["compute"]]
    placed.append((result["scheduler_floor"]["lateness"], result["scheduler_floor"]["outside_host_pauses"]["lateness"]))
    for row in result["swarm"]:
        placed += [(row[name], row["outside_host_pauses"][name]) for name in ("age", "jitter", "tick_compute")]
    for everything, outside in placed:
        # a subset: no more samples, no larger maximum, and the share left out says how many
        if not everything["count"]:  # nothing measured (the row says why): nothing to leave out either
            assert outside["count"] == 0 and outside["reason"] == everything["reason"]
            continue
        assert 0 <= outside["excluded_share"] <= 1 and outside["count"] <= everything["count"]
        assert outside["count"] == pytest.approx(everything["count"] * (1 - outside["excluded_share"]), abs=1)
        if outside["count"]:
            assert outside["max_ms"] <= everything["max_ms"]
    for row in result["targets"]:
        assert row["met_outside_host_pauses"] is met(row["measured_outside_host_pauses_ms"], row["target_ms"])


def met(measured_ms: float | None, target_ms: float) -> bool:
    """The targets' rule: a figure is met when it was measured and lies within the target."""
    return measured_ms is not None and measured_ms <= target_ms


@pytest.mark.slow
def test_the_plot_has_one_panel_per_timeline(result, plot_png):
    from PIL import Image

    with Image.open(plot_png) as image:
        width, height = image.size
        pixels = np.asarray(image.convert("L"))
    # one 2.4-inch panel per PLOT_PANELS entry at 110 dpi, every panel drawn (the quick run has them all)
    assert width == 1100 and height == pytest.approx(len(PLOT_PANELS) * 2.4 * 110, abs=2)
    assert (pixels < 128).mean() > 0.01  # samples, axes and text, not a blank page


@pytest.mark.slow
def test_human_table(result):
    text = table(result)
    assert "15 neighbours" in text and "16 aligned link x1" in text and "16 aligned full x16" in text
    assert f"loops scheduled {result['scheduler_floor']['scheduling']}" in text
    assert text.count(" met") + text.count("NOT met") >= len(result["targets"])
    assert "host pauses (" in text and text.count("outside host pauses") == len(result["targets"])


@pytest.mark.slow
def test_the_table_without_the_probe(result):
    import copy

    bare = copy.deepcopy(result)  # what --no-host-probe gives: no pauses, no outside numbers
    bare["host_pauses"] = None
    for row in [*bare["compute"], bare["scheduler_floor"], *bare["swarm"]]:
        row.pop("outside_host_pauses")
    for row in bare["targets"]:
        for key in ("measured_outside_host_pauses_ms", "met_outside_host_pauses", "excluded_share"):
            row.pop(key)
    text = table(bare)
    assert "host pauses (" not in text and "outside host pauses" not in text
    assert text.count(" met") + text.count("NOT met") >= len(bare["targets"])


def test_foreign_policy_is_refused(tmp_path, capsys):
    bogus = tmp_path / "bogus.onnx"
    bogus.write_bytes(b"not an onnx model")
    assert cli.main(["bench", "--quick", "--policy", str(bogus)]) == 2
    assert "policy refused" in capsys.readouterr().err


def test_one_drones_formation_state_equals_the_array_path():
    from flightstack.bench.inputs import Formation

    formation = Formation(16)
    rng = np.random.default_rng(3)
    times, drones = rng.uniform(0.0, 120.0, 200), rng.integers(0, 16, 200)
    batched = formation.state(times, drones)
    for k, (t, i) in enumerate(zip(times.tolist(), drones, strict=True)):
        one = formation.state(t, i)  # Python float and numpy integer: the scalar path
        for a, b in zip(one, batched, strict=True):
            np.testing.assert_allclose(a, b[k], rtol=0, atol=1e-12)
            assert a.shape == (3,)


# -- rows that could not measure -------------------------------------------------------------------------


def test_a_lone_drone_hears_nobody_and_its_row_says_so() -> None:
    """A real swarm row whose peers deliver nothing: one drone on its own Zenoh session ticks, but no
    neighbour state ever arrives; the row reports the empty age with why, and every line renders it."""
    from flightstack.bench.swarm import run_swarm
    from flightstack.bench.targets import target_rows
    from flightstack.profile import DEFAULT_PROFILE, load_profile

    row = run_swarm("unused by link ticks", 1, 0.2, "aligned", "link", load_profile(DEFAULT_PROFILE))
    assert "error" not in row and row["ticks"] > 0 and row["neighbour_state_uses"] == 0
    for name in ("age", "transport"):
        assert row[name]["count"] == 0 and row[name]["p99_ms"] is None
        assert row[name]["reason"].startswith(f"no neighbour state was used in {row['ticks']} ticks")
    check_percentiles(row["jitter"], "lone drone jitter")
    line = swarm_line(row)
    assert "age p50 n/a ms, p99 n/a ms" in line and "no neighbour state was used" in line

    result = _result_with(swarm=[row | {"drones": 16}])
    targets = target_rows(result["compute"], result["swarm"], result["scheduler_floor"])
    age = next(t for t in targets if t["target"] == "age_p99_16_drones")
    assert age["measured_ms"] is None and age["met"] is False and age["reason"] == row["age"]["reason"]
    text = table(result | {"targets": targets})
    assert "n/a" in text and "no samples, age: no neighbour state was used" in text
    assert f"n/a ms ({row['age']['reason']}) (<= 10 ms) NOT met" in text


def test_loops_that_woke_after_their_window_are_the_reason_for_an_empty_row() -> None:
    """What a loaded machine does to the 16-process row of a quick run: every process gets the CPU only
    after the row's window has passed, so no loop ticks; the row and its progress line say so."""
    from flightstack.bench.swarm import LoopRecord, swarm_row

    records = [LoopRecord(woke_after_window=True) for _ in range(16)]
    row = swarm_row(16, "aligned", "link", 16, 1.0, records, {}, lambda: np.zeros((0, 2)), {})
    assert row["ticks"] == 0 and row["loops_without_ticks"] == 16 and "error" not in row
    reason = "no tick was recorded: 16 of 16 loops first woke after their window had ended"
    for name in ("age", "transport", "jitter", "tick_compute"):
        assert row[name]["count"] == 0 and row[name]["reason"].startswith(reason), name
    assert row["outside_host_pauses"]["jitter"]["reason"] == row["jitter"]["reason"]
    assert f"jitter: {reason}" in swarm_line(row)


@pytest.mark.slow
def test_a_swarm_process_that_fails_gives_a_row_with_its_error(tmp_path) -> None:
    """Spawned DroneLoop processes that cannot load their policy: the row keeps its shape, names the
    failing process and why, and has no samples anywhere; the run it belongs to goes on."""
    from flightstack.bench.swarm import run_swarm
    from flightstack.profile import DEFAULT_PROFILE, load_profile

    missing = tmp_path / "gone.onnx"
    row = run_swarm(missing, 2, 0.2, "independent", "full", load_profile(DEFAULT_PROFILE), processes=2)
    assert row["error"].startswith("swarm process ") and "gone.onnx" in row["error"], row["error"]
    assert row["ticks"] == 0 and row["processes"] == 2 and "frozen" in row["gc"]
    for name in ("age", "transport", "jitter", "tick_compute"):
        assert row[name]["count"] == 0 and row[name]["reason"] == f"not measured: {row['error']}"
    assert swarm_line(row).endswith(f"(failed: {row['error']})")
    assert f"    failed: {row['error']}" in table(_result_with(swarm=[row]))


def test_a_compute_row_whose_policy_fails_says_why(tmp_path) -> None:
    from flightstack.bench.compute import STAGES, run_compute
    from flightstack.bench.report import compute_line
    from flightstack.profile import DEFAULT_PROFILE, load_profile

    bogus = tmp_path / "bogus.onnx"
    bogus.write_bytes(b"not an onnx model")
    row = run_compute(bogus, 5, 0.1, load_profile(DEFAULT_PROFILE), pauses=lambda: np.zeros((0, 2)))
    assert "bogus.onnx" in row["error"] and row["ticks"] == 0 and row["policy_neighbour_slots"] is None
    for name in ("tick", "tick_cpu", "estimators", *STAGES):
        assert row[name]["count"] == 0 and row[name]["reason"] == f"not measured: {row['error']}"
    assert row["outside_host_pauses"]["tick"]["reason"] == f"not measured: {row['error']}"
    assert compute_line(row) == f"tick p50 n/a ms, p99 n/a ms (0 ticks) (failed: {row['error']})"
    text = table(_result_with(compute=[row]))
    assert f"    failed: {row['error']}" in text and "n/a" in text


def test_a_probe_that_cannot_start_is_reported_and_the_bench_goes_on() -> None:
    from flightstack.bench.host import start_probe
    from flightstack.bench.report import host_pauses_line

    probe, reason = start_probe(cpus=[10**6])  # no such CPU: the probe process exits at once
    assert probe is None and reason.startswith("the host pause probe did not start: ")
    assert host_pauses_line({"error": reason}) == f"host pauses: not measured ({reason})"
    assert "host pauses: not measured" in table(_result_with(host_pauses={"error": reason}))


def _result_with(**parts: Any) -> dict[str, Any]:
    """A minimal bench result around the given rows, for the report functions."""
    from flightstack.bench.common import percentiles_ms

    floor = {"loops": 6, "rate_hz": 50.0, "seconds": 1.0, "missed_deadlines": 0, "lateness": percentiles_ms([1e-4])}
    result = {
        "rate_hz": 50.0,
        "seconds_per_config": 1.0,
        "policy": "policy.onnx",
        "machine": {"load_average_start": [0.0, 0.0, 0.0], "cpu_pressure_start": None, "memory_monitor": None},
        "host_pauses": None,
        "compute": [],
        "scheduler_floor": floor,
        "swarm": [],
        "targets": [],
    }
    return result | parts
