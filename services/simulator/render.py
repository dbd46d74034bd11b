"""Rendering of the simulated microscope images (2448 × 2050 mono8 by default).

What a frame contains, and how each part is modelled (approximations are named):

- Background: bright, uneven illumination precomputed once per camera: a linear gradient
  (``illumination_gradient``, the fractional change across the image diagonal direction
  ``gradient_angle_rad``), vignetting (fractional drop ``vignetting`` at the corners,
  quadratic in radius) and a faint fixed pattern of large out-of-focus blobs (dust on the
  optics, ``illumination_texture``). A global gain per frame (``Scene.illumination_gain``)
  stands for slow lamp drift.
- Particle: a microscope shadow. Transmission T(r) = 1 - contrast · E(r; R, σ) + highlight ·
  G(r), E = ½ erfc((r - R) / (√2 σ)) the soft-edged disc of the true projected radius R
  (diameter × the optics' magnification at the particle), G a small Gaussian bright spot at
  the centre (the sphere acts as a lens). The edge softness σ combines the in-focus blur
  ``blur_px`` with depth-of-field blur: the circle of confusion of diameter
  c = 2 · NA · |defocus| · magnification, as a Gaussian of σ = c / 4 (a uniform disc of
  diameter c has that 1-D RMS). Approximation: erfc of a blurred disc is exact only for
  R >> σ; it stays radially symmetric, so the centre is unbiased.
- Motion blur: the profile averaged over K positions evenly spaced along the image path
  during the exposure, K = ceil(path length / 0.5 px). The scene's particle position is the
  position at *mid-exposure*, so the blurred centroid is that position's projection.
- Distractors (3-D, seen by both cameras, drawn through the same optics): debris = small
  dark specks (discs without highlight); bubbles = dark rings with a bright centre brighter
  than the background.
- Hydrophone needle: a dark opaque shaft from its tip along ``NeedleView.axis``, tapering
  from ``tip_diameter_m`` to ``shaft_diameter_m`` over ``taper_length_m``, with a round tip.
  Approximation: the shaft's width uses the magnification at the tip; its blur varies
  linearly between the blur at the tip and at the far end.
- Sensor noise: additive Gaussian of σ = background_dn / snr, quantised and clipped at
  ±4σ (at most ±127 DN). Approximation: σ does not depend on the signal (shot noise would
  make it smaller in the shadow). The noise is taken from a bank one margin larger than the
  frame, at a random (row, column) offset per frame: frames are different but pixels of
  two frames are shifted copies of the same bank. Deterministic for a seed.

Speed: a frame costs one saturating add (background + noise window, cv2, ~1 ms) plus the
work in small patches around the objects: transmissions are multiplied into a full-frame
float buffer only inside their boxes, the boxes are then re-quantised with their noise and
reset (overlapping objects compose multiplicatively). The transmissions of the needle and
of the distractors are cached while they do not move. Frame dropping is decided by the caller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import cv2
import numpy as np
from scipy.special import erfc

from common.rig import ConfigError, RigConfig
from services.simulator.optics import TrueCamera

DISTRACTOR_KINDS = ("debris", "bubble")
_SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True)
class RenderSettings:
    """How a simulated camera images the scene; the scenario file fills these in.

    background_dn: bright level at the image centre, DN (0-255).
    snr: background_dn / noise σ; math.inf renders without noise.
    illumination_gradient: fractional brightness change across the image (linear ramp).
    gradient_angle_rad: direction of the ramp in the image (0 = along +u).
    vignetting: fractional brightness drop at the image corners.
    illumination_texture: amplitude of the fixed large-blob pattern (fraction of the level).
    shadow_contrast: fraction of light the particle blocks in its dark part.
    centre_highlight: brightness of the particle's centre spot (fraction of the background).
    blur_px: in-focus edge blur, Gaussian σ in px.
    aperture_na: object-side numerical aperture that sets the depth-of-field blur.
    debris_count, bubble_count: how many distractors ``random_distractors`` makes.
    noise_bank_margin_px: extra rows/columns of the noise bank (random offsets per frame).
    """

    background_dn: float = 200.0
    snr: float = 40.0
    illumination_gradient: float = 0.15
    gradient_angle_rad: float = 0.6
    vignetting: float = 0.2
    illumination_texture: float = 0.02
    shadow_contrast: float = 0.75
    centre_highlight: float = 0.2
    blur_px: float = 0.8
    aperture_na: float = 0.01
    debris_count: int = 0
    bubble_count: int = 0
    noise_bank_margin_px: int = 64

    def validated(self, where: str = "render settings") -> RenderSettings:
        """Return self, or raise ConfigError naming the bad field and value."""
        ranges: dict[str, tuple[float, float]] = {
            "background_dn": (1.0, 255.0),
            "snr": (0.5, math.inf),
            "illumination_gradient": (0.0, 0.9),
            "gradient_angle_rad": (-10.0, 10.0),
            "vignetting": (0.0, 0.9),
            "illumination_texture": (0.0, 0.3),
            "shadow_contrast": (0.0, 1.0),
            "centre_highlight": (0.0, 1.0),
            "blur_px": (0.3, 50.0),
            "aperture_na": (0.0, 0.5),
            "debris_count": (0, 1000),
            "bubble_count": (0, 1000),
            "noise_bank_margin_px": (1, 1024),
        }
        for f in fields(self):
            value = getattr(self, f.name)
            lo, hi = ranges[f.name]
            bad_type = isinstance(value, bool) or not isinstance(value, int | float)
            if f.type == "int" and not isinstance(value, int):
                bad_type = True
            if bad_type or math.isnan(value) or not (lo <= value <= hi):
                raise ConfigError(
                    f"{where}: field '{f.name}' = {value!r}: must lie in [{lo}, {hi}]"
                )
        return self


@dataclass(frozen=True)
class ParticleView:
    """The particle as the cameras see it: position at mid-exposure (m, {C_T}), velocity
    (m/s), diameter (m)."""

    xyz_m: tuple[float, float, float]
    diameter_m: float
    velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Distractor:
    """Something in the water that is not the particle: ``kind`` 'debris' or 'bubble'."""

    kind: str
    xyz_m: tuple[float, float, float]
    diameter_m: float
    contrast: float = 0.7


@dataclass(frozen=True)
class NeedleView:
    """The hydrophone needle: its tip (m, {C_T}) and the unit direction from the tip towards
    its holder; the shaft is drawn over ``length_m`` from the tip."""

    tip_xyz_m: tuple[float, float, float]
    axis: tuple[float, float, float] = (0.35, 0.35, 0.868)
    tip_diameter_m: float = 200e-6
    shaft_diameter_m: float = 0.9e-3
    taper_length_m: float = 4.0e-3
    length_m: float = 40.0e-3
    contrast: float = 0.9


@dataclass(frozen=True)
class Scene:
    """Everything one frame shows. ``exposure_s`` sets the motion blur; ``illumination_gain``
    scales the whole illumination (slow lamp drift)."""

    particle: ParticleView | None = None
    needle: NeedleView | None = None
    distractors: tuple[Distractor, ...] = ()
    exposure_s: float = 0.002
    illumination_gain: float = 1.0


@dataclass
class SimCamera:
    """A simulated camera: its true optics, render settings and precomputed images.

    Build it once with :func:`make_sim_camera` (≈ 0.5 s: background and noise bank), then
    call :func:`render_frame` per frame.
    """

    optics: TrueCamera
    settings: RenderSettings
    background: np.ndarray = field(repr=False)  # float32 (H, W), DN, unit gain
    background_low: np.ndarray = field(repr=False)  # uint8: round(background - noise_offset)
    noise_bank: np.ndarray = field(repr=False)  # uint8 (H + m, W + m): noise + noise_offset
    noise_offset: int = 0
    transmission: np.ndarray = field(repr=False, default_factory=lambda: np.ones((1, 1)))
    needle_cache: tuple[NeedleView | None, list] = field(repr=False, default=(None, []))
    distractor_cache: tuple[tuple, list] = field(repr=False, default=((), []))

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of a frame."""
        return self.optics.height, self.optics.width


