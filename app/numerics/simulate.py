"""A simulated device measuring a reference plate: for the demo, the tests and the benchmarks.

The device maps a true plate position xy (mm) to device coordinates uv (device units) as

    uv = offset + scale · A · (xy + Δ(xy)),     A = Rot(rotation) · [[1 + a/2, shear], [0, 1 − a/2]]

with a = ``anisotropy`` and Δ (mm) the sum of the non-affine terms, written in the normalised
position ξ = xy / R (R = ``field_radius_mm``, the plate's corner for the presets, ρ = |ξ|):

- radial (Brown): ``Δ = ξ · (k1 ρ² + k2 ρ⁴)`` µm, so at ρ = 1 the radial displacement is
  ``k1_um + k2_um`` µm; > 0 is pincushion, < 0 barrel;
- decentering (tangential, Brown–Conrady): ``Δx = 2 p1 ξη + p2 (ρ² + 2ξ²)``,
  ``Δy = p1 (ρ² + 2η²) + 2 p2 ξη`` µm;
- ripples: ``amplitude · sin(2π (x cos α + y sin α)/λ + φ)`` µm, smooth but not polynomial, with
  wavelengths of a few plate steps: what a polynomial cannot follow and an interpolation only
  partly can (periodic screw errors, deflection-electronics ripple, film-flatness waves);
- Gaussian bumps: ``amplitude · exp(−|xy − c|² / (2σ²))`` µm (a local deformation).

A camera-lens device (:meth:`SimulatedDevice.camera_lens`, a :class:`Lens`) adds the lens's
own displacement ``Δ_lens = c + R·ξ_d(ξ) − xy``, ξ = (xy − c)/R, with c the distortion centre
(decentred from the plate centre) and R the lens's normalisation radius: the full Brown–Conrady
model (OpenCV's k1, k2, k3 in r², tangential p1, p2) or one of lensfun's radial models (poly3,
poly5, ptlens, written in r). The device reading is then the affine image (pixels) of the
distorted plate position. :func:`camera_plate` spans a lens's frame (36 × 24 mm by default)
with a plate of rows × cols nodes, and :data:`LENS_PRESETS` names realistic lenses.

Δ(0) = 0 apart from the ripples, bumps and lens. For the default parameters the derivative of Δ is
below 1e−2 everywhere on the plate, so xy ↦ xy + Δ(xy) is injective there (a contraction
perturbation of the identity on a convex set) and the device map does not fold.

A measurement of the plate adds, per repetition, independent normal noise in device
coordinates, an optional linear drift (a shift and/or a scale creeping with the repetition
index), missing nodes and damaged crosses (outliers: a fixed large error in every repetition).
Everything random comes from ``np.random.default_rng(seed)`` split into independent streams,
so changing, say, the number of outliers does not change the noise.

Example
-------
>>> from app.numerics.plate import Plate
>>> sim = simulate_plate(Plate(11, 11, 10.0, 10.0), repetitions=5, noise_um=1.0, seed=1)
>>> sim.measurement.samples.shape
(5, 11, 11, 2)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import EstimationError, ParameterError
from .plate import Measurement, Plate

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

UM = 1e-3  # mm per µm

#: The plate the parameter defaults are written for (21 × 21 nodes, 10 mm steps, 200 mm square).
REFERENCE_PLATE = Plate(21, 21, 10.0, 10.0)


def _corner_radius(plate: Plate) -> float:
    """Half-diagonal of the plate's lattice, mm."""
    _, x1, _, y1 = plate.extent
    return float(math.hypot(x1, y1))


def _mean_step(plate: Plate) -> float:
    return 0.5 * (float(plate.step_x) + float(plate.step_y))


_REF_RADIUS = _corner_radius(REFERENCE_PLATE)
_REF_STEP = _mean_step(REFERENCE_PLATE)


@dataclass(frozen=True)
class Ripple:
    """A plane sinusoidal displacement wave.

    Parameters
    ----------
    amplitude_um
        (ax, ay) displacement amplitude on the plate, µm.
    wavelength_mm
        Wavelength, mm (a few plate steps for a realistic, hard-to-fit ripple).
    angle_rad
        Direction of the wave vector from the x axis, rad.
    phase_rad
        Phase at the plate centre, rad.
    """

    amplitude_um: tuple[float, float]
    wavelength_mm: float
    angle_rad: float = 0.0
    phase_rad: float = 0.0

    def __post_init__(self) -> None:
        _check_pair("Ripple.amplitude_um", self.amplitude_um)
        object.__setattr__(self, "amplitude_um", _pair(self.amplitude_um))
        _check_positive("Ripple.wavelength_mm", self.wavelength_mm)
        _check_finite("Ripple.angle_rad", self.angle_rad)
        _check_finite("Ripple.phase_rad", self.phase_rad)


