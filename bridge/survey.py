"""The radiation survey of a session log: where the dose rate was measured, an interpolated
map of it, and where the source(s) are and how strong, with uncertainties.

Readings
--------
Each ``/dose_rate`` message is one counting window of the detector (``integration_time_s``
ending when it arrived). The detector sits at robot.toml ``[sensors.dose] xyz_m`` in
``base_link``; its path during the window comes from ``/odom`` (position and yaw interpolated at
:data:`SUBSAMPLES` instants across the window). A reading is *valid* when its status is OK;
warming up, over range and fault readings are kept apart (reported, drawn, never fitted or
interpolated). The counts behind a reading are ``N = rate * k * T`` (``k`` the sensitivity in
counts/s per uSv/h): a reading's noise is Poisson in ``N``.

Source estimate (:func:`fit_sources`)
-------------------------------------
The physics the detector sees: a background ``B`` plus point sources, each falling off with the
inverse square of the 3-D distance::

    rate(p) = B + sum_j S_j / (|p_xy - s_j|^2 + h_j^2)

``s_j`` the source's position in ``odom``, ``S_j`` its dose rate at 1 m (uSv/h), ``h_j`` the
height between source and detector (a floor patch under a detector 0.25 m up: h = 0.25). The
model is averaged over each window's path, like the detector integrates. Parameters by maximum
likelihood for Poisson counts (least squares on the deviance residuals, scipy's
``least_squares``), started from a grid search in which ``B`` and ``S`` are linear (solved in
closed form for every candidate position). Sources are added one at a time while the Bayesian
information criterion drops by more than :data:`BIC_GAIN`. The background is a level plus a
gradient (:data:`NB`), which stands for sources too far from the path to be located.
Uncertainty: the covariance from the Jacobian at the optimum, scaled by the
reduced deviance when that exceeds 1 (model misfit widens it); reported as 1-sigma values and the
radius of the 95 % position ellipse.

Interpolated map (:func:`dose_map`)
-----------------------------------
A thin-plate-spline radial basis function fit (``scipy.interpolate.RBFInterpolator``) of
``log(rate)`` at the valid readings' mean detector positions, with each reading's smoothing its
counting variance (``var(log rate) ~ 1 / N``), on a grid, masked beyond :data:`MASK_M` from the
nearest reading. Why this method: the log makes the inverse-square peaks tractable for a smooth
interpolant (a linear-scale fit rings around a peak and goes negative); the thin-plate spline
is the minimum-curvature surface through the data and needs no variogram -- kriging would need
one, and a survey along a path (dense along the track, nothing across it) cannot estimate it;
the per-reading smoothing (a nugget, in kriging terms) keeps it from chasing counting noise, and
IDW, the other usual choice, ignores the noise and draws bull's-eyes at every reading. The mask
keeps the map a statement about where the robot measured; beyond it, the source model is the
honest extrapolation (the report draws both).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ammr.errors import InputError

__all__ = ["Reading", "SourceEstimate", "Survey", "readings_from_log", "fit_sources", "dose_map", "survey_log",
           "write_csv", "write_png", "geojson", "format_survey", "STATUS_NAMES", "SURVEY_EXTRA"]

SURVEY_EXTRA = "pip install 'ammr-hil[survey]'"
STATUS_NAMES = {0: "ok", 1: "over_range", 2: "warming_up", 3: "fault"}
SUBSAMPLES = 5          # detector positions averaged over each counting window
BIC_GAIN = 10.0         # "very strong" evidence (Kass & Raftery) to add a source
MASK_M = 0.6            # the map is drawn within this distance of a reading
MAX_HEIGHT_M = 3.0
CHI2_2DOF_95 = 5.991    # the 95 % ellipse of a 2-D normal: (x - mu)^T C^-1 (x - mu) <= 5.991


@dataclass(frozen=True, slots=True)
class Reading:
    t_s: float                      # arrival (end of the counting window), recording time
    x_m: float                      # the detector's mean position over the window, odom
    y_m: float
    dose_usv_h: float
    status: int                     # ammr_msgs/DoseRate STATUS_*
    dose_range: int
    window_s: float
    counts: int                     # rate * k * T, the counts the reading stands for
    path_xy: tuple                  # ((x, y), ...) the SUBSAMPLES detector positions

    @property
    def valid(self) -> bool:
        return self.status == 0 and self.window_s > 0


@dataclass(frozen=True, slots=True)
class SourceEstimate:
    x_m: float
    y_m: float
    height_m: float                 # vertical distance source - detector
    strength_usv_h: float           # dose rate at 1 m
    sigma_x_m: float
    sigma_y_m: float
    sigma_height_m: float
    sigma_strength_usv_h: float
    cov_xy: tuple                   # ((sxx, sxy), (sxy, syy)), m^2
    r95_m: float                    # semi-major axis of the 95 % position ellipse


@dataclass
class Survey:
    readings: list
    sources: list = field(default_factory=list)
    background_usv_h: float = math.nan
    sigma_background_usv_h: float = math.nan
    deviance: float = math.nan
    dof: int = 0
    bic: dict = field(default_factory=dict)       # number of sources -> BIC
    sensitivity_cps_per_usv_h: float = 0.0
    detector_xyz_m: tuple = (0.0, 0.0, 0.0)
    path: list = field(default_factory=list)      # [(t_s, x, y, yaw)] of base_link
    gradient_usv_h_m: tuple = (0.0, 0.0)          # background gradient about centre_m (NB)
    centre_m: tuple = (0.0, 0.0)

    @property
    def valid(self) -> list:
        return [r for r in self.readings if r.valid]

    @property
    def invalid(self) -> list:
        return [r for r in self.readings if not r.valid]

    def model_usv_h(self, xy: np.ndarray) -> np.ndarray:
        """The fitted model at detector positions ``xy`` (shape (..., 2))."""
        xy = np.asarray(xy, dtype=float)
        gx, gy = self.gradient_usv_h_m
        cx, cy = self.centre_m
        out = np.maximum(self.background_usv_h + gx * (xy[..., 0] - cx) + gy * (xy[..., 1] - cy), 1e-6)
        for s in self.sources:
            out = out + s.strength_usv_h / ((xy[..., 0] - s.x_m) ** 2 + (xy[..., 1] - s.y_m) ** 2 + s.height_m ** 2)
        return out


def _scipy():
    try:
        import scipy  # noqa: F401
    except ImportError:
        raise InputError(f"the survey needs scipy, which is not installed: {SURVEY_EXTRA}", field="survey",
                         value="scipy") from None


# =============================================================================================
# readings
def readings_from_log(log: Any, spec: Any) -> tuple[list[Reading], list[tuple[float, float, float, float]]]:
    """The dose readings of ``log`` (a :class:`~ammr.bridge.log_reader.LogFile`) with the
    detector's positions, and the ``/odom`` path ``[(t_s, x, y, yaw)]``."""
    have = log.topics()
    if "/dose_rate" not in have:
        raise InputError(f"{log.path}: no /dose_rate topic: nothing to survey (topics: {', '.join(have) or 'none'})",
                         field="FILE", value=str(log.path))
    path: list[tuple[float, float, float, float]] = []
    raw = []
    for _, ch, m, d in log.messages([t for t in ("/odom", "/dose_rate") if t in have]):
        t = log.t_s(m.log_time)
        if ch.topic == "/odom":
            q = d.pose.pose.orientation
            path.append((t, d.pose.pose.position.x, d.pose.pose.position.y, 2.0 * math.atan2(q.z, q.w)))
        else:
            raw.append((t, d.dose_rate_usv_h, d.status, d.range, d.integration_time_s, d.position.x, d.position.y))
    dx, dy, _dz = spec.robot.dose.xyz_m
    k = spec.robot.dose.sensitivity_cps_per_usv_h
    path.sort()
    if len(path) >= 2:
        pt = np.array([p[0] for p in path])
        px = np.array([p[1] for p in path])
        py = np.array([p[2] for p in path])
        pyaw = np.unwrap(np.array([p[3] for p in path]))
    out = []
    for t, rate, status, rng, window, bx, by in raw:
        if len(path) >= 2:
            ts = np.linspace(t - window, t, SUBSAMPLES) if window > 0 else np.array([t])
            xs, ys, yaws = np.interp(ts, pt, px), np.interp(ts, pt, py), np.interp(ts, pt, pyaw)
        else:   # no odometry in the log: the position the reading carries, yaw unknown (0)
            xs, ys, yaws = np.array([bx]), np.array([by]), np.array([0.0])
        c, s = np.cos(yaws), np.sin(yaws)
        det = np.stack([xs + c * dx - s * dy, ys + s * dx + c * dy], axis=1)
        counts = max(0, round(rate * k * window))
        out.append(Reading(t, float(det[:, 0].mean()), float(det[:, 1].mean()), float(rate), int(status), int(rng),
                           float(window), int(counts), tuple(map(tuple, det.tolist()))))
    return out, path


