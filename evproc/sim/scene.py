"""Procedural warehouse aisle along +y and moving balls, seeded (SPEC §7).

World W: z up, the aisle runs along +y. Geometry (all axis-aligned, so rays are intersected
analytically): floor z = 0, ceiling z = `ceiling_height_m`, shelf back panels at x = ±`half_width_m`,
box fronts at x = ±(`half_width_m` − `shelf_depth_m`) on a regular grid of bays (y) and levels (z)
with some empty slots, end wall at y = `end_y_m`, back wall at y = `start_y_m`.
Appearance: albedo textures baked once on a 1 cm grid in surface coordinates, band-limited (value
noise and blurred shapes) with a Gaussian mip pyramid so that renders sample them without aliasing;
illumination is a function of y (overhead lamps, some off: bright and shaded zones), optionally
flickering. Everything repeats along y with period `period_m`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

TEXEL_M = 0.01
MIP_LEVELS = 7
"""Mip levels 0..6: texels of 1 cm to 64 cm."""


@dataclass(frozen=True)
class AisleGeometry:
    """Dimensions of the aisle in metres (world frame)."""

    half_width_m: float = 1.6
    """x of the shelf back panels (±)."""
    shelf_depth_m: float = 0.45
    """Depth of the boxes: their fronts are at x = ±(half_width_m − shelf_depth_m)."""
    ceiling_height_m: float = 4.5
    start_y_m: float = -6.0
    """Back wall behind the start."""
    end_y_m: float = 40.0
    """End wall."""
    bay_pitch_m: float = 1.28
    box_width_m: float = 0.96
    level_pitch_m: float = 0.9
    box_height_m: float = 0.66
    first_level_m: float = 0.12
    """z of the bottom of the lowest boxes."""
    levels: int = 4
    period_m: float = 20.48
    """Textures, box slots and lamps repeat along y with this period (a multiple of bay_pitch_m)."""
    lamp_spacing_m: float = 4.096


@dataclass
class MipTexture:
    """A texture of albedo in [0, 1] with its Gaussian pyramid; texel (0, 0) covers [0, 1 cm)²."""

    levels: list[np.ndarray]

    @property
    def shape(self) -> tuple[int, int]:
        return self.levels[0].shape  # type: ignore[return-value]

    @property
    def size_m(self) -> tuple[float, float]:
        """(u, v) extent in metres of one period of the texture."""
        return self.shape[1] * TEXEL_M, self.shape[0] * TEXEL_M


@dataclass(frozen=True)
class Ball:
    """A textured sphere: at rest at `p_launch_m` until `t_launch_s`, then on a straight line.

    `id` is the ground-truth marker id and the events' label. Pattern: `n_sectors` coloured
    sectors and a band, spinning at `spin_rad_s` about `spin_axis`.
    """

    id: int
    radius_m: float
    p_launch_m: np.ndarray
    v_m_s: np.ndarray
    t_launch_s: float = 0.0
    albedo: tuple[float, float] = (0.85, 0.25)
    n_sectors: int = 3
    spin_rad_s: float = 6.0
    spin_axis: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))

    def position(self, t_s: float) -> np.ndarray:
        return self.p_launch_m + self.v_m_s * max(0.0, t_s - self.t_launch_s)

    def velocity(self, t_s: float) -> np.ndarray:
        return self.v_m_s.copy() if t_s >= self.t_launch_s else np.zeros(3)

    def R_world_ball(self, t_s: float) -> np.ndarray:
        """Orientation of the pattern (spin about `spin_axis` from launch)."""
        a = self.spin_rad_s * max(0.0, t_s - self.t_launch_s)
        k = self.spin_axis / np.linalg.norm(self.spin_axis)
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


@dataclass
class Scene:
    """The static aisle (geometry, textures, slots, lighting) and the balls."""

    geometry: AisleGeometry
    box_present: np.ndarray  # bool (2 sides, bays per period, levels); side 0: x < 0, side 1: x > 0
    floor: MipTexture  # u = y, v = x + half_width
    ceiling: MipTexture  # u = y, v = x + half_width
    box_front: tuple[MipTexture, MipTexture]  # per side: u = y, v = z
    back_panel: tuple[MipTexture, MipTexture]  # per side: u = y, v = z
    end_wall: MipTexture  # u = x + half_width, v = z
    start_wall: MipTexture
    illum_y_m: np.ndarray  # sample positions over one period
    illum: np.ndarray  # illumination factor at illum_y_m
    lamp_y_m: np.ndarray  # lamp centres over one period
    lamp_on: np.ndarray  # bool per lamp
    balls: list[Ball] = field(default_factory=list)
    flicker_hz: float = 100.0
    flicker_amplitude: float = 0.0
    """Relative amplitude of the lamps' intensity modulation (0 = no flicker)."""

    def illumination(self, y_m: np.ndarray, t_s: float) -> np.ndarray:
        """Illumination factor (dimensionless, ~0.2–1.2) at positions `y_m` at time `t_s`."""
        step = np.float32(self.illum_y_m[1] - self.illum_y_m[0])
        n = self.illum.shape[0] - 1  # samples over one period (the last equals the first)
        a = y_m.astype(np.float32) / step
        a -= np.floor(a / np.float32(n)) * np.float32(n)
        i0 = np.minimum(a.astype(np.intp), n - 1)
        frac = a - i0
        lut = self.illum
        out = lut.take(i0) * (np.float32(1) - frac) + lut.take(i0 + 1) * frac
        if self.flicker_amplitude:
            out *= np.float32(1.0 + self.flicker_amplitude * np.sin(2 * np.pi * self.flicker_hz * t_s))
        return out