def illumination(width: int, height: int, settings: RenderSettings, seed: int) -> np.ndarray:
    """The unit-gain background image (float32, DN): gradient × vignetting × fixed pattern."""
    s = settings
    u = (np.arange(width, dtype=np.float32) - (width - 1) / 2) / (width / 2)
    v = (np.arange(height, dtype=np.float32) - (height - 1) / 2) / (width / 2)
    ca, sa = math.cos(s.gradient_angle_rad), math.sin(s.gradient_angle_rad)
    ramp = 1.0 + 0.5 * s.illumination_gradient * (ca * u[None, :] + sa * v[:, None])
    r2_corner = 1.0 + (height / width) ** 2
    vig = 1.0 - s.vignetting * (u[None, :] ** 2 + v[:, None] ** 2) / r2_corner
    img = s.background_dn * ramp * vig
    if s.illumination_texture > 0:
        rng = np.random.default_rng(seed)
        small = rng.standard_normal((height // 64 + 1, width // 64 + 1)).astype(np.float32)
        small = cv2.GaussianBlur(small, (0, 0), 1.5)
        small /= max(float(np.abs(small).max()), 1e-6)
        big = cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
        img = img * (1.0 + s.illumination_texture * big)
    return img.astype(np.float32)


def make_sim_camera(
    optics: TrueCamera, settings: RenderSettings | None = None, seed: int = 0
) -> SimCamera:
    """Precompute the background and the noise bank of one camera (deterministic for seed)."""
    s = (settings or RenderSettings()).validated()
    h, w = optics.height, optics.width
    bg = illumination(w, h, s, seed)
    m = s.noise_bank_margin_px
    if math.isinf(s.snr):
        offset = 0
        bank = np.zeros((h + m, w + m), dtype=np.uint8)
    else:
        sigma = s.background_dn / s.snr
        offset = int(min(math.ceil(4.0 * sigma), 127))
        rng = np.random.default_rng(seed + 1)
        noise = rng.standard_normal((h + m, w + m), dtype=np.float32) * np.float32(sigma)
        bank = np.clip(np.rint(noise) + offset, 0, 2 * offset).astype(np.uint8)
    low = np.clip(np.rint(bg - offset), 0, 255).astype(np.uint8)
    return SimCamera(
        optics=optics,
        settings=s,
        background=bg,
        background_low=low,
        noise_bank=bank,
        noise_offset=offset,
        transmission=np.ones((h, w), dtype=np.float32),
    )


def _disc(r: np.ndarray, radius: float, sigma: float) -> np.ndarray:
    """Soft-edged unit disc: ½ erfc((r - R) / (√2 σ)) (1 inside, 0 outside)."""
    return 0.5 * erfc((r - radius) / (_SQRT2 * sigma))


def _blur_sigma_px(cam: SimCamera, xyz: np.ndarray) -> tuple[float, float]:
    """(edge σ in px, magnification in px/m) at a point: in-focus blur ⊕ depth of field."""
    optics = cam.optics
    mag = float(optics.magnification_px_per_m(xyz)[0])
    coc = 2.0 * cam.settings.aperture_na * abs(float(optics.defocus_m(xyz)[0])) * mag
    return math.hypot(cam.settings.blur_px, coc / 4.0), mag


def _box(cam: SimCamera, uc: float, vc: float, half_u: float, half_v: float):
    """Integer pixel box around (uc, vc) clipped to the image, or None when outside."""
    h, w = cam.shape
    u0, u1 = max(math.floor(uc - half_u), 0), min(math.ceil(uc + half_u) + 1, w)
    v0, v1 = max(math.floor(vc - half_v), 0), min(math.ceil(vc + half_v) + 1, h)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


def _round_object(
    cam: SimCamera,
    xyz: np.ndarray,
    diameter_m: float,
    profile,
    velocity_m_s: np.ndarray | None = None,
    exposure_s: float = 0.0,
):
    """Box and transmission of a radially symmetric object, motion-blurred when moving.
    ``profile(r, R, sigma)`` gives the transmission at radius r (px)."""
    optics = cam.optics
    try:
        (uc, vc), = optics.project(xyz)
    except ValueError:
        return None
    sigma, mag = _blur_sigma_px(cam, xyz)
    radius = 0.5 * diameter_m * mag
    path = np.zeros(2)
    if velocity_m_s is not None and exposure_s > 0:
        path = optics.jacobian(xyz[0]) @ velocity_m_s * exposure_s
    half = radius + 4.0 * sigma + 2.0
    box = _box(cam, uc, vc, half + abs(path[0]) / 2, half + abs(path[1]) / 2)
    if box is None:
        return None
    v0, v1, u0, u1 = box
    uu = np.arange(u0, u1, dtype=np.float64)[None, :] - uc
    vv = np.arange(v0, v1, dtype=np.float64)[:, None] - vc
    n = max(1, math.ceil(float(np.hypot(*path)) / 0.5))
    acc = np.zeros((v1 - v0, u1 - u0))
    for k in range(n):
        s = (k + 0.5) / n - 0.5
        r = np.hypot(uu - s * path[0], vv - s * path[1])
        acc += profile(r, radius, sigma)
    return box, (acc / n).astype(np.float32)


def _particle_profile(settings: RenderSettings):
    """Transmission of the particle's shadow: dark soft disc with a bright centre spot."""

    def profile(r: np.ndarray, radius: float, sigma: float) -> np.ndarray:
        hs = 0.3 * radius
        hs_b2 = hs * hs + sigma * sigma
        spot = (hs * hs / hs_b2) * np.exp(-0.5 * r * r / hs_b2)
        return 1.0 - settings.shadow_contrast * _disc(r, radius, sigma) + (
            settings.centre_highlight * spot
        )

    return profile


def _debris_profile(contrast: float):
    def profile(r: np.ndarray, radius: float, sigma: float) -> np.ndarray:
        return 1.0 - contrast * _disc(r, radius, sigma)

    return profile


def _bubble_profile(contrast: float):
    """Dark ring from 0.7 R to R with a centre (r < 0.45 R) brighter than the background."""

    def profile(r: np.ndarray, radius: float, sigma: float) -> np.ndarray:
        ring = _disc(r, radius, sigma) - _disc(r, 0.7 * radius, sigma)
        return 1.0 - contrast * ring + 0.35 * _disc(r, 0.45 * radius, sigma)

    return profile


def _needle_patches(cam: SimCamera, needle: NeedleView) -> list:
    """Boxes and transmissions of the needle, in bands along the shaft's major image axis so
    that only pixels near the shaft are evaluated (each pixel at most once)."""
    optics = cam.optics
    tip = np.asarray(needle.tip_xyz_m, dtype=float)
    axis = np.asarray(needle.axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    end = tip + needle.length_m * axis
    try:
        p_uv, q_uv = optics.project(np.vstack([tip, end]))
    except ValueError:
        return []
    sig_tip, mag = _blur_sigma_px(cam, tip[None])
    sig_end, _ = _blur_sigma_px(cam, end[None])
    d = q_uv - p_uv
    length = float(np.hypot(*d))
    w_tip = 0.5 * needle.tip_diameter_m * mag
    w_shaft = 0.5 * needle.shaft_diameter_m * mag
    taper_t = needle.taper_length_m / needle.length_m
    margin = w_shaft + 4.0 * max(sig_tip, sig_end) + 2.0
    h, w = cam.shape
    major = 1 if abs(d[1]) >= abs(d[0]) else 0  # 1: band by rows (v), 0: by columns (u)
    minor = 1 - major
    lo = min(p_uv[major], q_uv[major]) - margin
    hi = max(p_uv[major], q_uv[major]) + margin
    size_major = h if major == 1 else w
    size_minor = w if major == 1 else h
    lo, hi = max(math.floor(lo), 0), min(math.ceil(hi) + 1, size_major)
    widen = margin * (length / abs(d[major]) if abs(d[major]) > 1e-9 else 1.0) + 1.0
    patches = []
    band = 48
    for b0 in range(lo, hi, band):
        b1 = min(b0 + band, hi)
        # minor-axis extent of the centreline over this band (clamped to the segment)
        ends = []
        for m in (b0, b1):
            t = (m - p_uv[major]) / d[major] if abs(d[major]) > 1e-9 else 0.0
            t = min(max(t, 0.0), 1.0)
            ends.append(p_uv[minor] + t * d[minor])
        c0 = max(math.floor(min(ends) - widen), 0)
        c1 = min(math.ceil(max(ends) + widen) + 1, size_minor)
        if c0 >= c1:
            continue
        if major == 1:
            v0, v1, u0, u1 = b0, b1, c0, c1
        else:
            v0, v1, u0, u1 = c0, c1, b0, b1
        uu = np.arange(u0, u1, dtype=np.float64)[None, :] - p_uv[0]
        vv = np.arange(v0, v1, dtype=np.float64)[:, None] - p_uv[1]
        if length > 1e-6:
            t = (uu * d[0] + vv * d[1]) / (length * length)
            perp = np.abs(uu * d[1] - vv * d[0]) / length
        else:
            t = np.zeros_like(uu + vv)
            perp = np.hypot(uu, vv)
        tc = np.clip(t, 0.0, 1.0)
        dist = np.where(t < 0, np.hypot(uu, vv), perp)
        half_w = w_tip + (w_shaft - w_tip) * np.minimum(tc / taper_t, 1.0)
        sigma = sig_tip + (sig_end - sig_tip) * tc
        cover = 0.5 * erfc((dist - half_w) / (_SQRT2 * sigma))
        cover = np.where(t > 1.0, 0.0, cover)
        trans = (1.0 - needle.contrast * cover).astype(np.float32)
        patches.append(((v0, v1, u0, u1), trans))
    return patches


def _distractor_patches(cam: SimCamera, scene: Scene) -> list:
    """Boxes and transmissions of the scene's distractors (cached while they stay put)."""
    patches = []
    for dis in scene.distractors:
        profile = _debris_profile(dis.contrast) if dis.kind == "debris" else _bubble_profile(
            dis.contrast
        )
        got = _round_object(cam, np.asarray(dis.xyz_m, dtype=float)[None], dis.diameter_m,
                            profile)
        if got is not None:
            patches.append(got)
    return patches


def random_distractors(
    rig: RigConfig, settings: RenderSettings, rng: np.random.Generator
) -> tuple[Distractor, ...]:
    """``debris_count`` specks (30-150 µm) and ``bubble_count`` bubbles (150-900 µm) at
    uniform random places in the workspace grown by 5 mm (seen by both cameras)."""
    lo = np.asarray(rig.workspace.min_m) - 0.005
    hi = np.asarray(rig.workspace.max_m) + 0.005
    out: list[Distractor] = []
    for kind, count, (dmin, dmax) in (
        ("debris", settings.debris_count, (30e-6, 150e-6)),
        ("bubble", settings.bubble_count, (150e-6, 900e-6)),
    ):
        for _ in range(count):
            xyz = lo + (hi - lo) * rng.random(3)
            out.append(
                Distractor(
                    kind=kind,
                    xyz_m=(float(xyz[0]), float(xyz[1]), float(xyz[2])),
                    diameter_m=float(rng.uniform(dmin, dmax)),
                    contrast=float(rng.uniform(0.5, 0.9)),
                )
            )
    return tuple(out)


def _check_scene(scene: Scene) -> None:
    """Refuse scenes with non-finite or out-of-range values, naming the field."""

    def bad(name: str, value: object, why: str) -> ValueError:
        return ValueError(f"scene: field '{name}' = {value!r}: {why}")

    if not (math.isfinite(scene.exposure_s) and 0.0 <= scene.exposure_s <= 1.0):
        raise bad("exposure_s", scene.exposure_s, "must lie in [0, 1] s")
    if not (math.isfinite(scene.illumination_gain) and 0.0 < scene.illumination_gain <= 4.0):
        raise bad("illumination_gain", scene.illumination_gain, "must lie in (0, 4]")
    p = scene.particle
    if p is not None:
        if not all(math.isfinite(x) for x in (*p.xyz_m, *p.velocity_m_s)):
            raise bad("particle", p, "position and velocity must be finite")
        if not (0.0 < p.diameter_m < 0.01):
            raise bad("particle.diameter_m", p.diameter_m, "must lie in (0, 0.01) m")
    for i, dis in enumerate(scene.distractors):
        if dis.kind not in DISTRACTOR_KINDS:
            raise bad(f"distractors[{i}].kind", dis.kind, f"must be one of {DISTRACTOR_KINDS}")
        if not (0.0 < dis.diameter_m < 0.01) or not all(math.isfinite(x) for x in dis.xyz_m):
            raise bad(f"distractors[{i}]", dis, "needs a finite position and 0 < d < 10 mm")
    if scene.needle is not None:
        n = scene.needle
        if not all(math.isfinite(x) for x in (*n.tip_xyz_m, *n.axis)) or not np.any(n.axis):
            raise bad("needle", n, "tip and axis must be finite, axis non-zero")


def noise_window(camera: SimCamera, rng: np.random.Generator) -> tuple[int, int]:
    """The (row, column) offset of a frame's noise in the camera's noise bank: the one
    random draw of :func:`render_frame` (draw it first to render the frame elsewhere)."""
    m = camera.settings.noise_bank_margin_px
    r0, c0 = (int(x) for x in rng.integers(0, m + 1, size=2))
    return r0, c0


def render_frame(
    camera: SimCamera,
    scene: Scene,
    rng: np.random.Generator | None,
    out: np.ndarray | None = None,
    window: tuple[int, int, int, int] | None = None,
    noise_at: tuple[int, int] | None = None,
) -> np.ndarray:
    """Render one mono8 frame of ``scene``: the whole sensor, (rows, columns) = (height,
    width), or only the region of interest ``window`` = (u0, v0, width, height) px, which is
    exactly that crop of the full frame for the same ``rng`` draw (the cost scales with the
    window's area: only the ROI is rendered).

    ``rng`` chooses the noise window (deterministic for its seed; :func:`noise_window`),
    unless ``noise_at`` gives the offset already drawn (then ``rng`` is not used: frames of
    two cameras can be rendered on two threads with the draws made in order beforehand).
    ``out`` may be a reused uint8 buffer of the frame's shape (saves the page faults of a
    fresh 5 MB array).
    """
    _check_scene(scene)
    h, w = camera.shape
    wu, wv, ww, wh = (0, 0, w, h) if window is None else (int(x) for x in window)
    if not (wu >= 0 and wv >= 0 and ww >= 1 and wh >= 1 and wu + ww <= w and wv + wh <= h):
        raise ValueError(f"window = {window!r}: must be (u0, v0, width, height) inside "
                         f"the {w} x {h} sensor")
    if out is None:
        out = np.empty((wh, ww), dtype=np.uint8)
    elif out.shape != (wh, ww) or out.dtype != np.uint8:
        raise ValueError(f"out: shape {out.shape} dtype {out.dtype}: expected {(wh, ww)} uint8")
    if noise_at is None:
        if rng is None:
            raise ValueError("render_frame: rng is None and no noise_at given")
        noise_at = noise_window(camera, rng)
    m = camera.settings.noise_bank_margin_px
    r0, c0 = (int(x) for x in noise_at)
    if not (0 <= r0 <= m and 0 <= c0 <= m):
        raise ValueError(f"noise_at = {noise_at!r}: must lie in [0, {m}]")
    noise = camera.noise_bank[r0 : r0 + h, c0 : c0 + w]  # full-sensor coordinates
    gain = float(scene.illumination_gain)
    off = camera.noise_offset
    low = camera.background_low[wv : wv + wh, wu : wu + ww]
    nwin = noise[wv : wv + wh, wu : wu + ww]
    if gain == 1.0:
        cv2.add(low, nwin, dst=out)
    else:
        cv2.addWeighted(low, gain, nwin, 1.0, (gain - 1.0) * off, dst=out)

    patches: list = []
    p = scene.particle
    if p is not None:
        got = _round_object(
            camera,
            np.asarray(p.xyz_m, dtype=float)[None],
            p.diameter_m,
            _particle_profile(camera.settings),
            np.asarray(p.velocity_m_s, dtype=float),
            scene.exposure_s,
        )
        if got is not None:
            patches.append(got)
    if scene.distractors:
        if camera.distractor_cache[0] != scene.distractors:
            camera.distractor_cache = (scene.distractors, _distractor_patches(camera, scene))
        patches.extend(camera.distractor_cache[1])
    if scene.needle is not None:
        if camera.needle_cache[0] != scene.needle:
            camera.needle_cache = (scene.needle, _needle_patches(camera, scene.needle))
        patches.extend(camera.needle_cache[1])

    # each patch clipped to the window: (box in sensor px, the patch's part inside it)
    clipped = []
    for (v0, v1, u0, u1), t in patches:
        a0, a1 = max(v0, wv), min(v1, wv + wh)
        b0, b1 = max(u0, wu), min(u1, wu + ww)
        if a0 < a1 and b0 < b1:
            clipped.append(((a0, a1, b0, b1), t[a0 - v0 : a1 - v0, b0 - u0 : b1 - u0]))
    trans = camera.transmission
    for (v0, v1, u0, u1), t in clipped:
        trans[v0:v1, u0:u1] *= t
    for v0, v1, u0, u1 in (b for b, _ in clipped):
        clean = camera.background[v0:v1, u0:u1] * (gain * trans[v0:v1, u0:u1])
        val = clean + noise[v0:v1, u0:u1].astype(np.float32) + np.float32(0.5 - off)
        out[v0 - wv : v1 - wv, u0 - wu : u1 - wu] = np.clip(val, 0.0, 255.0).astype(np.uint8)
    for v0, v1, u0, u1 in (b for b, _ in clipped):
        trans[v0:v1, u0:u1] = 1.0
    return out
