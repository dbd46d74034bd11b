"""The trial runner's pure parts: argument checks, the summary statistics, the table."""

from __future__ import annotations

import numpy as np
import pytest

from common.rig import ConfigError, load_config
from services.controller.config import ControllerConfig
from tests.harness import REPO
from tools import stages
from tools.trials import (
    CONTROLLER_CONFIG,
    TrialRecord,
    build_parser,
    material_of,
    path_errors_m,
    summarise,
    table,
    truth_off_zone_m,
    validate,
)


def record(trial: int, trapped: bool, dev: float | None, ttt: float | None) -> TrialRecord:
    return TrialRecord(
        trial=trial, seed=trial, material="positive", particle="PS 400 µm", diameter_m=4e-4,
        strategy="intercept", trapped=trapped, outcome="held" if trapped else "timeout",
        time_to_trap_s=ttt, hold_time_s=5.0 if trapped else 0.0, attempts=trial,
        release_position_m=[0.025, 0.025, 0.053],
        particle_position_m=[0.025, 0.025, 0.045] if trapped else None,
        trap_position_m=[0.025, 0.025, 0.045 + dev] if trapped else None, deviation_m=dev,
        t_dip_s=0.05 + 0.01 * trial, t_trans_s=0.09, frame_to_field_s=0.15,
        t_dip_p90_s=0.1, t_trans_p90_s=0.12, frame_to_field_p90_s=0.2, trap_commands=2 * trial,
        frames_dropped=trial, real_time_factor=1.0 - 0.01 * trial, duration_s=9.0,
    )


def test_summary_statistics():
    devs = [3e-4, 1e-4, 2e-4, 5e-4]
    recs = [record(i + 1, True, d, 2.0 + i) for i, d in enumerate(devs)]
    recs.append(record(5, False, None, None))
    s = summarise(recs, None)
    assert s["trials"] == 5 and s["trapped"] == 4 and s["success_rate"] == pytest.approx(0.8)
    assert s["deviation_median_m"] == pytest.approx(np.median(devs))  # 0.25 mm
    assert s["deviation_p90_m"] == pytest.approx(np.percentile(devs, 90))
    assert s["time_to_trap_median_s"] == pytest.approx(3.5)
    assert s["frames_dropped"] == 1 + 2 + 3 + 4 + 5
    assert s["real_time_factor_min"] == pytest.approx(0.95)
    assert s["t_dip"]["median_s"] == pytest.approx(0.08)  # median of 0.06 … 0.10
    assert s["t_trans"]["p90_s"] == pytest.approx(0.12)
    text = table(recs, s)
    assert "success 4/5 (80 %)" in text and "0.250 mm" in text
    # head, rule, rows, rule, summary (success, latency, rate, where frames dropped,
    # locator error), the per-stage lines; no move lines without moves
    assert "frames dropped where: none" in text
    assert len(text.splitlines()) == 2 + len(recs) + 1 + 5 + len(
        stages.format_lines(s["stages"]))
    assert "locator error" in text
    assert "move" not in text and s["move"]["moves"] == 0


def test_bad_arguments_are_refused_with_the_flag(tmp_path):
    p = build_parser()
    good = ["--scenario", str(REPO / "deploy/scenarios/ps400.toml"), "--json", "x.json"]
    assert validate(p.parse_args(good)).name == "ps400.toml"
    with pytest.raises(ConfigError, match="--trials = 0"):
        validate(p.parse_args([*good, "--trials", "0"]))
    with pytest.raises(ConfigError, match="--timeout-s"):
        validate(p.parse_args([*good, "--hold-s", "30", "--timeout-s", "10"]))
    with pytest.raises(ConfigError, match=r"--scenario = 'nowhere\.toml'"):
        validate(p.parse_args(["--scenario", "nowhere.toml", "--json", "x"]))
    a_file = tmp_path / "a-file"
    a_file.write_text("")
    with pytest.raises(ConfigError, match=r"--trace-dir = '.*a-file/traces': cannot make"):
        validate(p.parse_args([*good, "--trace-dir", str(a_file / "traces")]))
    validate(p.parse_args([*good, "--trace-dir", str(tmp_path / "traces")]))
    assert (tmp_path / "traces").is_dir()


@pytest.mark.parametrize("scenario,contrast", [("ps400.toml", "positive"),
                                               ("pdms700.toml", "negative")])
def test_the_scenario_particle_picks_the_contrast(scenario, contrast):
    got, label, diameter = material_of(REPO / "deploy/scenarios" / scenario, "t")
    assert got == contrast and diameter > 0 and label.split()[0] in ("PS", "PDMS")


def test_move_records_are_summarised_and_tabled():
    recs = [record(i + 1, True, 1e-4, 2.0) for i in range(3)]
    for r, rms, kept in zip(recs, (1e-4, 2e-4, 3e-4), (True, True, False), strict=True):
        r.move_target_m, r.move_distance_m, r.move_kept = [0.025, 0.025, 0.035], 0.01, kept
        r.move_time_s, r.path_error_rms_m, r.path_error_max_m = 4.0, rms, 2 * rms
        r.move_final_deviation_m, r.move_outcome = 5e-5, "arrived" if kept else "lost"
    s = summarise(recs, None)["move"]
    assert s["moves"] == 3 and s["kept"] == 2 and s["kept_rate"] == pytest.approx(2 / 3)
    assert s["path_error_rms_median_m"] == pytest.approx(2e-4)
    assert s["path_error_max_m"] == pytest.approx(6e-4)
    text = table(recs, summarise(recs, None))
    assert "moves kept 2/3" in text and "no: lost" in text


