"""The radiation survey: the source located in surveys the emulated plant produces from its known
field (plant_models/data/radiation_field.toml: "drum" at (1.5, 0.4, 0.3), 2 uSv/h at 1 m, and
"hotspot" at (3, -1.5, 0), 8 uSv/h, off the surveyed area), invalid readings kept apart, the
fit's uncertainty honest on synthetic data, the map, and the report files."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytest.importorskip("scipy")

from ammr.bridge.log_reader import LogFile
from ammr.bridge.survey import Reading, dose_map, fit_sources, readings_from_log, survey_log
from ammr.errors import InputError
from ammr.firmware_spec import default_spec
from support_survey import lawnmower, record_survey

SPEC = default_spec()
DRUM = (1.5, 0.4)
#: The stated accuracy: the estimate lies within this distance of the true source.
WITHIN_M = 0.10

PATHS = {
    # seed, legs: a lawnmower of two rows bracketing the drum (detector 0.3 m ahead of base_link)
    "lawnmower": (1, [((0.0, 0.0, 0.0), 0.5)] + lawnmower(2.4, 2, 0.8, speed_m_s=0.5)),
    # out along y = 0.1, then diagonally back across the drum's left
    "diagonal": (7, [((0.5, 0.0, 0.0), 5.2), ((-0.4, 0.3, 0.0), 4.0)]),
}


@pytest.fixture(scope="module", params=sorted(PATHS))
def plant_survey(request, tmp_path_factory):
    seed, legs = PATHS[request.param]
    path = record_survey(tmp_path_factory.mktemp("survey") / f"{request.param}.mcap", legs, seed=seed)
    with LogFile(path) as log:
        return request.param, path, survey_log(log, SPEC)


def test_the_source_is_located_within_the_stated_distance_in_plant_surveys(plant_survey):
    name, _, sv = plant_survey
    assert sv.sources, name
    best = min(sv.sources, key=lambda s: math.hypot(s.x_m - DRUM[0], s.y_m - DRUM[1]))
    err = math.hypot(best.x_m - DRUM[0], best.y_m - DRUM[1])
    assert err < WITHIN_M, (name, best)
    assert abs(best.strength_usv_h - 2.0) < 0.5, (name, best)     # 2 uSv/h at 1 m
    assert best.height_m < 0.5                                     # drum 0.30 m up, detector 0.25 m
    # The reported uncertainty covers the error (3x the 95 % radius: the hotspot is only modelled
    # as a background gradient, a systematic the counting statistics do not know about).
    assert err <= 3 * best.r95_m + 0.02, (name, err, best.r95_m)


def test_warming_up_readings_are_kept_apart_and_not_fitted(plant_survey):
    _, _, sv = plant_survey
    warm = [r for r in sv.readings if r.status == 2]
    assert warm and all(not r.valid for r in warm)
    assert all(r.t_s <= 2.0 + 0.6 for r in warm)                  # behaviour.toml warmup_s = 2
    assert len(sv.valid) + len(sv.invalid) == len(sv.readings)


def test_over_range_readings_are_kept_apart_and_the_source_still_found(tmp_path):
    # A strong source: passing 0.4 m from it reads ~125 mSv/h, beyond the 100 mSv/h range.
    field = tmp_path / "field.toml"
    field.write_text('schema = "ammr-radiation-field/1"\nbackground_usv_h = 0.2\nmin_distance_m = 0.1\n'
                     '[[sources]]\nxyz_m = [1.5, 0.4, 0.25]\ndose_rate_at_1m_usv_h = 20000.0\n')
    path = record_survey(tmp_path / "hot.mcap", PATHS["lawnmower"][1], seed=3, field=field)
    with LogFile(path) as log:
        sv = survey_log(log, SPEC)
    over = [r for r in sv.readings if r.status == 1]
    assert over and all(not r.valid for r in over)
    s = sv.sources[0]
    assert math.hypot(s.x_m - 1.5, s.y_m - 0.4) < WITHIN_M and abs(s.strength_usv_h / 20000.0 - 1) < 0.25


def _synthetic(rng: np.random.Generator, source=(1.2, -0.3, 0.2, 5.0), background=0.3, k=50.0, T=0.5):
    """Readings of a straight-line-and-back survey generated from the model itself, Poisson."""
    sx, sy, h, S = source
    out = []
    t = 0.0
    for y0, direction in ((0.0, 1), (0.8, -1)):
        for i in range(30):
            x0 = (i / 29 * 3.0) if direction > 0 else 3.0 - i / 29 * 3.0
            pts = tuple((x0 + direction * d, y0) for d in np.linspace(-0.05, 0.05, 5))
            mu = np.mean([background + S / ((px - sx) ** 2 + (py - sy) ** 2 + h * h) for px, py in pts])
            n = int(rng.poisson(mu * k * T))
            out.append(Reading(t, x0, y0, n / (k * T), 0, 0, T, n, pts))
            t += T
    return out


def test_the_uncertainty_is_honest_on_synthetic_surveys():
    # Data from the model itself: the true position falls inside the 95 % ellipse about as often
    # as it says (binomial: fewer than 9 of 12 has probability 0.002 if the coverage is 95 %).
    inside = 0
    for seed in range(12):
        rng = np.random.default_rng(seed)
        fit = fit_sources(_synthetic(rng), max_sources=1)
        s = fit["sources"][0]
        d = np.array([s.x_m - 1.2, s.y_m + 0.3])
        C = np.array(s.cov_xy)
        inside += float(d @ np.linalg.solve(C, d)) <= 5.991
        assert abs(s.strength_usv_h - 5.0) < 4 * s.sigma_strength_usv_h + 0.2
    assert inside >= 9, inside


def test_no_source_means_none_reported():
    rng = np.random.default_rng(5)
    fit = fit_sources(_synthetic(rng, source=(1.0, 0.0, 0.2, 1e-6), background=1.0), max_sources=2)
    assert fit["sources"] == [] and abs(fit["background"] - 1.0) < 0.1


def test_the_map_follows_the_readings_and_is_masked_away_from_them():
    rng = np.random.default_rng(2)
    readings = _synthetic(rng)
    xs, ys, grid = dose_map(readings, step_m=0.05)
    assert grid.shape == (len(ys), len(xs))
    # At the readings the map is within the counting noise (a few sigma of log rate) of them.
    for r in readings[::7]:
        v = grid[np.argmin(abs(ys - r.y_m)), np.argmin(abs(xs - r.x_m))]
        assert math.isfinite(v) and abs(math.log(v / r.dose_usv_h)) < 4 / math.sqrt(max(r.counts, 1)) + 0.15
    far = grid[np.argmin(abs(ys - (-0.55))), np.argmin(abs(xs - 1.5))]   # 0.55 m from the y = 0 row: drawn
    assert math.isfinite(far)
    assert np.isnan(grid).any()          # the margin beyond the mask is empty
    with pytest.raises(InputError, match="too few"):
        dose_map(readings[:2])
    with pytest.raises(InputError, match="too few to locate"):
        fit_sources(readings[:5])


def test_the_cli_writes_csv_geojson_and_png(plant_survey, tmp_path, capsys):
    from ammr.tools.cli import main

    name, path, sv = plant_survey
    if name != "lawnmower":
        pytest.skip("the report files are checked on one survey")
    prefix = tmp_path / "report"
    assert main(["log", "survey", str(path), "--out", str(prefix)]) == 0
    out = capsys.readouterr().out
    s = sv.sources[0]
    assert f"source 1: x {s.x_m:.3f} ± {s.sigma_x_m:.3f} m" in out and "warming_up" in out
    rows = (tmp_path / "report.csv").read_text().splitlines()
    assert sum(r.startswith("reading,") for r in rows) == len(sv.readings)
    assert sum(r.startswith("source,") for r in rows) == len(sv.sources)
    gj = json.loads((tmp_path / "report.geojson").read_text())
    kinds = [f["properties"]["kind"] for f in gj["features"]]
    assert gj["type"] == "FeatureCollection" and kinds.count("source") == len(sv.sources) and "path" in kinds
    assert sum(1 for f in gj["features"] if f["properties"]["kind"] == "reading" and not f["properties"]["valid"]) \
        == len(sv.invalid)
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return
    assert (tmp_path / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_log_without_dose_readings_is_a_clear_error(tmp_path):
    from ammr.bridge.recorder import McapRecorder

    p = tmp_path / "x.mcap"
    McapRecorder(p, t0_unix_ns=0).finish()
    with LogFile(p) as log:
        r, _ = readings_from_log(log, SPEC)
        assert r == []
        with pytest.raises(InputError, match="too few to locate"):
            survey_log(log, SPEC)