# ----------------------------------------------------------------------------- texture baking
def _noise(rng: np.random.Generator, shape: tuple[int, int], cell_texels: float) -> np.ndarray:
    """Smooth value noise (zero mean, ~unit std) with feature size `cell_texels`, periodic-ish."""
    import cv2

    gh = max(2, int(round(shape[0] / cell_texels)))
    gw = max(2, int(round(shape[1] / cell_texels)))
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    grid = np.concatenate([grid, grid[:1]], axis=0)
    grid = np.concatenate([grid, grid[:, :1]], axis=1)
    big = cv2.resize(grid, (int(round((gw + 1) * shape[1] / gw)), int(round((gh + 1) * shape[0] / gh))),
                     interpolation=cv2.INTER_CUBIC)
    return big[: shape[0], : shape[1]]


def _fbm(rng: np.random.Generator, shape: tuple[int, int], cells_m: tuple[float, ...], amps: tuple[float, ...]) -> np.ndarray:
    out = np.zeros(shape, np.float32)
    for cell, amp in zip(cells_m, amps):
        out += amp * _noise(rng, shape, cell / TEXEL_M)
    return out


def _rect(img: np.ndarray, u0: float, v0: float, u1: float, v1: float, value: float) -> None:
    """Fill [u0, u1) × [v0, v1) (metres; u columns, v rows) with `value`."""
    c0, c1 = int(round(u0 / TEXEL_M)), int(round(u1 / TEXEL_M))
    r0, r1 = int(round(v0 / TEXEL_M)), int(round(v1 / TEXEL_M))
    img[max(r0, 0): max(r1, 0), max(c0, 0): max(c1, 0)] = value


def _mip(img: np.ndarray, soften_texels: float = 1.0) -> MipTexture:
    """Soften edges a little (anti-aliasing of the drawn shapes) and build the Gaussian pyramid."""
    import cv2

    base = np.clip(img, 0.02, 1.0).astype(np.float32)
    if soften_texels > 0:
        base = cv2.GaussianBlur(base, (0, 0), soften_texels, borderType=cv2.BORDER_REFLECT)
    levels = [base]
    for _ in range(MIP_LEVELS - 1):
        levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_REFLECT))
    return MipTexture(levels)


def _shape(u_m: float, v_m: float) -> tuple[int, int]:
    """Texture shape (rows = v, columns = u) rounded to a multiple of 2**(MIP_LEVELS-1) texels."""
    m = 2 ** (MIP_LEVELS - 1)
    return m * max(1, int(round(v_m / TEXEL_M / m))), m * max(1, int(round(u_m / TEXEL_M / m)))