@dataclass(frozen=True)
class Bump:
    """A Gaussian displacement bump.

    Parameters
    ----------
    amplitude_um
        (ax, ay) displacement at the centre, µm.
    center_mm
        (x, y) centre on the plate, mm.
    sigma_mm
        Standard deviation of the Gaussian, mm.
    """

    amplitude_um: tuple[float, float]
    center_mm: tuple[float, float]
    sigma_mm: float

    def __post_init__(self) -> None:
        _check_pair("Bump.amplitude_um", self.amplitude_um)
        _check_pair("Bump.center_mm", self.center_mm)
        object.__setattr__(self, "amplitude_um", _pair(self.amplitude_um))
        object.__setattr__(self, "center_mm", _pair(self.center_mm))
        _check_positive("Bump.sigma_mm", self.sigma_mm)


#: Lens models: Brown–Conrady (OpenCV) and lensfun's radial models.
LENS_MODELS = ("brown", "poly3", "poly5", "ptlens")
_LENS_N_COEFFS = {"brown": 3, "poly3": 1, "poly5": 2, "ptlens": 3}

#: The frame a camera plate spans by default: a 36 × 24 mm (full-frame) sensor, mm.
FRAME_MM = (36.0, 24.0)


@dataclass(frozen=True)
class Lens:
    """Distortion of a camera lens, in normalised coordinates ξ = (xy − c)/R on the plate.

    The distorted position is ``c + R·ξ_d`` with, for r = |ξ|, ξ = (ξ, η):

    - ``brown`` (OpenCV, coefficients k1, k2, k3):
      ``ξ_d = ξ·(1 + k1 r² + k2 r⁴ + k3 r⁶) + t(ξ)``;
    - ``poly3`` (lensfun, k1): ``r_d = r·(1 − k1 + k1 r²)``;
    - ``poly5`` (lensfun, k1, k2): ``r_d = r·(1 + k1 r² + k2 r⁴)``;
    - ``ptlens`` (lensfun, a, b, c): ``r_d = r·(a r³ + b r² + c r + 1 − a − b − c)``;

    the lensfun models map ξ along its ray (``ξ_d = ξ·r_d/r``), and the tangential term
    t(ξ) = (2 p1 ξη + p2 (r² + 2ξ²), p1 (r² + 2η²) + 2 p2 ξη) is added for any model (lensfun
    itself has none; leave ``tangential`` at zero for a pure lensfun lens).

    Parameters
    ----------
    model
        One of :data:`LENS_MODELS`.
    coefficients
        The model's coefficients in the order above (3, 1, 2 or 3 numbers).
    radius_mm
        Normalisation radius R, mm: OpenCV-like use the half-diagonal of the frame, lensfun
        (Hugin convention) half its shorter side, so r = 1 there.
    tangential
        (p1, p2), dimensionless (in units of R).
    center_mm
        Distortion centre c on the plate, mm (the plate centre is (0, 0)).
    """

    model: str
    coefficients: tuple[float, ...]
    radius_mm: float
    tangential: tuple[float, float] = (0.0, 0.0)
    center_mm: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if self.model not in LENS_MODELS:
            raise ParameterError(
                f"Lens.model must be one of {', '.join(LENS_MODELS)}, got {self.model!r}",
                "model",
            )
        n = _LENS_N_COEFFS[self.model]
        coeffs = self.coefficients
        if not isinstance(coeffs, tuple | list) or len(coeffs) != n:
            raise ParameterError(
                f"Lens.coefficients of a {self.model} lens must be {n} numbers, got {coeffs!r}",
                "coefficients",
            )
        for c in coeffs:
            _check_finite("Lens.coefficients", c)
        object.__setattr__(self, "coefficients", tuple(float(c) for c in coeffs))
        _check_positive("Lens.radius_mm", self.radius_mm)
        _check_pair("Lens.tangential", self.tangential)
        _check_pair("Lens.center_mm", self.center_mm)
        object.__setattr__(self, "tangential", _pair(self.tangential))
        object.__setattr__(self, "center_mm", _pair(self.center_mm))

    def radial_factor(self, r: ArrayLike) -> FloatArray:
        """r_d / r as a function of the normalised radius r (the model's own formula)."""
        r = np.asarray(r, dtype=np.float64)
        s = r * r
        k = self.coefficients
        if self.model == "brown":
            return 1.0 + s * (k[0] + s * (k[1] + s * k[2]))
        if self.model == "poly3":
            return 1.0 - k[0] + k[0] * s
        if self.model == "poly5":
            return 1.0 + s * (k[0] + s * k[1])
        a, b, c = k
        return 1.0 - a - b - c + r * (c + r * (b + r * a))

    def _radial_factor_derivative(self, r: FloatArray) -> tuple[FloatArray, float]:
        """(h, c) with d(r_d/r)/dr / r = h + c/r (c ≠ 0 only for ptlens's r-term)."""
        s = r * r
        k = self.coefficients
        if self.model == "brown":
            return 2.0 * k[0] + s * (4.0 * k[1] + 6.0 * k[2] * s), 0.0
        if self.model == "poly3":
            return np.full_like(r, 2.0 * k[0]), 0.0
        if self.model == "poly5":
            return 2.0 * k[0] + 4.0 * k[1] * s, 0.0
        a, b, c = k
        return 2.0 * b + 3.0 * a * r, c

    def distort_normalised(self, xi: ArrayLike) -> FloatArray:
        """(..., 2) ξ ↦ ξ_d in normalised coordinates."""
        q = _as_points(xi)
        x, y = q[..., 0], q[..., 1]
        s = x * x + y * y
        g = self.radial_factor(np.sqrt(s))
        p1, p2 = self.tangential
        xd = x * g + 2.0 * p1 * x * y + p2 * (s + 2.0 * x * x)
        yd = y * g + p1 * (s + 2.0 * y * y) + 2.0 * p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def displacement(self, xy: ArrayLike) -> FloatArray:
        """(..., 2) the lens's displacement on the plate, ``c + R·ξ_d − xy``, mm."""
        p = _as_points(xy)
        c = np.asarray(self.center_mm)
        R = float(self.radius_mm)
        xi = (p - c) / R
        return R * (self.distort_normalised(xi) - xi)

    def displacement_jacobian(self, xy: ArrayLike) -> FloatArray:
        """(..., 2, 2) ∂Δ_lens/∂xy = ∂ξ_d/∂ξ − I, dimensionless."""
        p = _as_points(xy)
        q = (p - np.asarray(self.center_mm)) / float(self.radius_mm)
        x, y = q[..., 0], q[..., 1]
        r = np.hypot(x, y)
        g = self.radial_factor(r)
        h, c = self._radial_factor_derivative(r)
        # ∂(ξ g(r))/∂ξ = g I + (g'(r)/r) ξξᵀ, and g'(r)/r = h + c/r; ξξᵀ/r → 0 at r = 0.
        inv_r = np.divide(1.0, r, out=np.zeros_like(r), where=r > 0)
        w = h + c * inv_r
        p1, p2 = self.tangential
        j00 = g + w * x * x + 2 * p1 * y + 6 * p2 * x - 1.0
        j01 = w * x * y + 2 * p1 * x + 2 * p2 * y
        j10 = w * x * y + 2 * p1 * x + 2 * p2 * y
        j11 = g + w * y * y + 6 * p1 * y + 2 * p2 * x - 1.0
        return np.stack([np.stack([j00, j01], -1), np.stack([j10, j11], -1)], -2)

    def corner_distortion(self, frame_mm: tuple[float, float] = FRAME_MM) -> float:
        """Radial distortion at the frame's corner relative to the paraxial scale,
        ``r_d / (r · g(0)) − 1`` for a centred lens (< 0 barrel, > 0 pincushion)."""
        r = math.hypot(frame_mm[0] / 2, frame_mm[1] / 2) / float(self.radius_mm)
        return float(self.radial_factor(r) / self.radial_factor(0.0) - 1.0)


