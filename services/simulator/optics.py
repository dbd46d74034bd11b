"""True optics of the simulated cameras: the geometry the images are rendered through.

The calibration (paper, Eq. 1-2) models each camera as an affine map: a global 4×3 image
Jacobian J about a reference point. The simulated cameras deliberately are *not* that model,
so that calibration and localisation have real, paper-sized errors to find:

- each camera is a pinhole (perspective projection) whose centre sits a finite distance
  ``pupil_distance_m`` in front of the focal plane. A zoom microscope lens with a distant
  entrance pupil is nearly telecentric; the equivalent pinhole is therefore metres away, and
  the residual perspective (magnification changing with depth, ~1/D) is what a global J cannot
  absorb. With the defaults the errors of a best-fit global J over the workspace are tens of
  µm (the paper reports < 100 µm);
- the camera's orientation is the one the paper's J implies (an RQ split of the camera's two
  J rows into intrinsics and orthonormal rows), turned by a small extra rotation
  ``rotation_rad`` so that the nominal prior J is not the truth either;
- the reference point of the prior projects exactly to the prior's reference pixel.

Image convention (ARCHITECTURE §2): (u, v) = (column, row), v down, pixel centres at integer
coordinates as OpenCV has them. The principal point is the image centre ((W-1)/2, (H-1)/2).

The top camera V with the paper's J (u ≈ -x, v ≈ -y while looking down -z) sees a mirrored
image (the rows of its rotation have determinant -1), as a camera behind a fold mirror does.
The projection formula below does not care.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from common.rig import CalibrationPrior, ConfigError, RigConfig

CAMERA_NAMES = ("H", "V")

# Viewing direction in {C_T} for each camera (ARCHITECTURE §2: H looks along x, V along z,
# V from above the tank, i.e. towards -z).
_VIEW_DIRECTION = {"H": (1.0, 0.0, 0.0), "V": (0.0, 0.0, -1.0)}
# Rows of the prior J that belong to each camera (Eq. 1 order [uH, vH, uV, vV]).
_J_ROWS = {"H": (0, 1), "V": (2, 3)}


@dataclass(frozen=True)
class OpticsConfig:
    """How one true camera departs from the paper's affine model.

    pupil_distance_m: distance from the equivalent pinhole to the focal plane along the
        optical axis, m (larger = closer to telecentric).
    rotation_rad: extra rotation about the camera's own x, y, z axes, rad (small).
    focus_offset_m: focal plane position along the optical axis relative to the reference
        point, m (positive = farther from the camera).
    """

    pupil_distance_m: float = 5.0
    rotation_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    focus_offset_m: float = 0.0

    def validated(self, where: str) -> OpticsConfig:
        """Return self, or raise ConfigError naming the bad field and value."""
        if not (math.isfinite(self.pupil_distance_m) and 0.05 <= self.pupil_distance_m <= 1e3):
            raise ConfigError(
                f"{where}: field 'pupil_distance_m' = {self.pupil_distance_m!r}: "
                "must lie in [0.05, 1000] m"
            )
        if len(self.rotation_rad) != 3 or not all(
            math.isfinite(a) and abs(a) <= 0.2 for a in self.rotation_rad
        ):
            raise ConfigError(
                f"{where}: field 'rotation_rad' = {self.rotation_rad!r}: "
                "expected 3 finite angles of at most 0.2 rad"
            )
        if not (math.isfinite(self.focus_offset_m) and abs(self.focus_offset_m) <= 0.05):
            raise ConfigError(
                f"{where}: field 'focus_offset_m' = {self.focus_offset_m!r}: "
                "must lie in [-0.05, 0.05] m"
            )
        return self


# Defaults of the simulated rig: a few tenths of a degree of extra rotation per camera.
DEFAULT_OPTICS = {
    "H": OpticsConfig(rotation_rad=(0.004, -0.003, 0.006)),
    "V": OpticsConfig(rotation_rad=(-0.003, 0.005, -0.004)),
}


def _rotation(angles_rad: tuple[float, float, float]) -> np.ndarray:
    """Rotation matrix Rz(c) · Ry(b) · Rx(a) for angles (a, b, c) about x, y, z, rad."""
    a, b, c = angles_rad
    ca, sa, cb, sb, cc, sc = math.cos(a), math.sin(a), math.cos(b), math.sin(b), \
        math.cos(c), math.sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rz @ ry @ rx


def split_affine_rows(rows_px_per_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RQ-split a camera's 2×3 affine Jacobian A into K (2×2 upper triangular, px/m) and
    Q (2×3, orthonormal rows) with A = K Q. K holds scale and skew, Q the orientation."""
    a1, a2 = np.asarray(rows_px_per_m, dtype=float)
    k22 = float(np.linalg.norm(a2))
    q2 = a2 / k22
    k12 = float(a1 @ q2)
    a1p = a1 - k12 * q2
    k11 = float(np.linalg.norm(a1p))
    q1 = a1p / k11
    return np.array([[k11, k12], [0.0, k22]]), np.vstack([q1, q2])