# =============================================================================================
# the source fit
def _geometry(readings: list[Reading]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(sub-sample positions (n, m, 2), exposure k*T (n,), counts (n,))."""
    m = max(len(r.path_xy) for r in readings)
    pts = np.array([list(r.path_xy) + [r.path_xy[-1]] * (m - len(r.path_xy)) for r in readings], dtype=float)
    return pts, np.array([r.window_s for r in readings]), np.array([r.counts for r in readings], dtype=float)


def _g(pts: np.ndarray, sx: Any, sy: Any, h2: Any) -> np.ndarray:
    """Mean inverse-square factor over each window, for source positions broadcast against pts."""
    d2 = (pts[..., 0] - sx) ** 2 + (pts[..., 1] - sy) ** 2 + h2
    return (1.0 / d2).mean(axis=-1)


def _deviance_residuals(n: np.ndarray, mu: np.ndarray) -> np.ndarray:
    mu = np.maximum(mu, 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(n > 0, n * np.log(n / mu), 0.0) - (n - mu)
    return np.sign(n - mu) * np.sqrt(np.maximum(2.0 * t, 0.0))


def _grid_start(pts, expo_k, n, fixed: list[tuple[float, float, float]], h0: float, step_m: float = 0.1):
    """Best position of one more source on a grid around the readings, with B and every S linear
    (weighted least squares in closed form for each candidate). Returns (x, y) or None."""
    xy = pts.reshape(-1, 2)
    lo, hi = xy.min(axis=0) - 1.5, xy.max(axis=0) + 1.5
    gx = np.arange(lo[0], hi[0] + 1e-9, step_m)
    gy = np.arange(lo[1], hi[1] + 1e-9, step_m)
    cx, cy = (a.ravel() for a in np.meshgrid(gx, gy))
    rate = n / expo_k
    w = expo_k / np.maximum(rate, 0.5 / expo_k.mean())      # 1 / var(rate) for Poisson counts
    cols_fixed = _background_columns(pts) + [_g(pts, x, y, h * h) for x, y, h in fixed]
    best, best_sse = None, math.inf
    for i0 in range(0, len(cx), 512):                       # candidates in blocks (memory)
        gnew = _g(pts[None], cx[i0:i0 + 512, None, None], cy[i0:i0 + 512, None, None], h0 * h0)   # (c, n)
        A = np.stack([np.broadcast_to(c, gnew.shape) for c in cols_fixed] + [gnew], axis=-1)     # (c, n, p)
        Aw = A * w[None, :, None]
        M = np.einsum("cnp,cnq->cpq", Aw, A)
        b = np.einsum("cnp,n->cp", Aw, rate)
        try:
            coef = np.linalg.solve(M, b[..., None])[..., 0]
        except np.linalg.LinAlgError:
            continue
        resid = rate[None] - np.einsum("cnp,cp->cn", A, coef)
        sse = (resid * resid * w[None]).sum(axis=1)
        sse[(coef[:, NB:] <= 0).any(axis=1)] = math.inf      # every source must be positive
        j = int(np.argmin(sse))
        if sse[j] < best_sse:
            best_sse, best = float(sse[j]), (float(cx[i0 + j]), float(cy[i0 + j]))
    return best


#: Background parameters: a level and its gradient (uSv/h per m, about the readings' centre).
#: The gradient stands for sources too far away to locate: a distant source adds a slowly
#: varying term that a flat background would push into the near source's position and strength.
NB = 3


def _centre(pts: np.ndarray) -> np.ndarray:
    return pts.reshape(-1, 2).mean(axis=0)


def _background_columns(pts: np.ndarray) -> list[np.ndarray]:
    c = _centre(pts)
    m = pts.mean(axis=1)
    return [np.ones(len(pts)), m[:, 0] - c[0], m[:, 1] - c[1]]


def _fit_k(pts, expo_k, n, starts: list[tuple[float, float, float]], b0: float):
    """Maximum likelihood with len(starts) sources from (x, y, h) starts (scipy's result)."""
    from scipy.optimize import least_squares

    k = len(starts)
    rate = n / expo_k
    bcols = _background_columns(pts)
    # Background and strength starts: linear LS with the start positions.
    A = np.stack(bcols + [_g(pts, x, y, h * h) for x, y, h in starts], axis=1)
    coef, *_ = np.linalg.lstsq(A, rate, rcond=None)
    p0 = [max(float(coef[0]), b0, 1e-3), float(coef[1]), float(coef[2])]
    lo, hi = [0.0, -np.inf, -np.inf], [np.inf, np.inf, np.inf]
    for (x, y, h), s in zip(starts, coef[NB:]):
        p0 += [x, y, math.log(max(float(s), 1e-3)), min(max(h, 0.01), MAX_HEIGHT_M - 0.01)]
        lo += [-np.inf, -np.inf, -20.0, 0.0]
        hi += [np.inf, np.inf, 20.0, MAX_HEIGHT_M]
    bx, by = bcols[1], bcols[2]

    def residuals(p: np.ndarray) -> np.ndarray:
        r = p[0] + p[1] * bx + p[2] * by
        for j in range(k):
            x, y, ls, h = p[NB + 4 * j: NB + 4 + 4 * j]
            r = r + math.exp(ls) * _g(pts, x, y, h * h)
        return _deviance_residuals(n, np.maximum(r, 1e-6) * expo_k)

    res = least_squares(residuals, np.array(p0), bounds=(np.array(lo), np.array(hi)), x_scale="jac",
                        max_nfev=2000)
    return res


def fit_sources(readings: list[Reading], *, max_sources: int = 3, detector_height_m: float = 0.25) -> dict:
    """Fit background + point sources to the valid ``readings`` (module docstring). Returns a
    dict: ``sources`` (list of :class:`SourceEstimate`, strongest first), ``background``,
    ``sigma_background``, ``deviance``, ``dof``, ``bic`` {k: BIC}."""
    _scipy()
    valid = [r for r in readings if r.valid]
    if len(valid) < 6:
        raise InputError(f"{len(valid)} valid dose readings: too few to locate a source (need 6 or more)",
                         field="readings", value=len(valid))
    pts, window, n = _geometry(valid)
    k_sens = valid[0].counts / (valid[0].dose_usv_h * valid[0].window_s) if valid[0].counts else None
    # exposure k*T per reading: counts / rate where the rate is > 0, else from the median sensitivity
    with np.errstate(divide="ignore", invalid="ignore"):
        ks = np.array([r.counts / (r.dose_usv_h * r.window_s) for r in valid if r.dose_usv_h > 0 and r.counts > 0])
    k_sens = float(np.median(ks)) if len(ks) else (k_sens or 1.0)
    expo_k = k_sens * window
    nobs = len(valid)
    rate = n / expo_k
    b0 = float(np.percentile(rate, 10))
    h0 = detector_height_m
    # k = 0: the background alone (its MLE is the mean rate)
    dev0 = float((_deviance_residuals(n, expo_k * (n.sum() / expo_k.sum())) ** 2).sum())
    bic = {0: dev0 + 1 * math.log(nobs)}     # (a flat background: the gradient comes with the sources)
    best = None                  # (k, result)
    starts: list[tuple[float, float, float]] = []
    for k in range(1, max_sources + 1):
        if NB + 4 * k >= nobs:
            break
        fixed: list[tuple[float, float, float]] = [] if best is None else _sources_xyh(best[1].x, k - 1)
        start = _grid_start(pts, expo_k, n, fixed, h0)
        if start is None:
            break
        starts = fixed + [(start[0], start[1], h0)]
        res = _fit_k(pts, expo_k, n, starts, b0)
        dev = float((res.fun ** 2).sum())
        bic[k] = dev + (NB + 4 * k) * math.log(nobs)
        if not bic[k - 1] - bic[k] > BIC_GAIN:
            break
        best = (k, res)
    out = {"bic": bic, "sensitivity": k_sens, "centre": tuple(float(v) for v in _centre(pts))}
    if best is None or best[1] is None:
        mean = float(n.sum() / expo_k.sum())
        out.update(sources=[], background=mean, sigma_background=math.sqrt(mean / expo_k.sum()), deviance=dev0,
                   dof=nobs - 1)
        return out
    out.update(_summarise(best[1], best[0], nobs))
    return out


def _sources_xyh(p: np.ndarray, k: int) -> list[tuple[float, float, float]]:
    return [(float(p[NB + 4 * j]), float(p[NB + 1 + 4 * j]), float(p[NB + 3 + 4 * j])) for j in range(k)]


def _summarise(res: Any, k: int, nobs: int) -> dict:
    p = res.x
    J = res.jac
    dev = float((res.fun ** 2).sum())
    dof = max(1, nobs - len(p))
    scale = max(1.0, dev / dof)
    try:
        cov = np.linalg.pinv(J.T @ J) * scale
    except np.linalg.LinAlgError:  # pragma: no cover - pinv does not raise on finite input
        cov = np.full((len(p), len(p)), np.inf)
    sources = []
    for j in range(k):
        i = NB + 4 * j
        x, y, ls, h = p[i:i + 4]
        S = math.exp(ls)
        cxy = cov[i:i + 2, i:i + 2]
        lam = float(np.max(np.linalg.eigvalsh((cxy + cxy.T) / 2)))
        sources.append(SourceEstimate(
            float(x), float(y), float(h), S, math.sqrt(max(cov[i, i], 0)), math.sqrt(max(cov[i + 1, i + 1], 0)),
            math.sqrt(max(cov[i + 3, i + 3], 0)), S * math.sqrt(max(cov[i + 2, i + 2], 0)),
            ((float(cxy[0, 0]), float(cxy[0, 1])), (float(cxy[1, 0]), float(cxy[1, 1]))),
            math.sqrt(CHI2_2DOF_95 * max(lam, 0.0))))
    sources.sort(key=lambda s: -s.strength_usv_h)
    return {"sources": sources, "background": float(p[0]), "sigma_background": math.sqrt(max(cov[0, 0], 0)),
            "gradient": (float(p[1]), float(p[2])), "deviance": dev, "dof": dof}


# =============================================================================================
# the map
def dose_map(readings: list[Reading], *, step_m: float = 0.05, margin_m: float = MASK_M,
             mask_m: float = MASK_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(xs, ys, rate)``: the interpolated dose rate (uSv/h, at detector height) on a grid
    (``rate[iy, ix]``), NaN beyond ``mask_m`` of every valid reading (module docstring)."""
    _scipy()
    from scipy.interpolate import RBFInterpolator
    from scipy.spatial import cKDTree

    valid = [r for r in readings if r.valid]
    if len(valid) < 3:
        raise InputError(f"{len(valid)} valid dose readings: too few for a map (need 3 or more)", field="readings",
                         value=len(valid))
    xy = np.array([(r.x_m, r.y_m) for r in valid])
    # log of the rate; a reading of 0 counts is "below one count": half a count stands for it
    counts = np.array([max(r.counts, 0.5) for r in valid], dtype=float)
    expo = np.array([r.counts / r.dose_usv_h if r.dose_usv_h > 0 and r.counts > 0 else math.nan for r in valid])
    expo = np.where(np.isfinite(expo), expo, np.nanmedian(expo) if np.isfinite(expo).any() else 1.0)
    logr = np.log(counts / expo)
    smoothing = 1.0 / counts                 # var(log N) ~ 1/N: each reading's counting noise
    rbf = RBFInterpolator(xy, logr, kernel="thin_plate_spline", smoothing=smoothing, degree=1)
    lo, hi = xy.min(axis=0) - margin_m, xy.max(axis=0) + margin_m
    xs = np.arange(lo[0], hi[0] + 1e-9, step_m)
    ys = np.arange(lo[1], hi[1] + 1e-9, step_m)
    gx, gy = np.meshgrid(xs, ys)
    q = np.stack([gx.ravel(), gy.ravel()], axis=1)
    dist, _ = cKDTree(xy).query(q)
    val = np.full(len(q), np.nan)
    near = dist <= mask_m
    if near.any():
        val[near] = np.exp(rbf(q[near]))
    return xs, ys, val.reshape(gx.shape)


# =============================================================================================
def survey_log(log: Any, spec: Any, *, max_sources: int = 3) -> Survey:
    readings, path = readings_from_log(log, spec)
    sv = Survey(readings, path=path, sensitivity_cps_per_usv_h=spec.robot.dose.sensitivity_cps_per_usv_h,
                detector_xyz_m=tuple(spec.robot.dose.xyz_m))
    fit = fit_sources(readings, max_sources=max_sources, detector_height_m=spec.robot.dose.xyz_m[2])
    sv.sources = fit["sources"]
    sv.background_usv_h = fit["background"]
    sv.sigma_background_usv_h = fit["sigma_background"]
    sv.gradient_usv_h_m = fit.get("gradient", (0.0, 0.0))
    sv.deviance = fit["deviance"]
    sv.dof = fit["dof"]
    sv.bic = fit["bic"]
    sv.centre_m = fit.get("centre", (0.0, 0.0))
    return sv


# =============================================================================================
# the report
def write_csv(sv: Survey, out: Any, source: str = "") -> None:
    """One row per reading (valid or not, with the model's value) and per estimated source."""
    import csv

    with open(out, "w", newline="") as f:
        f.write(f"# ammr log survey: {source}\n")
        f.write("# positions: the detector's mean position over its counting window, odom (m); dose: uSv/h; "
                "source strength: uSv/h at 1 m; sigma: 1 standard deviation; r95: radius of the 95 % ellipse\n")
        w = csv.writer(f)
        w.writerow(["kind", "t_s", "x_m", "y_m", "dose_rate_usv_h", "status", "valid", "counts", "window_s",
                    "model_usv_h", "sigma_x_m", "sigma_y_m", "r95_m", "height_m", "strength_usv_h_at_1m",
                    "sigma_strength_usv_h"])
        model: Any = sv.model_usv_h(np.array([[r.x_m, r.y_m] for r in sv.readings])) if sv.readings else []
        for r, m in zip(sv.readings, model):
            w.writerow(["reading", f"{r.t_s:.6f}", f"{r.x_m:.4f}", f"{r.y_m:.4f}", repr(r.dose_usv_h),
                        STATUS_NAMES.get(r.status, str(r.status)), str(r.valid).lower(), r.counts,
                        f"{r.window_s:.4f}", f"{m:.6g}", "", "", "", "", "", ""])
        for s in sv.sources:
            w.writerow(["source", "", f"{s.x_m:.4f}", f"{s.y_m:.4f}", "", "", "", "", "", "", f"{s.sigma_x_m:.4f}",
                        f"{s.sigma_y_m:.4f}", f"{s.r95_m:.4f}", f"{s.height_m:.3f}", f"{s.strength_usv_h:.6g}",
                        f"{s.sigma_strength_usv_h:.3g}"])
        w.writerow(["background", "", f"{sv.centre_m[0]:.4f}", f"{sv.centre_m[1]:.4f}", f"{sv.background_usv_h:.6g}",
                    "", "", "", "", "", "", "", "", "", "", f"{sv.sigma_background_usv_h:.3g}"])


def geojson(sv: Survey, source: str = "") -> dict:
    """A GeoJSON FeatureCollection in the local ``odom`` frame (x east-like, y north-like, m):
    not WGS 84 -- RFC 7946 has no local frames, so ``properties.frame`` says so."""
    feats: list[dict] = []
    if sv.path:
        feats.append({"type": "Feature", "geometry": {"type": "LineString",
                                                      "coordinates": [[round(p[1], 4), round(p[2], 4)] for p in sv.path[::10]]},
                      "properties": {"kind": "path", "frame": "odom", "of": "base_link"}})
    for r in sv.readings:
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [round(r.x_m, 4), round(r.y_m, 4)]},
                      "properties": {"kind": "reading", "t_s": round(r.t_s, 6), "dose_rate_usv_h": r.dose_usv_h,
                                     "status": STATUS_NAMES.get(r.status, str(r.status)), "valid": r.valid,
                                     "counts": r.counts, "window_s": r.window_s}})
    for i, s in enumerate(sv.sources):
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [round(s.x_m, 4), round(s.y_m, 4)]},
                      "properties": {"kind": "source", "rank": i + 1, "strength_usv_h_at_1m": s.strength_usv_h,
                                     "sigma_strength_usv_h": s.sigma_strength_usv_h, "height_m": s.height_m,
                                     "sigma_x_m": s.sigma_x_m, "sigma_y_m": s.sigma_y_m, "cov_xy_m2": s.cov_xy,
                                     "r95_m": s.r95_m}})
    return {"type": "FeatureCollection", "properties": {
        "frame": "odom (local, metres; not WGS 84)", "log": source, "background_usv_h": sv.background_usv_h,
        "sigma_background_usv_h": sv.sigma_background_usv_h, "background_gradient_usv_h_per_m": sv.gradient_usv_h_m,
        "deviance": sv.deviance, "dof": sv.dof, "readings": len(sv.readings), "valid": len(sv.valid)},
        "features": feats}