def _half_diagonal(frame_mm: tuple[float, float]) -> float:
    return math.hypot(frame_mm[0] / 2, frame_mm[1] / 2)


def _half_short_side(frame_mm: tuple[float, float]) -> float:
    return min(frame_mm) / 2


def lens_preset(name: str, frame_mm: tuple[float, float] = FRAME_MM) -> Lens:
    """A named lens of :data:`LENS_PRESETS` for a frame of ``frame_mm`` (width, height).

    Brown lenses are normalised by the frame's half-diagonal (r = 1 at the corner), lensfun
    lenses by half the shorter side (r ≈ 1.80 at the corner of a 3:2 frame). Distortion
    centres are decentred by 0.5–2.5 % of the frame. Radial distortion at the corner
    (:meth:`Lens.corner_distortion`) is 0.5–3 %, barrel and pincushion, except ``brown-wide``
    (a strong wide-angle, −6.8 %).
    """
    w, h = frame_mm
    diag, short = _half_diagonal(frame_mm), _half_short_side(frame_mm)
    presets: dict[str, Lens] = {
        # A standard zoom at its short end: barrel −2.0 %, decentred by 1.7 % of the frame.
        "brown-barrel": Lens(
            "brown", (-0.025, 0.006, -0.001), diag, (2e-4, -1.5e-4), (0.017 * w, -0.017 * h)
        ),
        # A telephoto: pincushion +1.0 %.
        "brown-pincushion": Lens(
            "brown", (0.008, 0.002, 0.0), diag, (-1e-4, 2e-4), (-0.01 * w, 0.015 * h)
        ),
        # A good prime: barrel −0.5 %, small decentring.
        "brown-mild": Lens("brown", (-0.006, 0.001, 0.0), diag, (5e-5, 5e-5), (0.005 * w, 0.0)),
        # A strong wide-angle: barrel −6.8 %, the centre 2.5 % off.
        "brown-wide": Lens(
            "brown", (-0.08, 0.014, -0.002), diag, (4e-4, -3e-4), (0.025 * w, 0.02 * h)
        ),
        # lensfun poly3, barrel −2.6 %.
        "poly3-barrel": Lens("poly3", (-0.008,), short, center_mm=(-0.012 * w, -0.01 * h)),
        # lensfun poly5, pincushion +1.5 %.
        "poly5-pincushion": Lens("poly5", (0.006, -0.0004), short, center_mm=(0.01 * w, 0.0)),
        # lensfun ptlens, a wavy ("moustache") barrel: +0.15 % at r = 0.3, −1.7 % at the corner.
        "ptlens-moustache": Lens(
            "ptlens", (0.004, -0.018, 0.01), short, center_mm=(0.008 * w, 0.012 * h)
        ),
    }
    if name not in presets:
        raise ParameterError(f"unknown lens preset {name!r}; known: {', '.join(presets)}", "lens")
    return presets[name]


