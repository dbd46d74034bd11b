"""The drop's time series read back (tools/trialtrace.py): the hold and carry views."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tools.trialtrace import carry_view, hold_view, load_trace, main


def synthetic_trace(step_m: float = 2e-4, period_s: float = 0.08, steps: int = 40) -> dict:
    """Held at 1.0 s at (25, 25, 48.1) mm relaxing to 48.0 with τ = 0.5 s; then, from 4.0 s, a
    carry along y in ``steps`` steps of ``step_m`` every ``period_s``, holding again after."""
    truth = []
    for k in range(150):  # 15 FPS over 10 s
        t = k / 15
        z = 0.048 + 1e-4 * np.exp(-max(0.0, t - 1.0) / 0.5)
        truth.append([t, k, 0.025, 0.025, z, 0.0, 0.0, 0.0, 1, True])
    traps = [[0.5, 1, "focus", 0.025, 0.025, 0.046, {}]]
    t_move = 4.0
    for i in range(1, steps + 1):
        traps.append([t_move + i * period_s, 1 + i, "focus", 0.025, 0.025 + i * step_m, 0.046,
                      {}])
    t_end = t_move + steps * period_s + 0.3
    transitions = [[0.2, "placing", ""], [1.0, "holding", "held"], [t_move, "moving", "m"],
                   [t_end, "holding", "arrived"]]
    return {"t0_ns": 0, "columns": {}, "truth": truth, "states": [], "traps": traps,
            "transitions": transitions}


def test_the_hold_view_gives_the_error_per_axis_from_the_target():
    doc = synthetic_trace()
    hv = hold_view(doc, np.array([0.025, 0.025, 0.048]), every_s=0.5, span_s=2.0)
    assert hv["t_holding_s"] == 1.0
    assert [r[0] for r in hv["truth"]] == [0.0, 0.5, 1.0, 1.5, 2.0]
    ez = np.array([r[6] for r in hv["truth"]])
    # the relaxation's own curve, 0.1 mm × e^(−t/τ), at the nearest frame (1/15 s)
    expected = 1e-4 * np.exp(-np.array([0.0, 0.5, 1.0, 1.5, 2.0]) / 0.5)
    np.testing.assert_allclose(ez, expected, atol=1e-4 * (1 - np.exp(-1 / 15 / 0.5)))
    assert hv["traps"] == [(-0.5, 0.025, 0.025, 0.046)]
    assert hold_view({**doc, "transitions": [[0.2, "placing", ""]]}) is None


def test_the_carry_view_gives_the_step_period_length_and_the_speed_per_second():
    doc = synthetic_trace(step_m=2e-4, period_s=0.08, steps=40)
    cv = carry_view(doc)
    assert cv["steps"] == 40
    assert cv["period_s"]["median"] == pytest.approx(0.08)
    assert cv["step_m"]["median"] == pytest.approx(2e-4)
    assert cv["step_m"]["max"] == pytest.approx(2e-4)
    # 0.2 mm per 80 ms = 2.5 mm/s in each whole second of the carry (12 or 13 steps a second,
    # the first from the trap it was held in)
    per_second = np.array(cv["speed_per_second_m_s"])
    assert np.all(np.abs(per_second[:3] - 2.5e-3) <= 2e-4 + 1e-9)
    assert sum(per_second) == pytest.approx(40 * 2e-4)
    assert carry_view({**doc, "transitions": doc["transitions"][:2]}) is None


def test_the_cli_reads_a_folder_and_takes_targets_from_the_trial_record(tmp_path: Path, capsys):
    (tmp_path / "trial-1-seed-5.json").write_text(json.dumps(synthetic_trace()))
    record = tmp_path / "trials.json"
    record.write_text(json.dumps({"trials": [{"trial": 1, "seed": 5,
                                              "target_position_m": [0.025, 0.025, 0.048]}]}))
    out = tmp_path / "views.json"
    assert main([str(tmp_path), "--trials", str(record), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "target 25.000, 25.000, 48.000 mm" in text and "carry: 40 steps" in text
    views = json.loads(out.read_text())["trial-1-seed-5.json"]
    assert views["hold"]["truth"][0][6] == pytest.approx(1e-4)


def test_a_file_that_is_not_a_trace_is_refused_with_the_field(tmp_path: Path, capsys):
    bad = tmp_path / "trial-2-seed-1.json"
    bad.write_text(json.dumps({"truth": [], "traps": "none", "transitions": []}))
    with pytest.raises(ValueError, match=r"field 'traps' = 'none'"):
        load_trace(bad)
    assert main([str(bad)]) == 2
    assert "field 'traps'" in capsys.readouterr().err