def build_scene(geometry: AisleGeometry, seed: int, balls: list[Ball] | None = None,
                flicker_hz: float = 100.0, flicker_amplitude: float = 0.0) -> Scene:
    """Bake the aisle for `seed` (same seed → same scene)."""
    g = geometry
    rng = np.random.default_rng([seed, 0x5CE4E])
    n_bays = int(round(g.period_m / g.bay_pitch_m))
    width = 2 * g.half_width_m
    gap_y = (g.bay_pitch_m - g.box_width_m) / 2

    # floor: concrete with stains, lane lines along y, expansion joints across
    floor = 0.5 + _fbm(rng, _shape(g.period_m, width), (1.5, 0.4, 0.08), (0.06, 0.05, 0.03))
    lane = g.half_width_m - g.shelf_depth_m - 0.2
    for xl in (-lane, lane):
        _rect(floor, 0, xl + g.half_width_m - 0.05, g.period_m, xl + g.half_width_m + 0.05, 0.85)
    for k in range(int(g.period_m / 2.56)):
        _rect(floor, k * 2.56, 0, k * 2.56 + 0.02, width, 0.3)

    # ceiling: dark with lamps (emissive, bright)
    n_lamps = int(round(g.period_m / g.lamp_spacing_m))
    lamp_y = (np.arange(n_lamps) + 0.5) * g.lamp_spacing_m
    lamp_on = rng.random(n_lamps) > 0.3
    lamp_on[0] = True
    ceiling = 0.18 + _fbm(rng, _shape(g.period_m, width), (0.8, 0.1), (0.03, 0.02))
    for y, on in zip(lamp_y, lamp_on):
        _rect(ceiling, y - 0.6, g.half_width_m - 0.12, y + 0.6, g.half_width_m + 0.12, 1.0 if on else 0.35)

    # illumination along y: ambient + lamps that are on (bright zones under them, shade between)
    ys = np.linspace(0.0, g.period_m, int(round(g.period_m / 0.02)) + 1)
    illum = np.full(ys.shape, 0.22)
    for y, on in zip(lamp_y, lamp_on):
        if on:
            b = rng.uniform(0.6, 1.0)
            for shift in (-g.period_m, 0.0, g.period_m):
                illum += b * (1.0 + ((ys - y - shift) / 1.6) ** 2) ** -1.5

    present = rng.random((2, n_bays, g.levels)) > 0.15
    fronts, backs = [], []
    for _side in range(2):
        h = g.ceiling_height_m
        front = 0.3 + _fbm(rng, _shape(g.period_m, h), (0.5, 0.1), (0.03, 0.02))
        back = 0.2 + _fbm(rng, _shape(g.period_m, h), (0.6, 0.15), (0.03, 0.02))
        for b in range(n_bays):
            y0 = b * g.bay_pitch_m + gap_y
            _rect(back, b * g.bay_pitch_m - 0.05, 0, b * g.bay_pitch_m + 0.05, h, 0.55)  # uprights behind
            for lev in range(g.levels):
                z0 = g.first_level_m + lev * g.level_pitch_m
                _rect(back, b * g.bay_pitch_m, z0 - 0.1, (b + 1) * g.bay_pitch_m, z0 - 0.02, 0.6)  # beam
                base = rng.uniform(0.3, 0.75)
                _rect(front, y0, z0, y0 + g.box_width_m, z0 + g.box_height_m, base)
                _rect(front, y0, z0 + 0.3, y0 + g.box_width_m, z0 + 0.36, base * 0.6)  # tape
                lu = y0 + rng.uniform(0.05, g.box_width_m - 0.35)
                lv = z0 + rng.uniform(0.4, g.box_height_m - 0.2)
                _rect(front, lu, lv, lu + 0.28, lv + 0.16, 0.92)  # label
                for s in range(rng.integers(3, 7)):  # printed bars
                    bu = lu + 0.03 + s * 0.035
                    _rect(front, bu, lv + 0.03, bu + 0.015, lv + 0.11, 0.15)
        fronts.append(_mip(front + _fbm(rng, front.shape, (0.05,), (0.02,))))
        backs.append(_mip(back))

    def wall() -> np.ndarray:
        img = 0.55 + _fbm(rng, _shape(width, g.ceiling_height_m), (0.6, 0.12), (0.05, 0.03))
        u0 = rng.uniform(0.2, 1.2)
        _rect(img, u0, 1.6, u0 + 1.5, 2.4, 0.12)  # sign
        _rect(img, u0 + 0.2, 1.8, u0 + 1.3, 1.9, 0.9)
        _rect(img, u0 + 0.2, 2.05, u0 + 0.9, 2.15, 0.9)
        _rect(img, width - 1.1, 0.0, width - 0.2, 2.1, 0.3)  # door
        return img

    return Scene(
        geometry=g, box_present=present, floor=_mip(floor), ceiling=_mip(ceiling),
        box_front=(fronts[0], fronts[1]), back_panel=(backs[0], backs[1]),
        end_wall=_mip(wall()), start_wall=_mip(wall()),
        illum_y_m=ys, illum=illum.astype(np.float32), lamp_y_m=lamp_y, lamp_on=lamp_on,
        balls=list(balls or []), flicker_hz=flicker_hz, flicker_amplitude=flicker_amplitude,
    )