def write_png(sv: Survey, out: Any, source: str = "", *, step_m: float = 0.05) -> None:
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure  # no pyplot: no GUI backend, no global state
    from matplotlib.patches import Ellipse

    fig = Figure(figsize=(13, 6), layout="constrained")
    ax, ax2 = fig.subplots(1, 2, width_ratios=[1.25, 1])
    valid, invalid = sv.valid, sv.invalid
    rates = [r.dose_usv_h for r in valid if r.dose_usv_h > 0]
    norm = LogNorm(vmin=max(min(rates), 1e-3), vmax=max(rates)) if rates else None
    if len(valid) >= 3:
        xs, ys, grid = dose_map(sv.readings, step_m=step_m)
        m = ax.pcolormesh(xs, ys, np.ma.masked_invalid(grid), cmap="inferno", norm=norm, shading="nearest")
        fig.colorbar(m, ax=ax, label="dose rate at detector height (µSv/h), interpolated")
    if sv.path:
        ax.plot([p[1] for p in sv.path], [p[2] for p in sv.path], color="0.6", lw=0.8, label="path (base_link)")
    if valid:
        ax.scatter([r.x_m for r in valid], [r.y_m for r in valid], c=[max(r.dose_usv_h, 1e-3) for r in valid],
                   cmap="inferno", norm=norm, s=22, edgecolors="white", linewidths=0.5, label="readings (valid)")
    markers = {1: ("^", "over range"), 2: ("x", "warming up"), 3: ("s", "fault")}
    for status, (mk, name) in markers.items():
        rs = [r for r in invalid if r.status == status]
        if rs:
            ax.scatter([r.x_m for r in rs], [r.y_m for r in rs], marker=mk, color="tab:cyan", s=30,
                       label=f"{name} ({len(rs)}, not used)")
    for i, s in enumerate(sv.sources):
        ax.plot([s.x_m], [s.y_m], "*", color="lime", ms=14, mec="black",
                label=f"source {i + 1}: {s.strength_usv_h:.2f} ± {s.sigma_strength_usv_h:.2f} µSv/h at 1 m")
        cxy = np.array(s.cov_xy)
        w, v = np.linalg.eigh((cxy + cxy.T) / 2)
        ang = math.degrees(math.atan2(v[1, 1], v[0, 1]))
        r = np.sqrt(CHI2_2DOF_95 * np.maximum(w, 0))
        ax.add_patch(Ellipse((s.x_m, s.y_m), 2 * max(r[1], 0.01), 2 * max(r[0], 0.01), angle=ang, fill=False,
                             color="lime", lw=1.5))
    ax.set_xlabel("x (m, odom)")
    ax.set_ylabel("y (m, odom)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="x-small")
    ax.set_title("dose-rate map (thin-plate spline of log rate) and source estimates (95 % ellipses)")
    if sv.readings:
        ts = [r.t_s for r in sv.readings]
        ax2.plot([r.t_s for r in valid], [r.dose_usv_h for r in valid], ".", color="tab:red", label="readings")
        model = sv.model_usv_h(np.array([[r.x_m, r.y_m] for r in sv.readings]))
        ax2.plot(ts, model, "-", color="black", lw=1, label="fitted model")
        if invalid:
            ax2.plot([r.t_s for r in invalid], [r.dose_usv_h for r in invalid], "x", color="tab:cyan",
                     label="not valid")
        ax2.set_yscale("log")
    ax2.set_xlabel("t (s)")
    ax2.set_ylabel("dose rate (µSv/h)")
    ax2.grid(True, alpha=0.3, which="both")
    ax2.legend(loc="best", fontsize="small")
    ax2.set_title(f"readings vs the fit (deviance {sv.deviance:.1f} on {sv.dof} dof)")
    fig.suptitle(f"radiation survey: {source}")
    fig.savefig(out, dpi=110)


def format_survey(sv: Survey, source: str = "") -> str:
    inv = sv.invalid
    by: dict[str, int] = {}
    for r in inv:
        name = STATUS_NAMES.get(r.status, str(r.status))
        by[name] = by.get(name, 0) + 1
    lines = [f"ammr log survey — {source}",
             f"  readings: {len(sv.readings)} ({len(sv.valid)} valid"
             + (", not used: " + ", ".join(f"{k} {v}" for k, v in by.items()) if by else "") + ")"]
    if sv.valid:
        lo = min(r.dose_usv_h for r in sv.valid)
        hi = max(sv.valid, key=lambda r: r.dose_usv_h)
        lines.append(f"  dose rate: {lo:.3g} .. {hi.dose_usv_h:.3g} uSv/h (peak at x {hi.x_m:.2f}, y {hi.y_m:.2f} m)")
    lines.append(f"  background: {sv.background_usv_h:.3g} ± {sv.sigma_background_usv_h:.2g} uSv/h at "
                 f"({sv.centre_m[0]:.2f}, {sv.centre_m[1]:.2f}), gradient ({sv.gradient_usv_h_m[0]:.3g}, "
                 f"{sv.gradient_usv_h_m[1]:.3g}) uSv/h per m")
    if not sv.sources:
        lines.append("  sources: none found (the readings are explained by the background)")
    for i, s in enumerate(sv.sources):
        lines.append(f"  source {i + 1}: x {s.x_m:.3f} ± {s.sigma_x_m:.3f} m, y {s.y_m:.3f} ± {s.sigma_y_m:.3f} m "
                     f"(95 % within {s.r95_m:.3f} m), {s.height_m:.2f} ± {s.sigma_height_m:.2f} m below/above the "
                     f"detector, {s.strength_usv_h:.3g} ± {s.sigma_strength_usv_h:.2g} uSv/h at 1 m")
    lines.append(f"  fit: Poisson deviance {sv.deviance:.1f} on {sv.dof} degrees of freedom; BIC by number of "
                 f"sources: " + ", ".join(f"{k}: {v:.1f}" for k, v in sv.bic.items()))
    return "\n".join(lines)
