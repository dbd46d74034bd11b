"""``python -m tools.detect`` on rendered image files."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np

from common.rig import load_rig
from services.camera.vision.testframes import falling_track, make_synthetic_camera
from services.simulator.render import RenderSettings, Scene, render_frame
from tools import detect

RIG = load_rig()


def test_detect_tool_writes_one_entry_per_image(tmp_path, capsys):
    cam = make_synthetic_camera(RIG, "V", RenderSettings(snr=30.0), seed=8, background_frames=3)
    files, truths = [], []
    for k, (_, frame, truth) in enumerate(falling_track(cam, RIG, 3)):
        path = tmp_path / f"f{k}.png"
        cv2.imwrite(str(path), frame)
        files.append(str(path))
        truths.append(truth)
    empty = tmp_path / "empty.png"
    cv2.imwrite(str(empty), render_frame(cam.sim, Scene(), cam.rng))
    bg_file = tmp_path / "bg.npz"
    cam.background.save(bg_file)
    out = tmp_path / "out.json"
    for mode, bg_args in (("fast", ["--background", str(bg_file)]), ("paper", [])):
        rc = detect.main([*files, str(empty), "--camera", "V", "--mode", mode, *bg_args,
                          "--json", str(out)])
        assert rc == 0
        rows = json.loads(out.read_text())
        assert [r["file"] for r in rows] == [*files, str(empty)]
        for r, t in zip(rows[:3], truths, strict=True):
            assert math.hypot(r["u"] - t.u, r["v"] - t.v) < 0.3, (mode, r)
            assert set(r) >= {"file", "u", "v", "diameter_px", "confidence"}
        assert rows[3]["u"] is None and rows[3]["v"] is None
    assert "miss" in capsys.readouterr().out


def test_detect_tool_refuses_bad_inputs(tmp_path, capsys):
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG broken")
    assert detect.main([str(bad), "--camera", "H", "--json", str(tmp_path / "o.json")]) == 2
    assert "bad.png" in capsys.readouterr().err
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((100, 120), 200, np.uint8))
    bg = tmp_path / "bg.png"
    cv2.imwrite(str(bg), np.full((90, 120), 200, np.uint8))
    rc = detect.main([str(small), "--camera", "H", "--background", str(bg),
                      "--json", str(tmp_path / "o.json")])
    assert rc == 2 and "shape" in capsys.readouterr().err
