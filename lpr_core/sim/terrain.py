"""Rolling ground: a gentle incline plus a few long waves, so streets climb and dip by a few metres (grades up to
~7%); and banks: the lots beside a street rise above or sink below its sidewalk by up to a metre and a half."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CURB_HEIGHT_M = 0.15  # sidewalks and lots stand this much above the road


@dataclass(frozen=True)
class Terrain:
    """z = incline . (x, y) + sum_k amplitude_k sin(wavevector_k . (x, y) + phase_k)."""

    incline: np.ndarray  # (2,) metres per metre
    amplitudes: np.ndarray  # (K,)
    wavevectors: np.ndarray  # (K, 2) radians per metre
    phases: np.ndarray  # (K,)

    @classmethod
    def random(cls, rng: np.random.Generator) -> Terrain:
        heading = rng.uniform(0, 2 * np.pi)
        incline = rng.uniform(0.0, 0.03) * np.array([np.cos(heading), np.sin(heading)])
        wavelengths = rng.uniform(200.0, 700.0, size=3)
        directions = rng.uniform(0, 2 * np.pi, size=3)
        wavevectors = (2 * np.pi / wavelengths)[:, None] * np.column_stack([np.cos(directions), np.sin(directions)])
        amplitudes = rng.uniform(0.3, 1.0, size=3) * wavelengths * 0.04 / (2 * np.pi)  # each wave's steepest grade <= 4%
        return cls(incline, amplitudes, wavevectors, rng.uniform(0, 2 * np.pi, size=3))

    def height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        z = self.incline[0] * x + self.incline[1] * y
        for a, k, p in zip(self.amplitudes, self.wavevectors, self.phases, strict=True):
            z = z + a * np.sin(k[0] * x + k[1] * y + p)
        return z

    def gradient(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy): the vehicle pitches and rolls with it."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        gx = np.full_like(x, self.incline[0])
        gy = np.full_like(y, self.incline[1])
        for a, k, p in zip(self.amplitudes, self.wavevectors, self.phases, strict=True):
            c = a * np.cos(k[0] * x + k[1] * y + p)
            gx, gy = gx + c * k[0], gy + c * k[1]
        return gx, gy


BANK_RAMP_M = 5.0  # a lot's bank rises (or falls) over this distance beyond the back of the sidewalk


@dataclass(frozen=True)
class Banks:
    """The height of the lots relative to the sidewalk, a smooth field: sum_k a_k sin(k . xy + phase_k), applied
    in full BANK_RAMP_M beyond the sidewalk (a grass bank, or a lot sunk below the street)."""

    amplitudes: np.ndarray
    wavevectors: np.ndarray
    phases: np.ndarray

    @classmethod
    def random(cls, rng: np.random.Generator, max_height_m: float = 1.5) -> Banks:
        wavelengths = rng.uniform(60.0, 200.0, size=3)
        directions = rng.uniform(0, 2 * np.pi, size=3)
        wavevectors = (2 * np.pi / wavelengths)[:, None] * np.column_stack([np.cos(directions), np.sin(directions)])
        return cls(rng.uniform(0.2, 1.0, size=3) * max_height_m / 2, wavevectors, rng.uniform(0, 2 * np.pi, size=3))

    def height(self, xy: np.ndarray, beyond_sidewalk_m: np.ndarray) -> np.ndarray:
        """Bank height at N x 2 points lying beyond_sidewalk_m past the back of their sidewalk (0 on the sidewalk)."""
        xy = np.atleast_2d(xy)
        z = np.zeros(len(xy))
        for a, k, p in zip(self.amplitudes, self.wavevectors, self.phases, strict=True):
            z = z + a * np.sin(xy @ k + p)
        t = np.clip(np.asarray(beyond_sidewalk_m) / BANK_RAMP_M, 0.0, 1.0)
        return z * t * t * (3 - 2 * t)
