"""The radiation field the robot surveys, and the counting detector that reads it.

Field
-----
Point sources plus a uniform background. Source ``i`` at ``s_i`` (``odom``, m) with strength
``S_i`` (ambient dose-equivalent rate in uSv/h at 1 m) gives, at a point ``p``::

    H(p) = background + sum_i S_i / max(|p - s_i|^2, d_min^2)

Inverse square in free air (no attenuation, no build-up, no shielding); ``d_min``
(``min_distance_m``) stands for the finite size of source and detector and removes the
singularity at the source. The field is data (TOML, schema below); the default is
``plant_models/data/radiation_field.toml``; :func:`parse_field` builds the field from parsed TOML
and :func:`ammr.plant_models.plant.load_field` reads a user's file or the shipped one (this
module is a core: it reads no files).

Schema (``schema = "ammr-radiation-field/1"``)::

    schema = "ammr-radiation-field/1"
    name = "demo"                    # optional
    background_usv_h = 0.10          # uniform background, >= 0
    min_distance_m = 0.10            # inverse-square clamp, > 0
    [[sources]]                      # zero or more
    name = "drum A"                  # optional
    xyz_m = [1.0, 0.5, 0.2]          # position in odom
    dose_rate_at_1m_usv_h = 10.0     # strength, > 0

Detector
--------
A counting detector (scintillator or GM tube) with sensitivity ``k`` (counts/s per uSv/h). Over a
counting window ``[t0, t1]`` (``T = t1 - t0``) along the detector's path ``p(t)`` the count is::

    N ~ Poisson(k * integral_{t0}^{t1} H(p(t)) dt) = Poisson(k * mean(H) * T)

The integral is the trapezoid rule over the samples the sensor board feeds in (its sampling loop,
100 Hz by default: 50 samples per 0.5 s window). The firmware reports ``N / (k * T)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ammr.errors import ConfigError
from ammr.firmware_spec._fields import Table

__all__ = ["PointSource", "RadiationField", "DoseDetector", "parse_field", "FIELD_SCHEMA", "DEFAULT_FIELD"]

FIELD_SCHEMA = "ammr-radiation-field/1"
DEFAULT_FIELD = "radiation_field.toml"   # in ammr.plant_models's data/ folder

# Above this many expected counts numpy's Poisson sampler is out of its range; the normal
# approximation is exact to far better than a count there.
_POISSON_MAX_LAM = 1e12


@dataclass(frozen=True, slots=True)
class PointSource:
    """One isotropic point source: ``dose_rate_at_1m_usv_h`` at 1 m from ``xyz_m`` (odom)."""

    name: str
    xyz_m: tuple[float, float, float]
    dose_rate_at_1m_usv_h: float


@dataclass(frozen=True, slots=True)
class RadiationField:
    """Background plus inverse-square point sources (module docstring). ``source`` is the file."""

    background_usv_h: float
    sources: tuple[PointSource, ...] = ()
    min_distance_m: float = 0.1
    name: str = "field"
    source: str = "<code>"
    _terms: tuple[tuple[float, float, float, float], ...] = field(init=False, repr=False, compare=False)
    _d2_min: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.background_usv_h) and self.background_usv_h >= 0):
            raise ConfigError(f"background_usv_h = {self.background_usv_h!r} must be a finite number >= 0",
                              field="background_usv_h", value=self.background_usv_h)
        if not (math.isfinite(self.min_distance_m) and self.min_distance_m > 0):
            raise ConfigError(f"min_distance_m = {self.min_distance_m!r} must be a finite number > 0",
                              field="min_distance_m", value=self.min_distance_m)
        terms = tuple((float(s.xyz_m[0]), float(s.xyz_m[1]), float(s.xyz_m[2]), float(s.dose_rate_at_1m_usv_h))
                      for s in self.sources)
        object.__setattr__(self, "_terms", terms)
        object.__setattr__(self, "_d2_min", self.min_distance_m * self.min_distance_m)

    def dose_rate_usv_h(self, x_m: float, y_m: float, z_m: float) -> float:
        """The true ambient dose-equivalent rate (uSv/h) at ``(x, y, z)`` in odom."""
        total = self.background_usv_h
        d2_min = self._d2_min
        for sx, sy, sz, s in self._terms:
            dx, dy, dz = x_m - sx, y_m - sy, z_m - sz
            d2 = dx * dx + dy * dy + dz * dz
            total += s / (d2 if d2 > d2_min else d2_min)
        return total


def parse_field(data: dict, source: str) -> RadiationField:
    """A :class:`RadiationField` from parsed TOML; errors name ``source``, the key and the value."""
    top = Table(data, source)
    top.unknown_keys(["schema", "name", "background_usv_h", "min_distance_m", "sources"])
    schema = top.raw("schema")
    if schema != FIELD_SCHEMA:
        raise top.error("schema", schema, f"this version reads {FIELD_SCHEMA!r}")
    sources = []
    for i, t in enumerate(top.tables("sources") if "sources" in top else []):
        t.unknown_keys(["name", "xyz_m", "dose_rate_at_1m_usv_h"])
        sources.append(PointSource(t.str("name", f"source {i + 1}"), t.floats("xyz_m", 3),  # type: ignore[arg-type]
                                   t.float("dose_rate_at_1m_usv_h", positive=True)))
    return RadiationField(background_usv_h=top.float("background_usv_h", min=0.0), sources=tuple(sources),
                          min_distance_m=top.float("min_distance_m", positive=True), name=top.str("name", "field"),
                          source=source)


class DoseDetector:
    """A counting detector: the true rate integrated along the path, Poisson counts per window.

    ``start(t, rate)`` opens a window; ``sample(t, rate)`` adds a sample of the true rate at the
    detector (trapezoid rule); ``read(t, rate)`` closes the window at ``t``, opens the next one
    there, and returns ``(counts, window_s, mean_true_usv_h)``.
    """

    __slots__ = ("sensitivity_cps_per_usv_h", "rng", "window_start_s", "_t", "_rate", "_integral")

    def __init__(self, sensitivity_cps_per_usv_h: float, rng: np.random.Generator) -> None:
        if not (math.isfinite(sensitivity_cps_per_usv_h) and sensitivity_cps_per_usv_h > 0):
            raise ConfigError(f"sensitivity_cps_per_usv_h = {sensitivity_cps_per_usv_h!r} must be > 0",
                              field="sensitivity_cps_per_usv_h", value=sensitivity_cps_per_usv_h)
        self.sensitivity_cps_per_usv_h = sensitivity_cps_per_usv_h
        self.rng = rng
        self.start(0.0, 0.0)

    def start(self, t_s: float, rate_usv_h: float) -> None:
        self.window_start_s = t_s
        self._t = t_s
        self._rate = rate_usv_h
        self._integral = 0.0   # uSv/h * s

    def sample(self, t_s: float, rate_usv_h: float) -> None:
        dt = t_s - self._t
        if dt > 0:
            self._integral += 0.5 * (self._rate + rate_usv_h) * dt
            self._t = t_s
            self._rate = rate_usv_h

    def read(self, t_s: float, rate_usv_h: float) -> tuple[int, float, float]:
        self.sample(t_s, rate_usv_h)
        window = t_s - self.window_start_s
        lam = self.sensitivity_cps_per_usv_h * self._integral
        if lam <= _POISSON_MAX_LAM:
            counts = int(self.rng.poisson(lam))
        else:
            counts = int(round(lam + math.sqrt(lam) * float(self.rng.standard_normal())))
        mean = self._integral / window if window > 0 else rate_usv_h
        self.start(t_s, rate_usv_h)
        return counts, window, mean