#: Names of the lens presets of :func:`lens_preset`.
LENS_PRESETS = (
    "brown-barrel",
    "brown-pincushion",
    "brown-mild",
    "brown-wide",
    "poly3-barrel",
    "poly5-pincushion",
    "ptlens-moustache",
)


def camera_plate(rows: int, cols: int, frame_mm: tuple[float, float] = FRAME_MM) -> Plate:
    """A plate of rows × cols nodes whose corner nodes are the corners of the frame
    (cols along the frame's width x, rows along its height y)."""
    return Plate(rows, cols, frame_mm[0] / (cols - 1), frame_mm[1] / (rows - 1))


def _film_scanner_ripples(step: float) -> tuple[Ripple, ...]:
    return (
        Ripple((2.0, 1.5), 2.5 * step, angle_rad=0.3, phase_rad=0.4),
        Ripple((-1.0, 2.0), 3.5 * step, angle_rad=2.0, phase_rad=1.1),
    )


@dataclass(frozen=True)
class SimulatedDevice:
    """Distortion parameters of a simulated 2-D measuring device.

    The defaults describe a film scanner reading in 1 µm counts, sized for
    :data:`REFERENCE_PLATE`; the presets (:meth:`film_scanner`, :meth:`measuring_table`,
    :meth:`camera`, :meth:`with_ripple`) rescale the plate-dependent lengths to a given plate;
    :meth:`camera_lens` is a camera in pixels behind a :class:`Lens`.

    Parameters
    ----------
    scale
        Device units per mm (1000 for µm counts, 1.0 for a device reporting mm).
    offset
        (u0, v0), device coordinates of the plate centre before distortion, device units.
    rotation
        Rotation of the device axes against the plate, rad.
    anisotropy
        Relative scale difference of x against y: x is scaled by 1 + a/2, y by 1 − a/2.
    shear
        Non-orthogonality of the axes (u picks up ``shear · y``), dimensionless.
    k1_um, k2_um
        Radial distortion, µm of radial displacement at ``field_radius_mm`` from the ρ² and ρ⁴
        terms; positive is pincushion, negative barrel.
    p1_um, p2_um
        Decentering (tangential) distortion coefficients, µm at ``field_radius_mm``.
    ripples
        Sinusoidal (non-polynomial) displacement components.
    bumps
        Gaussian (non-polynomial) displacement components.
    field_radius_mm
        Reference radius R of the radial and tangential terms, mm.
    lens
        A camera lens whose displacement adds to the others (None: no lens).
    """

    scale: float = 1000.0
    offset: tuple[float, float] = (100_000.0, 100_000.0)
    rotation: float = 1.5e-3
    anisotropy: float = 4e-4
    shear: float = 2e-4
    k1_um: float = 50.0
    k2_um: float = -8.0
    p1_um: float = 4.0
    p2_um: float = -3.0
    ripples: tuple[Ripple, ...] = field(default_factory=lambda: _film_scanner_ripples(_REF_STEP))
    bumps: tuple[Bump, ...] = ()
    field_radius_mm: float = _REF_RADIUS
    lens: Lens | None = None

    def __post_init__(self) -> None:
        _check_positive("scale", self.scale)
        _check_pair("offset", self.offset)
        object.__setattr__(self, "offset", _pair(self.offset))
        for name in ("rotation", "anisotropy", "shear", "k1_um", "k2_um", "p1_um", "p2_um"):
            _check_finite(name, getattr(self, name))
        if not abs(self.anisotropy) < 1.0:
            raise ParameterError(
                f"SimulatedDevice: anisotropy must lie in (-1, 1), got {self.anisotropy!r}",
                "anisotropy",
            )
        _check_positive("field_radius_mm", self.field_radius_mm)
        object.__setattr__(self, "ripples", tuple(self.ripples))
        object.__setattr__(self, "bumps", tuple(self.bumps))
        for r in self.ripples:
            if not isinstance(r, Ripple):
                raise ParameterError(
                    f"SimulatedDevice: ripples must be Ripple, got {r!r}", "ripples"
                )
        for b in self.bumps:
            if not isinstance(b, Bump):
                raise ParameterError(f"SimulatedDevice: bumps must be Bump, got {b!r}", "bumps")
        if self.lens is not None and not isinstance(self.lens, Lens):
            raise ParameterError(
                f"SimulatedDevice: lens must be a Lens or None, got {self.lens!r}", "lens"
            )

    # ---------------------------------------------------------------- presets

    @classmethod
    def film_scanner(cls, plate: Plate | None = None) -> SimulatedDevice:
        """A film scanner: µm counts, 50 µm pincushion at the plate corner, µm-level ripples."""
        if plate is None:
            return cls()
        return cls(
            field_radius_mm=_corner_radius(plate), ripples=_film_scanner_ripples(_mean_step(plate))
        )

    @classmethod
    def measuring_table(cls, plate: Plate | None = None) -> SimulatedDevice:
        """A measuring table reporting mm: nearly affine (sub-µm non-affine terms)."""
        plate = plate or REFERENCE_PLATE
        step = _mean_step(plate)
        return cls(
            scale=1.0,
            offset=(250.0, 180.0),
            rotation=4e-4,
            anisotropy=3e-5,
            shear=1e-5,
            k1_um=0.5,
            k2_um=0.0,
            p1_um=0.0,
            p2_um=0.0,
            # A lead-screw periodic error along x.
            ripples=(Ripple((0.3, 0.0), 3.0 * step),),
            field_radius_mm=_corner_radius(plate),
        )

    @classmethod
    def camera(cls, plate: Plate | None = None) -> SimulatedDevice:
        """A camera in pixels (5 µm on the plate): strong barrel, 2.5 % of R at the corner."""
        plate = plate or REFERENCE_PLATE
        radius_um = _corner_radius(plate) / UM
        return cls(
            scale=200.0,
            offset=(2048.0, 1536.0),
            rotation=8e-3,
            anisotropy=1e-3,
            shear=0.0,
            k1_um=-0.025 * radius_um,
            k2_um=0.004 * radius_um,
            p1_um=2e-4 * radius_um,
            p2_um=-1.5e-4 * radius_um,
            ripples=(),
            field_radius_mm=_corner_radius(plate),
        )

    @classmethod
    def with_ripple(cls, plate: Plate | None = None) -> SimulatedDevice:
        """A film scanner with a strong non-polynomial component (ripples and a bump, ~10 µm)."""
        plate = plate or REFERENCE_PLATE
        step = _mean_step(plate)
        _, x1, _, y1 = plate.extent
        return cls(
            ripples=(
                Ripple((6.0, 4.0), 2.0 * step, angle_rad=0.5, phase_rad=0.2),
                Ripple((-3.0, 5.0), 3.0 * step, angle_rad=1.9, phase_rad=2.3),
            ),
            bumps=(Bump((8.0, -5.0), (0.3 * x1, -0.2 * y1), 1.5 * step),),
            field_radius_mm=_corner_radius(plate),
        )

    @classmethod
    def camera_lens(
        cls,
        lens: Lens | str = "brown-barrel",
        plate: Plate | None = None,
        *,
        pixel_um: float = 4.0,
        rotation: float = 3e-3,
        anisotropy: float = 2e-4,
        offset_px: tuple[float, float] | None = None,
    ) -> SimulatedDevice:
        """A camera reading in pixels through ``lens`` (a :class:`Lens` or a preset name).

        The reading is ``offset + (1000/pixel_um)·A·(xy + Δ_lens(xy))``: the affine part
        maps the distorted plate position to pixels of ``pixel_um`` µm, with a small rotation
        and pixel anisotropy; no other distortion. A preset lens is made for the plate's
        frame (its extent; 36 × 24 mm without a plate). ``offset_px`` defaults to the centre
        of a sensor covering the frame, plus a few pixels.
        """
        _check_positive("pixel_um", pixel_um)
        if plate is None:
            frame = FRAME_MM
        else:
            x0, x1, y0, y1 = plate.extent
            frame = (float(x1 - x0), float(y1 - y0))
        if isinstance(lens, str):
            lens = lens_preset(lens, frame)
        scale = 1000.0 / float(pixel_um)
        if offset_px is None:
            offset_px = (scale * frame[0] / 2 + 3.4, scale * frame[1] / 2 - 2.1)
        return cls(
            scale=scale,
            offset=offset_px,
            rotation=rotation,
            anisotropy=anisotropy,
            shear=0.0,
            k1_um=0.0,
            k2_um=0.0,
            p1_um=0.0,
            p2_um=0.0,
            ripples=(),
            bumps=(),
            field_radius_mm=_half_diagonal(frame),
            lens=lens,
        )

    def replace(self, **changes: Any) -> SimulatedDevice:
        """A copy with some parameters changed."""
        return dataclasses.replace(self, **changes)

    # ---------------------------------------------------------------- the map

    @property
    def linear(self) -> FloatArray:
        """(2, 2) the affine matrix scale·A, device units per mm."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        rot = np.array([[c, -s], [s, c]])
        aniso = np.array(
            [[1.0 + self.anisotropy / 2, self.shear], [0.0, 1.0 - self.anisotropy / 2]]
        )
        return float(self.scale) * (rot @ aniso)

    def affine(self, xy: ArrayLike) -> FloatArray:
        """(..., 2) the affine part of the map, ``offset + scale·A·xy``, device units."""
        p = _as_points(xy)
        return np.asarray(self.offset, dtype=np.float64) + p @ self.linear.T

    def displacement(self, xy: ArrayLike) -> FloatArray:
        """(..., 2) non-affine displacement Δ(xy) on the plate, mm.

        Parameters
        ----------
        xy
            (..., 2) true plate positions, mm.
        """
        p = _as_points(xy)
        R = float(self.field_radius_mm)
        xi, eta = p[..., 0] / R, p[..., 1] / R
        rho2 = xi * xi + eta * eta
        radial = self.k1_um * rho2 + self.k2_um * rho2 * rho2
        dx = xi * radial + 2 * self.p1_um * xi * eta + self.p2_um * (rho2 + 2 * xi * xi)
        dy = eta * radial + self.p1_um * (rho2 + 2 * eta * eta) + 2 * self.p2_um * xi * eta
        for r in self.ripples:
            phase = self._ripple_phase(r, p)
            dx = dx + r.amplitude_um[0] * np.sin(phase)
            dy = dy + r.amplitude_um[1] * np.sin(phase)
        for b in self.bumps:
            g = self._bump_gauss(b, p)
            dx = dx + b.amplitude_um[0] * g
            dy = dy + b.amplitude_um[1] * g
        d = np.stack([dx, dy], axis=-1) * UM
        if self.lens is not None:
            d = d + self.lens.displacement(p)
        return d

    def distort(self, xy: ArrayLike) -> FloatArray:
        """Map true plate positions to device coordinates.

        Parameters
        ----------
        xy
            (N, 2) (or any (..., 2)) true plate positions, mm.

        Returns
        -------
        (..., 2) float64
            Device coordinates (u, v), device units, noise-free.
        """
        p = _as_points(xy)
        return self.affine(p + self.displacement(p))

    def displacement_jacobian(self, xy: ArrayLike) -> FloatArray:
        """(..., 2, 2) ∂Δ/∂xy, dimensionless (mm per mm); [..., a, b] = ∂Δ_a/∂xy_b."""
        p = _as_points(xy)
        R = float(self.field_radius_mm)
        xi, eta = p[..., 0] / R, p[..., 1] / R
        rho2 = xi * xi + eta * eta
        g = self.k1_um * rho2 + self.k2_um * rho2 * rho2
        g2 = 2.0 * (self.k1_um + 2.0 * self.k2_um * rho2)  # 2 g'(ρ²)
        p1, p2 = self.p1_um, self.p2_um
        # Derivatives with respect to ξ = xy/R, in µm; divided by R below.
        j00 = g + g2 * xi * xi + 2 * p1 * eta + 6 * p2 * xi
        j01 = g2 * xi * eta + 2 * p1 * xi + 2 * p2 * eta
        j10 = g2 * xi * eta + 2 * p1 * xi + 2 * p2 * eta
        j11 = g + g2 * eta * eta + 6 * p1 * eta + 2 * p2 * xi
        J = np.stack([np.stack([j00, j01], -1), np.stack([j10, j11], -1)], -2) / R
        for r in self.ripples:
            direction = np.array([math.cos(r.angle_rad), math.sin(r.angle_rad)])
            k = 2 * np.pi / r.wavelength_mm * direction
            cos = np.cos(self._ripple_phase(r, p))
            J = J + cos[..., None, None] * np.outer(r.amplitude_um, k)
        for b in self.bumps:
            d = p - np.asarray(b.center_mm)
            grad = -d / b.sigma_mm**2 * self._bump_gauss(b, p)[..., None]
            J = J + np.asarray(b.amplitude_um)[:, None] * grad[..., None, :]
        J = J * UM
        if self.lens is not None:
            J = J + self.lens.displacement_jacobian(p)
        return J

    def distort_jacobian(self, xy: ArrayLike) -> FloatArray:
        """(..., 2, 2) ∂uv/∂xy, device units per mm; [..., a, b] = ∂uv_a/∂xy_b."""
        p = _as_points(xy)
        return self.linear @ (np.eye(2) + self.displacement_jacobian(p))

    def undistort(self, uv: ArrayLike, tol_mm: float = 1e-12, max_iter: int = 50) -> FloatArray:
        """Invert :meth:`distort` by Newton's method: device coordinates → true plate positions.

        Parameters
        ----------
        uv
            (..., 2) device coordinates, device units.
        tol_mm
            Convergence tolerance on the step, mm.
        max_iter
            Iteration bound.

        Returns
        -------
        (..., 2) float64
            Plate positions, mm.
        """
        target = _as_points(uv)
        lin_inv = np.linalg.inv(self.linear)
        # The affine inverse is within Δ (µm to a few % of the field) of the answer: Newton
        # converges in a few steps.
        xy = (target - np.asarray(self.offset)) @ lin_inv.T
        for _ in range(max_iter):
            residual = self.distort(xy) - target
            step = np.linalg.solve(self.distort_jacobian(xy), residual[..., None])[..., 0]
            xy = xy - step
            if np.all(np.abs(step) <= tol_mm * (1.0 + np.abs(xy))):
                return xy
        raise EstimationError(
            f"SimulatedDevice.undistort: Newton did not converge in {max_iter} iterations"
        )

    @staticmethod
    def _ripple_phase(r: Ripple, p: FloatArray) -> FloatArray:
        along = p[..., 0] * math.cos(r.angle_rad) + p[..., 1] * math.sin(r.angle_rad)
        return 2 * np.pi * along / r.wavelength_mm + r.phase_rad

    @staticmethod
    def _bump_gauss(b: Bump, p: FloatArray) -> FloatArray:
        d2 = (p[..., 0] - b.center_mm[0]) ** 2 + (p[..., 1] - b.center_mm[1]) ** 2
        return np.exp(-d2 / (2 * b.sigma_mm**2))


@dataclass(frozen=True, eq=False)
class SimulatedPlate:
    """A simulated measurement with the truth behind it; arrays are read-only.

    Attributes
    ----------
    measurement
        The measurement as the service would receive it (NaN where missing).
    true_uv
        (rows, cols, 2) noise-free, drift-free, outlier-free device coordinates of every node
        (also the missing ones), device units. With a centred drift the mean over repetitions
        estimates exactly this.
    device
        The device that measured (plate-dependent lengths resolved).
    missing
        (rows, cols) bool, True where the node has no measured repetition.
    outlier_nodes
        (K, 2) int64 (row, col) of the damaged crosses.
    outlier_offsets
        (K, 2) float64 their error in every repetition, device units (norm ``outlier_um``).
    """

    measurement: Measurement
    true_uv: FloatArray
    device: SimulatedDevice
    missing: BoolArray
    outlier_nodes: IntArray
    outlier_offsets: FloatArray

    @property
    def plate(self) -> Plate:
        return self.measurement.plate

    @property
    def true_xy(self) -> FloatArray:
        """(rows, cols, 2) the ideal (true) node positions, mm."""
        return self.plate.ideal_nodes()


def simulate_plate(
    plate: Plate,
    device: SimulatedDevice | None = None,
    repetitions: int = 5,
    noise_um: float = 1.0,
    drift_um_per_rep: float = 0.0,
    missing_fraction: float = 0.0,
    missing_corner: bool = False,
    outliers: int = 0,
    outlier_um: float = 30.0,
    seed: int = 0,
    *,
    drift_scale_ppm_per_rep: float = 0.0,
    dropout_fraction: float = 0.0,
) -> SimulatedPlate:
    """Simulate ``repetitions`` measurements of ``plate`` by ``device``.

    Parameters
    ----------
    plate
        The reference plate.
    device
        The device; by default ``SimulatedDevice.film_scanner(plate)``.
    repetitions
        ℓ ≥ 1.
    noise_um
        Standard deviation of the measurement noise, µm on the plate, per coordinate,
        independent per repetition (σ·scale/1000 device units).
    drift_um_per_rep
        Shift of both u and v per repetition, µm. The drift is centred on the middle
        repetition, so that the mean over repetitions is unbiased: repetition j is shifted by
        ``(j − (ℓ−1)/2) · drift_um_per_rep``.
    missing_fraction
        Fraction of the nodes (of all rows·cols) left unmeasured, chosen at random, in [0, 1).
    missing_corner
        Also leave out a triangular corner (the +x, +y corner, about min(rows, cols)/4 nodes
        along each edge), as when the plate overhangs the device's field.
    outliers
        Number of damaged crosses among the measured nodes.
    outlier_um
        Error of a damaged cross, µm, in a random direction, the same in every repetition.
    seed
        Seed of ``np.random.default_rng``; equal arguments give identical results.
    drift_scale_ppm_per_rep
        Scale creeping about the device image of the plate centre, ppm per repetition, centred
        like the shift.
    dropout_fraction
        Probability that a single (repetition, node) reading is lost (a cross not found once).

    Returns
    -------
    SimulatedPlate
    """
    device = SimulatedDevice.film_scanner(plate) if device is None else device
    if (
        isinstance(repetitions, bool)
        or not isinstance(repetitions, int | np.integer)
        or repetitions < 1
    ):
        raise ParameterError(
            f"simulate_plate: repetitions must be an integer ≥ 1, got {repetitions!r}",
            "repetitions",
        )
    if isinstance(outliers, bool) or not isinstance(outliers, int | np.integer) or outliers < 0:
        raise ParameterError(
            f"simulate_plate: outliers must be an integer ≥ 0, got {outliers!r}", "outliers"
        )
    for name, value in (("noise_um", noise_um), ("outlier_um", outlier_um)):
        _check_finite(name, value)
        if value < 0:
            raise ParameterError(f"simulate_plate: {name} must be ≥ 0, got {value!r}", name)
    _check_finite("drift_um_per_rep", drift_um_per_rep)
    _check_finite("drift_scale_ppm_per_rep", drift_scale_ppm_per_rep)
    for name, value in (
        ("missing_fraction", missing_fraction),
        ("dropout_fraction", dropout_fraction),
    ):
        _check_finite(name, value)
        if not 0.0 <= value < 1.0:
            raise ParameterError(f"simulate_plate: {name} must lie in [0, 1), got {value!r}", name)

    rows, cols, ell = plate.rows, plate.cols, int(repetitions)
    # Independent streams per effect: the missing pattern does not depend on the noise level,
    # the noise not on the number of outliers, and so on.
    rng_missing, rng_outlier, rng_noise, rng_dropout = np.random.default_rng(seed).spawn(4)
    units_per_um = float(device.scale) * UM

    true_uv = device.distort(plate.ideal_nodes())

    missing = np.zeros((rows, cols), dtype=bool)
    if missing_corner:
        size = max(2, min(rows, cols) // 4)
        i, j = np.indices((rows, cols))
        missing |= (rows - 1 - i) + (cols - 1 - j) < size
    n_random = round(float(missing_fraction) * rows * cols)
    free = np.flatnonzero(~missing.ravel())
    if n_random >= free.size:
        raise ParameterError(
            f"simulate_plate: missing_fraction {missing_fraction!r} leaves no node measured",
            "missing_fraction",
        )
    if n_random:
        missing.ravel()[rng_missing.choice(free, size=n_random, replace=False)] = True

    measured = np.flatnonzero(~missing.ravel())
    if outliers > measured.size:
        raise ParameterError(
            f"simulate_plate: {outliers} outliers requested but only {measured.size} nodes "
            "are measured",
            "outliers",
        )
    flat = np.sort(rng_outlier.choice(measured, size=int(outliers), replace=False))
    outlier_nodes = np.stack(np.unravel_index(flat, (rows, cols)), axis=-1).astype(np.int64)
    angle = rng_outlier.uniform(0.0, 2 * np.pi, size=flat.size)
    outlier_offsets = outlier_um * units_per_um * np.stack([np.cos(angle), np.sin(angle)], -1)

    t = np.arange(ell) - (ell - 1) / 2.0  # centred repetition index
    centre = device.distort(np.zeros(2))
    samples = np.broadcast_to(true_uv, (ell, rows, cols, 2)).copy()
    samples[:, outlier_nodes[:, 0], outlier_nodes[:, 1]] += outlier_offsets
    samples += (drift_scale_ppm_per_rep * 1e-6 * t)[:, None, None, None] * (samples - centre)
    samples += (drift_um_per_rep * units_per_um * t)[:, None, None, None]
    samples += rng_noise.normal(0.0, noise_um * units_per_um, size=samples.shape)
    samples[:, missing] = np.nan
    if dropout_fraction > 0:
        samples[rng_dropout.random((ell, rows, cols)) < dropout_fraction] = np.nan

    measurement = Measurement(plate, samples)
    lost = ~measurement.valid
    for arr in (true_uv, lost, outlier_nodes, outlier_offsets):
        arr.setflags(write=False)
    return SimulatedPlate(
        measurement=measurement,
        true_uv=true_uv,
        device=device,
        missing=lost,
        outlier_nodes=outlier_nodes,
        outlier_offsets=outlier_offsets,
    )


def _as_points(xy: ArrayLike) -> FloatArray:
    p = np.asarray(xy, dtype=np.float64)
    if p.ndim < 1 or p.shape[-1] != 2:
        raise ParameterError(f"points must have shape (..., 2), got {p.shape}", "points")
    return p


def _check_finite(name: str, value: object) -> None:
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float | np.integer | np.floating)
        or not math.isfinite(value)
    ):
        raise ParameterError(f"{name} must be a finite number, got {value!r}", name)


def _check_positive(name: str, value: object) -> None:
    _check_finite(name, value)
    if value <= 0:  # type: ignore[operator]
        raise ParameterError(f"{name} must be positive, got {value!r}", name)


def _check_pair(name: str, value: object) -> None:
    if not isinstance(value, tuple | list) or len(value) != 2:
        raise ParameterError(f"{name} must be a pair of numbers, got {value!r}", name)
    for v in value:
        _check_finite(name, v)


def _pair(value: Any) -> tuple[float, float]:
    # Tuples of floats keep the frozen dataclasses hashable and comparable.
    return (float(value[0]), float(value[1]))
