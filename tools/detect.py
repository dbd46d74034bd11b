"""``python -m tools.detect IMAGE... --camera {H,V} [--mode paper|fast] [--background FILE]
--json FILE``: find the particle in image files with the camera service's detectors.

Images are processed in the order given; in fast mode they are treated as a sequence (the
tracker predicts from the previous detections and falls back to a full-frame search). The
background is FILE (an image, or a .npz saved by the background model) or, without it,
estimated from each image itself (grey closing larger than the largest particle).

Writes a JSON list with one entry per image: ``file``, ``u``, ``v`` (null on a miss),
``diameter_px``, ``confidence``, plus ``mode`` and, on a miss, ``reason``; prints a table.
Exit status 0, or 2 with a message naming the file when an input cannot be used.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.rig import ConfigError, load_rig
from services.camera.vision.background import BackgroundModel
from services.camera.vision.fast import FastDetector
from services.camera.vision.feature import Feature, SizePrior
from services.camera.vision.paper import PaperDetector


def read_grey(path: Path) -> np.ndarray:
    """An 8-bit grey image (colour is converted); ValueError naming the file otherwise."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: not an image OpenCV can read (or missing)")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        raise ValueError(f"{path}: pixel type {img.dtype}: expected 8-bit mono")
    return img


def feature_entry(path: Path, f: Feature) -> dict[str, Any]:
    """The JSON entry of one image."""
    out: dict[str, Any] = {
        "file": str(path),
        "u": f.u if f.found else None,
        "v": f.v if f.found else None,
        "diameter_px": float(f.diameter_px) if f.found else None,
        "confidence": float(f.confidence),
        "mode": f.mode,
    }
    if not f.found:
        out["reason"] = f.reason
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m tools.detect", description=__doc__)
    p.add_argument("images", nargs="+", type=Path, metavar="IMAGE")
    p.add_argument("--camera", required=True, choices=("H", "V"))
    p.add_argument("--mode", default="fast", choices=("paper", "fast"))
    p.add_argument("--background", type=Path, default=None, metavar="FILE")
    p.add_argument("--json", required=True, type=Path, metavar="FILE")
    p.add_argument("--rig", default=None, help="rig TOML (default: the paper's rig)")
    p.add_argument("--min-diameter-m", type=float, default=350e-6)
    p.add_argument("--max-diameter-m", type=float, default=800e-6)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rig = load_rig(args.rig)
        prior = SizePrior.from_rig(rig, args.camera, args.min_diameter_m, args.max_diameter_m)
        bg = BackgroundModel.load(args.background) if args.background else None
    except (ConfigError, ValueError) as exc:
        print(f"detect: {exc}", file=sys.stderr)
        return 2
    fast = FastDetector(prior)
    paper = PaperDetector(prior)
    results = []
    for k, path in enumerate(args.images):
        try:
            img = read_grey(path)
            model = bg or BackgroundModel.from_single_frame(img, prior.max_px * 1.3)
            model.check_frame(img)
        except ValueError as exc:
            print(f"detect: {path}: {exc}" if str(path) not in str(exc) else f"detect: {exc}",
                  file=sys.stderr)
            return 2
        f = paper.detect(img, model) if args.mode == "paper" else fast.detect(img, model, k)
        results.append(feature_entry(path, f))
    args.json.write_text(json.dumps(results, indent=1))
    print(f"{'file':40s} {'u':>9s} {'v':>9s} {'d_px':>6s} {'conf':>5s}")
    for r in results:
        if r["u"] is None:
            print(f"{r['file'][-40:]:40s} {'miss':>9s} {'':9s} {'':6s} {r['confidence']:5.2f}"
                  f"  ({r.get('reason', '')})")
        else:
            print(f"{r['file'][-40:]:40s} {r['u']:9.2f} {r['v']:9.2f} {r['diameter_px']:6.1f}"
                  f" {r['confidence']:5.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