def test_path_error_is_the_distance_from_the_segment():
    pts = np.array([[0, 0, 0], [0, 1e-4, 5e-3], [0, 0, 1.2e-2], [3e-4, 0, -1e-3]], float)
    err = path_errors_m(pts, np.zeros(3), np.array([0, 0, 0.01]))
    np.testing.assert_allclose(err, [0, 1e-4, 2e-3, np.hypot(3e-4, 1e-3)])


def test_move_to_is_parsed_in_mm_and_refused_outside_the_workspace():
    p = build_parser()
    good = ["--scenario", str(REPO / "deploy/scenarios/ps520.toml"), "--json", "x.json"]
    args = p.parse_args([*good, "--move-to", "25,25,35"])
    validate(args)
    np.testing.assert_allclose(args.move_to_m, [0.025, 0.025, 0.035])
    with pytest.raises(ConfigError, match=r"--move-to = '25,25,80': outside the workspace"):
        validate(p.parse_args([*good, "--move-to", "25,25,80"]))
    with pytest.raises(ConfigError, match="expected X,Y,Z in mm"):
        validate(p.parse_args([*good, "--move-to", "25,25"]))


def test_move_by_is_parsed_in_mm_and_not_with_move_to():
    p = build_parser()
    good = ["--scenario", str(REPO / "deploy/scenarios/ps520.toml"), "--json", "x.json"]
    args = p.parse_args([*good, "--move-by", "0,10,-0.5"])
    validate(args)
    np.testing.assert_allclose(args.move_by_m, [0.0, 0.010, -0.0005])
    assert args.move_to_m is None
    with pytest.raises(ConfigError, match=r"--move-by = '0,10': expected DX,DY,DZ in mm"):
        validate(p.parse_args([*good, "--move-by", "0,10"]))
    with pytest.raises(ConfigError, match="give one of them"):
        validate(p.parse_args([*good, "--move-by", "0,10,0", "--move-to", "25,25,35"]))


def test_locator_errors_against_the_truth_of_each_trigger() -> None:
    """States against their own trigger's truth; predictions against the truth interpolated
    at their time between the triggers' capture times; out of view does not count."""
    from common import messages as m
    from tools.trials import in_view, locator_errors

    t0, dt = 10**18, 10**8  # 100 ms between triggers
    def x(k: float) -> np.ndarray:  # falling 10 mm/s
        return np.array([0.025, 0.025, 0.045 - 0.001 * k])

    truths = [m.SimTruth(t_ns=t0 + k * dt, sim_time_s=k * 0.1, episode=1, present=True,
                         position_m=x(k), velocity_m_s=np.zeros(3), diameter_m=5e-4,
                         material="PS", trigger_id=k) for k in range(10)]

    def trace(k: int) -> m.Trace:
        return m.Trace(trigger_id=k, capture_ns=t0 + k * dt)

    states = [m.ParticleState(position_m=x(k) + np.array([20e-6, 0, 0]), velocity_m_s=np.zeros(3),
                              covariance=np.eye(6) * 1e-10, trace=trace(k)) for k in range(8)]
    preds = [m.Prediction(position_m=x(k + 1.5) + np.array([0, 50e-6, 0]), velocity_m_s=np.zeros(3),
                          covariance=np.eye(3) * 1e-10, at_ns=t0 + k * dt + 15 * dt // 10,
                          horizon_s=0.15, trace=trace(k)) for k in range(8)]
    e = locator_errors(truths, states, preds, held_from_ns=t0 + 4 * dt, seen=in_view)
    assert e["state_error_median_m"] == pytest.approx(20e-6)
    assert e["prediction_error_median_m"] == pytest.approx(50e-6, rel=1e-6)
    assert e["prediction_error_held_median_m"] == pytest.approx(50e-6, rel=1e-6)
    assert e["prediction_horizon_median_s"] == pytest.approx(0.15)
    fallen = [m.SimTruth(**{**t.__dict__, "position_m": np.array([0.025, 0.025, 0.001])})
              for t in truths]
    assert locator_errors(fallen, states, preds, None, seen=in_view)[
        "state_error_median_m"] is None


def test_held_is_checked_on_the_truth_with_the_controller_s_own_zone():
    """A trial counts as held only if the true particle is where the controller's zone test
    would call it held: the capsule of the learning window (1 mm below to 2 mm above the
    target for beam traps) widened by leave_factor × the zone radius (1.2 mm; the focus
    3.5 mm); a bead that sank 16.7 mm under its focus while unseen is not held."""
    cfg = load_config(ControllerConfig, CONTROLLER_CONFIG)  # the shipped one: learning on
    aim = np.array([0.025, 0.025, 0.030])
    up = np.array([0.0, 0.0, 1.0])
    assert truth_off_zone_m(cfg, aim + 3.7e-3 * up, aim, "vortex") == 0.0  # 2 + 1.8 mm reach
    assert truth_off_zone_m(cfg, aim + 4.0e-3 * up, aim, "vortex") == pytest.approx(0.2e-3)
    assert truth_off_zone_m(cfg, aim - 2.7e-3 * up, aim, "vortex") == pytest.approx(0.0)
    assert truth_off_zone_m(cfg, aim + np.array([1.9e-3, 0, 0]), aim, "octahedron") == (
        pytest.approx(0.1e-3))  # no window for the cage: a 1.8-mm ball
    assert truth_off_zone_m(cfg, aim - 16.7e-3 * up, aim, "focus") == pytest.approx(
        16.7e-3 - 1e-3 - 1.5 * 3.5e-3)
    # the tables' controller (no learning window): the vortex's zone is a ball too
    tables = load_config(ControllerConfig, CONTROLLER_CONFIG,
                         ["rest_learning=false", "rest_compensation=true"])
    assert truth_off_zone_m(tables, aim + 3.7e-3 * up, aim, "vortex") == pytest.approx(1.9e-3)
