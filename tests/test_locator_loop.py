"""The locator in the simulated loop: simulator → camera H and camera V services → locator
(all real processes), states and predictions compared with the simulator's truth."""

from __future__ import annotations

import time

import numpy as np
import pytest

from common import messages as m
from common.calibration import ReferencePoint, calibrate_from_points, reference_positions
from common.keys import Topic
from common.rig import load_rig
from services.simulator.optics import make_true_cameras
from tests.harness import RigProcesses, get_queue

pytestmark = pytest.mark.integration

RIG = load_rig()


def calibration_file(path) -> None:
    """A projective calibration of the simulated cameras (true optics, noise-free points),
    what ``tools.calibrate`` produces at best."""
    cams = make_true_cameras(RIG)
    xyz = reference_positions(RIG, 24)
    uv = np.concatenate([cams["H"].project(xyz), cams["V"].project(xyz)], axis=1)
    cal = calibrate_from_points(RIG, [ReferencePoint(tuple(p), tuple(u)) for p, u in
                                      zip(xyz, uv)])
    cal.save(path)


def test_locator_tracks_the_simulated_particle(tmp_path) -> None:
    path = tmp_path / "cal.json"
    calibration_file(path)
    with RigProcesses() as rig:
        keys = rig.keys
        rig.start("simulator", "--scenario-set", "streaming.enabled=false", timeout=60)
        rig.start("camera", "--camera", "H", instance="H")
        rig.start("camera", "--camera", "V", instance="V")
        rig.start("locator", "--set", f"calibration_file={path}", "--set",
                  "tracker.pixel_sigma_px=0.5")
        states = rig.subscribe(keys.topic("locator", Topic.STATE), m.ParticleState)
        preds = rig.subscribe(keys.topic("locator", Topic.PREDICTION), m.Prediction)
        truths = rig.subscribe(keys.topic("simulator", Topic.TRUTH), m.SimTruth)
        drop = keys.topic("simulator", "drop") + "?x=0.025;y=0.026;z=0.046"
        replies = list(rig.session.get(drop, timeout=5))
        assert replies and replies[0].ok is not None
        got: list[m.ParticleState] = []
        deadline = time.monotonic() + 30
        while len(got) < 20 and time.monotonic() < deadline:
            got.append(get_queue(states, 10, "particle state"))
        truth: dict[int, np.ndarray] = {}
        while not truths.empty():
            t = truths.get()
            if t.present:
                truth[t.trigger_id] = np.asarray(t.position_m)
        pairs = [(s, truth[s.trace.trigger_id]) for s in got
                 if s.trace.trigger_id in truth and s.cameras == "HV"]
        assert len(pairs) >= 15, (len(got), len(pairs))
        errs = [float(np.linalg.norm(s.position_m - x)) for s, x in pairs]
        assert np.sqrt(np.mean(np.square(errs))) < 30e-6, errs
        assert max(errs) < 60e-6, errs

        # Predictions 150 ms ahead against the truth interpolated at their time.
        capture = {s.trace.trigger_id: s.trace.capture_ns for s in got}
        ids = sorted(i for i in capture if i in truth)
        t_cap = np.array([capture[i] for i in ids], dtype=float)
        x_cap = np.array([truth[i] for i in ids])
        perr = []
        while not preds.empty():
            p = preds.get()
            if p.trace.trigger_id < ids[0] + 3 or not t_cap[0] <= p.at_ns <= t_cap[-1]:
                continue
            want = np.array([np.interp(p.at_ns, t_cap, x_cap[:, a]) for a in range(3)])
            perr.append(float(np.linalg.norm(p.position_m - want)))
            assert p.horizon_s == pytest.approx(0.15)
        assert len(perr) >= 8
        assert np.sqrt(np.mean(np.square(perr))) < 60e-6, perr
        st = rig.status("locator")
        assert st.counters.get("pairs", 0) >= 15
        assert st.details["calibration_source"].startswith("file")