@dataclass(frozen=True)
class TrueCamera:
    """A pinhole camera in {C_T}.

    A point X (m) maps to camera coordinates Xc = R (X - C); then
    u = cx + (fx Xc0 + skew Xc1) / Xc2 and v = cy + fy Xc1 / Xc2 (px).
    ``focus_depth_m`` is the depth Xc2 of the focal plane.
    """

    name: str
    width: int
    height: int
    rotation: np.ndarray = field(repr=False)  # 3×3, rows = camera axes in {C_T}
    centre_m: np.ndarray = field(repr=False)  # pinhole position in {C_T}, m
    fx: float
    fy: float
    skew: float
    cx: float
    cy: float
    focus_depth_m: float

    def camera_coordinates(self, xyz_m: np.ndarray) -> np.ndarray:
        """Points (M, 3) in {C_T}, m -> camera frame (M, 3), m."""
        pts = np.asarray(xyz_m, dtype=float).reshape(-1, 3)
        return (pts - self.centre_m) @ self.rotation.T

    def project(self, xyz_m: np.ndarray) -> np.ndarray:
        """Points (M, 3) in {C_T}, m -> image points (M, 2) as (u, v), px."""
        xc = self.camera_coordinates(xyz_m)
        z = xc[:, 2]
        if np.any(z <= 0):
            raise ValueError(f"camera {self.name}: point behind the camera (depth {z.min()} m)")
        u = self.cx + (self.fx * xc[:, 0] + self.skew * xc[:, 1]) / z
        v = self.cy + self.fy * xc[:, 1] / z
        return np.column_stack([u, v])

    def depth_m(self, xyz_m: np.ndarray) -> np.ndarray:
        """Depth along the optical axis of points (M, 3), m."""
        return self.camera_coordinates(xyz_m)[:, 2]

    def defocus_m(self, xyz_m: np.ndarray) -> np.ndarray:
        """Signed distance of points (M, 3) from the focal plane along the axis, m."""
        return self.depth_m(xyz_m) - self.focus_depth_m

    def magnification_px_per_m(self, xyz_m: np.ndarray) -> np.ndarray:
        """Image scale at points (M, 3): mean of the two focal lengths over depth, px/m.
        A sphere of diameter d at X images as a disc of about d · magnification px."""
        return 0.5 * (self.fx + self.fy) / self.depth_m(xyz_m)

    def jacobian(self, xyz_m: np.ndarray) -> np.ndarray:
        """Local image Jacobian d(u, v)/dX at one point (3,), 2×3 in px/m."""
        x, y, z = self.camera_coordinates(xyz_m)[0]
        d_cam = np.array(
            [
                [self.fx / z, self.skew / z, -(self.fx * x + self.skew * y) / z**2],
                [0.0, self.fy / z, -self.fy * y / z**2],
            ]
        )
        return d_cam @ self.rotation


def project(camera: TrueCamera, xyz_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project points (M, 3) in {C_T}, m, through the true optics: returns (u, v) in px."""
    uv = camera.project(xyz_m)
    return uv[:, 0], uv[:, 1]


def make_true_camera(
    rig: RigConfig, name: str, config: OpticsConfig | None = None
) -> TrueCamera:
    """Build camera ``name`` ('H' or 'V') from the rig's calibration prior and ``config``.

    The nominal orientation and scale come from the prior J rows of that camera; the pinhole
    sits ``pupil_distance_m`` from the reference point's focal plane; the extra rotation is
    applied in the camera frame; the reference point projects onto the prior's reference
    pixel exactly.
    """
    if name not in CAMERA_NAMES:
        raise ConfigError(f"camera name {name!r}: must be one of {', '.join(CAMERA_NAMES)}")
    cfg = (config or DEFAULT_OPTICS[name]).validated(f"optics of camera {name}")
    prior: CalibrationPrior = rig.calibration_prior
    jac = np.asarray(prior.jacobian_px_per_m, dtype=float)[list(_J_ROWS[name])]
    k, q = split_affine_rows(jac)
    n = np.cross(q[0], q[1])
    if n @ np.asarray(_VIEW_DIRECTION[name]) < 0:
        n = -n  # mirrored image (determinant -1), see the module docstring
    r_nominal = np.vstack([q, n])
    rotation = _rotation(cfg.rotation_rad) @ r_nominal
    z0 = cfg.pupil_distance_m
    fx, skew, fy = k[0, 0] * z0, k[0, 1] * z0, k[1, 1] * z0
    cx = (rig.camera.width - 1) / 2.0
    cy = (rig.camera.height - 1) / 2.0
    ref_uv = np.asarray(prior.reference_uv_h_px if name == "H" else prior.reference_uv_v_px)
    # Camera-frame coordinates of the reference point that give ref_uv at depth z0.
    yc = (ref_uv[1] - cy) * z0 / fy
    xc = ((ref_uv[0] - cx) * z0 - skew * yc) / fx
    ref = np.asarray(prior.reference_xyz_m, dtype=float)
    centre = ref - rotation.T @ np.array([xc, yc, z0])
    return TrueCamera(
        name=name,
        width=rig.camera.width,
        height=rig.camera.height,
        rotation=rotation,
        centre_m=centre,
        fx=fx,
        fy=fy,
        skew=skew,
        cx=cx,
        cy=cy,
        focus_depth_m=z0 + cfg.focus_offset_m,
    )


def make_true_cameras(
    rig: RigConfig, configs: dict[str, OpticsConfig] | None = None
) -> dict[str, TrueCamera]:
    """Both cameras of the rig, keyed 'H' and 'V' (defaults from DEFAULT_OPTICS)."""
    configs = configs or {}
    return {n: make_true_camera(rig, n, configs.get(n)) for n in CAMERA_NAMES}
