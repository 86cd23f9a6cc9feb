"""Model cards: TOML files that hold a scenario, the effects switched on, the
analyst's model, its priors and the solver settings.

One default card: the shipped ``default.toml`` (:func:`default_card`,
``load_card(None)``).  :data:`DEFAULTS` is the *schema* a card is read against, not a
card: every key must exist there (unknown keys are an error, so a typo never silently
falls back to a default), have the same type, and pass the range checks in
:func:`validate`; a card file is merged over it, so it also fills the keys a card file
leaves out.

Overrides go through one function, :func:`override` (``--set key=value`` strings,
``scan.n_transits=4``, or a nested or dotted-key dict), and values given as text
through one parser, :func:`parse_value` (a TOML value, or a bare string); grids
(``--prior``, ``--sweep``: ``KEY=v1,v2``) through :func:`parse_grid`.

Prior scales are in the units named in the comments of ``DEFAULTS``.
"""

from __future__ import annotations

import copy
import math
import os
import tomllib
from pathlib import Path
from typing import Any

from diffastro_bayes.errors import CardError
from diffastro_bayes.physics import instrument
from diffastro_bayes.physics.catalogue import G_PIVOT, pm_component_rms

_PRIOR = lambda family, scale, df=4.0: {"family": family, "scale": scale, "df": df}  # noqa: E731

DEFAULTS: dict[str, Any] = {
    "name": "default",
    "description": "",
    "scenario": {
        "gmag_min": 10.0,
        "gmag_max": 16.0,
        "allow_extrapolation": False,
        "n_g13": 37.0,  # expected stars with G < 13 in the window (the paper's count)
        # catalogue file (.ecsv, .csv, .fits, .vot/.xml; Gaia archive columns, README "Bring your own
        # catalogue"); a relative path in a card file is relative to the card's folder; "" = synthetic field
        "catalogue": "",
        "crop_to_window": False,  # drop catalogue stars outside the field window (false: they are an error)
        "catalogue_ref_epoch": 0.0,  # Julian year (TCB) of catalogue positions without ref_epoch; 0 = scan.start
        "window_al_deg": 0.4,
        "window_ac_deg": 0.56,  # 6 CCD rows span 0.594 deg; margin for aberration/rotation
        "pm_median_masyr": 20.0,
        "pm_sigma_ln": 1.1,
        "pm_max_masyr": 1000.0,
    },
    "scan": {
        "start": "2014-07-25T10:31:26",  # EPSL start, TCB
        "n_transits": 8,
        "n_columns": 8,  # AF1..AF8 (AF9 row 4 is the WFS)
        "first_fov": "preceding",
        "precession_phase_deg": 180.0,  # EPSL: nu frozen at 180 deg (the paper)
        "solar_aspect_deg": 45.0,
        "spin_rate_as_s": 59.9605,  # the paper's value; GPDB: 59.9641857803
        "column_interval_s": 4.42,  # the paper's value (one CCD crossing time)
        "window_s": 15.0,  # observations within +-15 s of the NEP crossing
    },
    "instrument": {
        "ccd_rows": [1, 2, 3, 4, 5, 6],  # 1-based rows (of 7) that carry calibration
        "basic_angle_deg": 106.5,
    },
    "observations": {
        # the observation model (docs/physics.md sec. 1, README "Files"): "gaia" (the default, as
        # Gaia and the paper, Sec. 2): AF windows of stars with G >= af_2d_gmag_max are 1-D (AC
        # binned on board: AL only, ac_observed = false, NaN zeta), and every star has one Sky
        # Mapper observation per transit (SM1 preceding FoV, SM2 following; AC only, Table 1's AC
        # sigma; it shares its transit's AF1 plate); "all_2d": every AF window 2-D, no SM (the
        # package's numbers before issue 12); "af_1d_no_sm": 1-D faint AF windows without SM
        # (faint stars then have no AC: fit.check_determined refuses it; for diagnostics)
        "model": "gaia",
        "af_2d_gmag_max": 13.0,  # [mag] the 2-D / 1-D AF window limit (the paper: G = 13)
        # the 9 arcsec gaps between CCD rows: false (the default, the paper's reading): folded
        # into the CCDs (mu spread over the row pitch, 181.4 mas/px; every star of the window is
        # seen in every frame); true: real gaps (176.8 mas/px): a star whose image falls into a
        # gap in a frame has no observation there
        "row_gaps": False,
    },
    "effects": {
        "aberration": True,
        "deflection": True,
        "proper_motion": True,
        "parallax": False,
        "calibration": True,
        "noise": True,
        # light deflection by the planets besides the Sun (erfa.ldn; docs/physics.md sec. 3):
        # off by default, so the paper's cards keep their numbers (<= 1.2 uas at the NEP,
        # nearly uniform over the field, absorbed by the plates)
        "planets": False,
        "planet_bodies": ["earth", "jupiter", "saturn"],  # any of earth, moon, jupiter, saturn
    },
    "truth": {
        "calibration_sigma_mas": [2.0, 1.0, 0.5],  # per Legendre degree 0, 1, 2
        "noise_scale": 1.0,  # multiplies Table 1 sigmas
        "outlier_fraction": 0.0,  # fraction of observations replaced by outliers
        "outlier_sigma": 20.0,  # outlier size in units of sigma
        # attitude errors (physics/attitude.py, docs/physics.md sec. 2a); zero = the nominal EPSL
        "attitude_frame_sigma_mas": [0.0, 0.0, 0.0],  # per-frame rigid rotation: AL, AC, roll [mas]
        "attitude_drift_mas": [0.0, 0.0, 0.0],  # rms of the smooth drift about SRS x, y, z [mas]
        "attitude_drift_time_s": 30.0,  # its correlation time tau [s] (squared-exponential)
        # time-dependent calibration (simulate.forward.draw_drift, docs/physics.md): each coefficient
        # drifts linearly at a rate drawn N(0, drift^2) per degree [mas/day], plus jumps of every
        # coefficient by N(0, jump_sigma^2) at the events of a Poisson process (rate per day);
        # all zero (the default) = today's constant calibration
        "calibration_drift_mas_per_day": [0.0, 0.0, 0.0],  # per Legendre degree 0, 1, 2
        "calibration_jump_rate_per_day": 0.0,
        "calibration_jump_sigma_mas": [0.0, 0.0, 0.0],  # per Legendre degree 0, 1, 2
        # the Sky Mapper CCDs' own AC calibration (SM1 preceding FoV, SM2 following; per card row;
        # Legendre degrees 0..2 in mu, as the AF calibration; docs/physics.md sec. 1): drawn
        # N(0, sigma^2) per degree [mas] from its own random stream when non-zero; all zero (the
        # default) = today's truth, where each SM CCD shares its row's AF1 calibration
        "sm_calibration_sigma_mas": [0.0, 0.0, 0.0],
    },
    "model": {
        "proper_motion": True,
        "parallax": False,
        "calibration": True,
        "quadratic": False,  # Eq. 5 quadratic plate terms
        # "gnomonic": Eq. 6 in each frame's gnomonic coordinates with the nominal intra-frame
        # rotation (the default); "field_angles": the paper's literal Eq. 6 in field angles
        # (plate/equations.py; a misfit floor of several uas, docs/physics.md sec. 8)
        "plate_coordinates": "gnomonic",
        # the large-scale calibration per time segment of this many days (frames by their epoch;
        # consecutive segments tied by priors.cal_walk); 0 (the default) = one segment, today's model
        "calibration_segment_days": 0.0,
        # factors on priors.cal.scale per Legendre degree 0, 1, 2 of the calibration: the
        # default card's prior is the simulated population, truth.calibration_sigma_mas =
        # [2, 1, 0.5] mas, so that the AF AC coefficients the few G < 13 stars barely
        # determine (observations.model = "gaia") get honest z-scores (docs/gauge.md); not applied
        # with observations.model = "all_2d" (one scale for every degree, the earlier model)
        "cal_prior_degree_factors": [1.0, 0.5, 0.25],
        # Sky Mapper AC calibration unknowns cal_sm (fov = strip SM1/SM2, ccd_row, degree; 2 x rows x 3),
        # prior priors.cal_sm: false (the default) = today's model, where an SM row takes its row's AF1
        # AC calibration; needs observations.model = "gaia" and one calibration segment
        "sm_calibration": False,
        "likelihood": "normal",  # or "student_t"
        "student_t_df": 4.0,
    },
    "priors": {
        "positions": _PRIOR("flat", 3600.0),  # eta0, zeta0 [arcsec]
        # proper motions [mas/yr]: the rms per component of the synthetic field's motions
        # (lognormal |pm|, median 20 mas/yr, log-sigma 1.1: sqrt(20^2 exp(2 1.1^2) / 2) = 47,
        # the paper cards' prior; 45.3 with the draw's cap at 1000 mas/yr), so that the prior's
        # second moment matches the population it describes.  population = true: the scale is
        # the scenario's own population rms per component, cap included
        # (physics.catalogue.pm_component_rms; 45.3 for the default scenario) and the scale key
        # is ignored (cards.prior_scale); with a catalogue (scenario.catalogue) the scale applies;
        # an override of priors.pm.scale (--set, a prior sweep) without population sets it false
        "pm": {**_PRIOR("normal", 47.0), "population": False},
        "parallax": _PRIOR("normal", 10.0),  # [mas]
        "plate_linear": _PRIOR("normal", 0.1),  # a, b, d, e about the identity [1]
        "plate_offset": _PRIOR("normal", 60.0),  # c, f [arcsec]
        "plate_quad": _PRIOR("normal", 10.0),  # quadratic terms [1/rad]
        "cal": _PRIOR("normal", 2.0),  # calibration coefficients [mas] (the paper's ~2 mas scatter)
        # with model.calibration_segment_days > 0: segment s > 0 of each coefficient is
        # N(segment s - 1, scale^2) [mas per segment] (a Gaussian random walk; only "normal"),
        # the first segment keeps priors.cal
        "cal_walk": _PRIOR("normal", 0.5),
        # the Sky Mapper AC calibration (model.sm_calibration) [mas]: the same scale as priors.cal (the
        # paper's ~2 mas scatter), times model.cal_prior_degree_factors where cards.ac_cal_by_prior
        # holds (then = the simulated population of truth.sm_calibration_sigma_mas = [2, 1, 0.5] of
        # models/gaia_smcal.toml; the SM calibration is regularised by this prior, not by the gauge)
        "cal_sm": _PRIOR("normal", 2.0),
    },
    "targets": {
        # target stars: simulated like every star (same forward model, same noise) but marked
        # constant_data/is_target; they are what the frame is for (diffastro_bayes.analysis.targets)
        "n": 0,  # synthetic targets added to the field (0 = none, the default card)
        "pattern": "line",  # "line": evenly spaced from the window centre out to radius_max_deg along angle_deg;
        # "disc": uniform in the disc of radius radius_max_deg about the window centre
        "radius_max_deg": 0.24,  # [deg] outermost target; the reference stars fill +-0.2 deg AL (observed to ~0.25)
        "angle_deg": 0.0,  # [deg] direction of the line, from the along-scan axis towards across-scan
        "gmag": 15.0,  # [mag] G of the synthetic targets (their Table 1 noise)
        "source_ids": [],  # source_ids of catalogue (or synthetic-field) stars marked as targets
        "mode": "held_out",  # "held_out": targets do not inform the frame (the paper); "joint": also reference stars
        # a Keplerian photocentre orbit carried by every target (physics/orbit.py, simulate/orbits.py;
        # truth only, recorded in truth/orbit_*; fitted by analysis/orbit_study.py); a_uas = 0: none
        "orbit": {
            "a_uas": 0.0,  # [uas] angular semi-major axis of the photocentre orbit (0 = no orbit, the default)
            "period_d": 0.5,  # [d] period
            "ecc": 0.0,  # eccentricity, 0 <= ecc < 1
            "inc_deg": 60.0,  # [deg] inclination
            "omega_deg": 0.0,  # [deg] argument of periastron
            "node_deg": 0.0,  # [deg] longitude of the ascending node, from north through east (0..180)
            "tperi_d": 0.0,  # [d] time of periastron since scan.start
        },
    },
    "gauge": {
        "mode": "constraints",  # or "prior": no constraints, priors regularise
    },
    "solver": {
        "max_iter": 30,
        "tol_uas": 1e-4,  # stop when the largest step is below this
        "n_draws": 200,  # Laplace draws in the posterior group, each with a pointwise log likelihood (file size)
        # which blocks the solver eliminates first: "stars" (the globals stay: dense G x G),
        # "frames" (the plates stay out: dense (stars x params + calibration)), "auto" the smaller
        "elimination": "auto",
    },
    "nuts": {
        "chains": 4,
        "warmup": 200,
        "draws": 500,
        "preconditioner": "whitened",  # "whitened", "dense_mass" or "plain"
        "max_tree_depth": 10,
        "target_accept": 0.8,
        # keep every thin-th draw of each chain in the fit file (posterior, sample_stats,
        # log_likelihood, log_prior alike; diagnostics use all draws); 0 = automatic: the
        # smallest thinning that keeps log_likelihood within 64 MiB (infer.model.LOGLIK_BYTES)
        "thin": 0,
        # the whitened sampler's kernel: "hmc" (static HMC, trajectory length below, jittered) or
        # "nuts"; NUTS on the near-standard-normal whitened posterior stops near half a period,
        # where z is antithetic but |z| barely moves (tail ESS ~ 0.4 x bulk ESS on full_g14);
        # the other preconditioners always use NUTS
        "whitened_kernel": "hmc",
        # whitened HMC: integration time per draw in whitened units (pi/2: a quarter period of
        # N(0, I), where a draw is independent of the last in both z and |z|)
        "trajectory_length": 1.5707963267948966,
        # per draw, HMC's trajectory length (NUTS: the step size, after warm-up) times
        # U(1 - j, 1 + j); 0 = fixed (benchmarks/bench_nuts.py --mixing)
        "jitter": 0.2,
    },
}

"""The card schema: every key a card may hold, with its type (the type of the value here)
and unit (the comments).  A card file is merged over it, so these values fill the keys a
card leaves out; it is never used as a card by itself (its ``priors.pm.scale`` of
47 mas/yr is the population prior of the paper's cards, not the default card's 1000
mas/yr): the default card is the shipped ``default.toml``, see :func:`default_card`."""

PRIOR_FAMILIES = ("flat", "normal", "student_t", "laplace")
OBSERVATION_MODELS = ("gaia", "all_2d", "af_1d_no_sm")
"""``observations.model`` (DEFAULTS explains them)."""
MAX_TRANSITS = 1461  # ~6 months at the EPSL's 8 transits a day (the EPSL itself ran 28 days, ~224 transits)


def _merge(base: dict, new: dict, path: str = "") -> None:
    for key, value in new.items():
        where = f"{path}{key}"
        if key not in base:
            known = ", ".join(sorted(base))
            raise CardError(f"unknown card key {where!r} (known here: {known})")
        ref = base[key]
        if isinstance(ref, dict):
            if not isinstance(value, dict):
                raise CardError(f"card key {where!r} must be a table")
            _merge(ref, value, where + ".")
            continue
        base[key] = _coerce(ref, value, where)


def _coerce(ref, value, where):
    if isinstance(ref, bool):
        if not isinstance(value, bool):
            raise CardError(f"card key {where!r} must be true or false, got {value!r}")
        return value
    if isinstance(ref, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise CardError(f"card key {where!r} must be a number, got {value!r}")
        if not math.isfinite(value):
            raise CardError(f"card key {where!r} must be a finite number, got {value!r}")
        return float(value)
    if isinstance(ref, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise CardError(f"card key {where!r} must be an integer, got {value!r}")
        return value
    if isinstance(ref, str):
        if not isinstance(value, str):
            raise CardError(f"card key {where!r} must be a string, got {value!r}")
        return value
    if isinstance(ref, list):
        if not ref:  # an empty default (targets.source_ids): a list of integers, possibly empty
            if not isinstance(value, list):
                raise CardError(f"card key {where!r} must be a list of integers, got {value!r}")
            return [_coerce(0, v, where) for v in value]
        if not isinstance(value, list) or not value:
            raise CardError(f"card key {where!r} must be a non-empty list, got {value!r}")
        return [_coerce(ref[0], v, where) for v in value]
    raise CardError(f"card key {where!r} has an unsupported type")  # pragma: no cover


def _plain_iso_date(text) -> bool:
    """``YYYY-MM-DD`` or ``YYYY-MM-DDTHH:MM:SS[.fff]``, a valid calendar date and time
    (which astropy's ``isot`` format also reads); other forms go to astropy."""
    import datetime
    import re

    if not isinstance(text, str) or not re.fullmatch(r"\d{4}-\d{2}-\d{2}(T\d{2}:\d{2}:\d{2}(\.\d{1,6})?)?", text):
        return False
    try:
        datetime.datetime.fromisoformat(text)
    except ValueError:
        return False
    return True


def validate(card: dict) -> dict:
    """Range checks that the type checks cannot express; returns ``card``."""

    def need(cond, msg):
        if not cond:
            raise CardError(msg)

    sc, scan, ins, tr = card["scenario"], card["scan"], card["instrument"], card["truth"]
    lo, hi = float(instrument.TABLE1_G[0]), float(instrument.TABLE1_G[-1])
    need(sc["gmag_min"] < sc["gmag_max"], "scenario.gmag_min must be below scenario.gmag_max")
    if not sc["allow_extrapolation"]:
        for key in ("gmag_min", "gmag_max"):
            need(
                lo <= sc[key] <= hi,
                f"scenario.{key} = {sc[key]} is outside the noise model's range {lo:.0f}..{hi:.0f}"
                " (set scenario.allow_extrapolation = true to extrapolate)",
            )
    need(sc["n_g13"] > 0, "scenario.n_g13 must be positive")
    need(sc["catalogue_ref_epoch"] == 0 or 1000 < sc["catalogue_ref_epoch"] < 3000,
         "scenario.catalogue_ref_epoch must be 0 (the scan start) or a Julian year such as 2016.0")
    for key in ("window_al_deg", "window_ac_deg", "pm_median_masyr", "pm_sigma_ln", "pm_max_masyr"):
        need(sc[key] > 0, f"scenario.{key} must be positive")
    need(sc["pm_median_masyr"] < sc["pm_max_masyr"], "scenario.pm_median_masyr must be below scenario.pm_max_masyr")
    if not sc["catalogue"]:
        need(sc["gmag_min"] < G_PIVOT, f"scenario.gmag_min must be below {G_PIVOT:g} for a synthetic field "
             "(n_g13 counts the stars from gmag_min to G = 13)")
        # how many stars fit in memory is the memory guard's question (diffastro_bayes.memory, checked
        # by simulate() against this machine), not the card's
    try:
        if not _plain_iso_date(scan["start"]):  # astropy.time only for other forms (its import takes ~0.5 s)
            from astropy.time import Time

            Time(scan["start"], scale="tcb")
    except (ValueError, TypeError):
        raise CardError(f"scan.start = {scan['start']!r} is not a date (ISO 8601, e.g. '2014-07-25T10:31:26')") from None
    need(scan["n_transits"] >= 1, "scan.n_transits must be at least 1")
    need(scan["n_transits"] <= MAX_TRANSITS, f"scan.n_transits must be at most {MAX_TRANSITS} (about six months at the EPSL's 8 transits a day)")
    need(1 <= scan["n_columns"] <= 9, "scan.n_columns must be in 1..9 (AF1..AF9)")
    need(scan["first_fov"] in ("preceding", "following"), "scan.first_fov must be 'preceding' or 'following'")
    for key in ("spin_rate_as_s", "column_interval_s", "window_s"):
        need(scan[key] > 0, f"scan.{key} must be positive")
    need(0 < scan["solar_aspect_deg"] < 90, "scan.solar_aspect_deg must be in (0, 90)")
    rows = ins["ccd_rows"]
    need(all(1 <= r <= 7 for r in rows), "instrument.ccd_rows must be in 1..7")
    need(rows == sorted(set(rows)), "instrument.ccd_rows must be increasing and unique")
    need(rows == list(range(rows[0], rows[-1] + 1)), "instrument.ccd_rows must be contiguous")
    need(0 < ins["basic_angle_deg"] < 180, "instrument.basic_angle_deg must be in (0, 180)")
    need(len(tr["calibration_sigma_mas"]) == 3, "truth.calibration_sigma_mas needs 3 values (degrees 0..2)")
    need(all(s >= 0 for s in tr["calibration_sigma_mas"]), "truth.calibration_sigma_mas must be >= 0")
    need(tr["noise_scale"] > 0, "truth.noise_scale must be positive (a negative sigma is meaningless)")
    need(0 <= tr["outlier_fraction"] < 0.5, "truth.outlier_fraction must be in [0, 0.5)")
    need(tr["outlier_sigma"] > 0, "truth.outlier_sigma must be positive")
    need(card["observations"]["model"] in OBSERVATION_MODELS,
         f"observations.model must be one of {OBSERVATION_MODELS}")
    need(card["observations"]["af_2d_gmag_max"] > 0, "observations.af_2d_gmag_max must be a positive magnitude")
    for key in ("attitude_frame_sigma_mas", "attitude_drift_mas"):
        need(len(tr[key]) == 3 and all(v >= 0 for v in tr[key]), f"truth.{key} needs 3 values >= 0")
    need(tr["attitude_drift_time_s"] > 0, "truth.attitude_drift_time_s must be positive")
    for key in ("calibration_drift_mas_per_day", "calibration_jump_sigma_mas"):
        need(len(tr[key]) == 3 and all(v >= 0 for v in tr[key]), f"truth.{key} needs 3 values >= 0 (degrees 0..2)")
    need(tr["calibration_jump_rate_per_day"] >= 0, "truth.calibration_jump_rate_per_day must be >= 0")
    sm_sig = tr["sm_calibration_sigma_mas"]
    need(len(sm_sig) == 3 and all(v >= 0 for v in sm_sig), "truth.sm_calibration_sigma_mas needs 3 values >= 0 (degrees 0..2)")
    need(not any(sm_sig) or card["observations"]["model"] == "gaia",
         "truth.sm_calibration_sigma_mas needs observations.model = 'gaia' (only it has Sky Mapper rows)")
    bodies = card["effects"]["planet_bodies"]
    known = ("earth", "moon", "jupiter", "saturn")
    need(all(b in known for b in bodies) and len(set(bodies)) == len(bodies),
         f"effects.planet_bodies must be distinct names from {known}")
    m = card["model"]
    need(m["likelihood"] in ("normal", "student_t"), "model.likelihood must be 'normal' or 'student_t'")
    need(m["student_t_df"] > 0, "model.student_t_df must be positive")
    need(len(m["cal_prior_degree_factors"]) == 3 and all(f > 0 for f in m["cal_prior_degree_factors"]),
         "model.cal_prior_degree_factors needs 3 positive values (degrees 0..2)")
    need(m["plate_coordinates"] in ("gnomonic", "field_angles"),
         "model.plate_coordinates must be 'gnomonic' or 'field_angles'")
    need(m["calibration_segment_days"] >= 0, "model.calibration_segment_days must be >= 0 (0: one segment)")
    if m["sm_calibration"]:
        need(card["observations"]["model"] == "gaia",
             "model.sm_calibration needs observations.model = 'gaia' (only it has Sky Mapper rows)")
        need(m["calibration"], "model.sm_calibration needs model.calibration = true")
        need(m["calibration_segment_days"] == 0, "model.sm_calibration needs model.calibration_segment_days = 0 "
             "(the SM calibration is not segmented)")
    need(card["priors"]["cal_walk"]["family"] == "normal", "priors.cal_walk.family must be 'normal' (a Gaussian random walk)")
    for name, prior in card["priors"].items():
        need(prior["family"] in PRIOR_FAMILIES, f"priors.{name}.family must be one of {PRIOR_FAMILIES}")
        need(prior["scale"] > 0, f"priors.{name}.scale must be positive")
        need(prior["df"] > 0, f"priors.{name}.df must be positive")
    tg = card["targets"]
    need(tg["n"] >= 0, "targets.n must be 0 or positive")
    need(tg["pattern"] in ("line", "disc"), "targets.pattern must be 'line' or 'disc'")
    need(tg["radius_max_deg"] >= 0, "targets.radius_max_deg must be >= 0")
    need(tg["mode"] in ("held_out", "joint"), "targets.mode must be 'held_out' or 'joint'")
    need(len(set(tg["source_ids"])) == len(tg["source_ids"]), "targets.source_ids are not unique")
    orb = tg["orbit"]
    need(orb["a_uas"] >= 0, "targets.orbit.a_uas must be 0 (no orbit) or positive")
    need(orb["period_d"] > 0, "targets.orbit.period_d must be positive")
    need(0 <= orb["ecc"] < 1, "targets.orbit.ecc must be in [0, 1)")
    if tg["n"] and not sc["allow_extrapolation"]:
        need(lo <= tg["gmag"] <= hi, f"targets.gmag = {tg['gmag']} is outside the noise model's range {lo:.0f}..{hi:.0f}")
    need(card["gauge"]["mode"] in ("constraints", "prior"), "gauge.mode must be 'constraints' or 'prior'")
    if card["gauge"]["mode"] == "prior":
        for name in ("pm", "cal"):
            need(card["priors"][name]["family"] != "flat", f"gauge.mode = 'prior' needs a proper priors.{name}")
    s = card["solver"]
    need(s["max_iter"] >= 1, "solver.max_iter must be at least 1")
    need(s["tol_uas"] > 0, "solver.tol_uas must be positive")
    need(s["n_draws"] >= 1, "solver.n_draws must be at least 1")
    need(s["elimination"] in ("auto", "stars", "frames"), "solver.elimination must be auto, stars or frames")
    n = card["nuts"]
    need(n["chains"] >= 1 and n["warmup"] >= 0 and n["draws"] >= 1, "nuts.chains, nuts.draws >= 1, nuts.warmup >= 0")
    need(n["preconditioner"] in ("whitened", "dense_mass", "plain"), "nuts.preconditioner must be whitened, dense_mass or plain")
    need(0 < n["target_accept"] < 1, "nuts.target_accept must be in (0, 1)")
    need(n["max_tree_depth"] >= 1, "nuts.max_tree_depth must be at least 1")
    need(n["thin"] >= 0, "nuts.thin must be 0 (automatic) or a positive integer")
    need(0 <= n["jitter"] < 1, "nuts.jitter must be in [0, 1)")
    need(n["whitened_kernel"] in ("hmc", "nuts"), "nuts.whitened_kernel must be hmc or nuts")
    need(n["trajectory_length"] > 0, "nuts.trajectory_length must be positive")
    return card


def likelihood_df(card: dict) -> float | None:
    """Student-t degrees of freedom of the card's likelihood, or None for the Gaussian one."""
    m = card["model"]
    return m["student_t_df"] if m["likelihood"] == "student_t" else None


# --- values, overrides and grids --------------------------------------------------------------


def parse_value(text: str):
    """One value given as text (``--set``, ``--prior``, ``--sweep``): a TOML value
    (``4``, ``4.5``, ``true``, ``"x"``, ``[1, 2]``), or else the text itself as a bare
    string (``student_t`` needs no quotes)."""
    text = text.strip()
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _split_key(item: str, option: str, form: str) -> tuple[str, str]:
    if "=" not in item:
        raise CardError(f"{option} expects {form}, got {item!r}")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not p.strip() for p in key.split(".")):
        raise CardError(f"{option} expects {form}, got {item!r}")
    return key, raw.strip()


def _split_values(raw: str) -> list[str]:
    """``"1, [2, 3], 'a,b'"`` -> ``["1", "[2, 3]", "'a,b'"]``: commas inside brackets or
    quotes do not separate values."""
    out, depth, quote, start = [], 0, "", 0
    for i, ch in enumerate(raw):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(raw[start:i])
            start = i + 1
    out.append(raw[start:])
    return [t.strip() for t in out]


def parse_grid(item: str, option: str = "--sweep") -> tuple[str, list]:
    """``"priors.pm.scale=10,47,100"`` -> ``("priors.pm.scale", [10, 47, 100])``: the
    grid syntax of ``--prior`` and ``--sweep``, each value read by :func:`parse_value`."""
    key, raw = _split_key(item, option, "KEY=V1,V2,...")
    values = _split_values(raw)
    if any(not v for v in values):
        raise CardError(f"{option} {item!r} has an empty value")
    return key, [parse_value(v) for v in values]


def parse_grids(items: list[str] | None, option: str = "--sweep") -> dict[str, list]:
    """Several :func:`parse_grid` items as ``{key: values}`` (a key given twice is an error)."""
    grid: dict[str, list] = {}
    for item in items or []:
        key, values = parse_grid(item, option)
        if key in grid:
            raise CardError(f"{option} gives {key!r} twice")
        grid[key] = values
    return grid


def parse_set(items: list[str] | None) -> dict:
    """``["scan.n_transits=4", "name='x'"]`` -> nested dict (values by :func:`parse_value`)."""
    out: dict = {}
    for item in items or []:
        key, raw = _split_key(item, "--set", "key=value")
        if not set_key(out, key, parse_value(raw)):
            raise CardError(f"--set {item!r} conflicts with an earlier --set")
    return out


def _nested(overrides: list[str] | dict | None) -> dict:
    """Overrides as one nested dict: ``--set`` strings, or a dict whose keys may be dotted
    (``{"priors.pm.scale": 10}``) or nested (``{"priors": {"pm": {"scale": 10}}}``)."""
    if not overrides:
        return {}
    if isinstance(overrides, (list, tuple)):
        return parse_set(list(overrides))
    if not isinstance(overrides, dict):
        raise CardError(f"card overrides must be a list of key=value strings or a dict, got {overrides!r}")
    out: dict = {}

    def put(key, value):
        if isinstance(value, dict) and value:
            for k, v in value.items():
                put(f"{key}.{k}", v)
            return
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise CardError(f"card override {key!r} conflicts with another override")
        if parts[-1] in node and node[parts[-1]] != value:
            raise CardError(f"card override {key!r} is given twice")
        node[parts[-1]] = copy.deepcopy(value)

    for key, value in overrides.items():
        put(str(key), value)
    return out


def override(card: dict, overrides: list[str] | dict | None) -> dict:
    """A validated deep copy of ``card`` with ``overrides`` applied: ``--set`` strings
    (``["scan.n_transits=4"]``) or a dict, nested or with dotted keys.  An unknown key,
    a wrong type or an out-of-range value is a one-line :class:`CardError` naming the key."""
    out = copy.deepcopy(card)
    nested = _nested(overrides)
    _merge(out, nested)
    pm = nested.get("priors", {}).get("pm", {}) if isinstance(nested.get("priors"), dict) else {}
    if isinstance(pm, dict) and "scale" in pm and "population" not in pm:
        out["priors"]["pm"]["population"] = False  # an explicit scale (a --set, a sweep) is that scale
    return validate(out)


def set_key(tree: dict, key: str, value) -> bool:
    """Set dotted ``key`` ("priors.pm.scale") in a nested dict, creating tables on the way;
    False (nothing set) where a table on the way is already a value."""
    node = tree
    parts = key.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            return False
    node[parts[-1]] = value
    return True


def get_key(tree: dict, key: str):
    """The value at dotted ``key`` of a card (:class:`CardError` naming it if absent)."""
    node = tree
    for p in key.split("."):
        if not isinstance(node, dict) or p not in node:
            raise CardError(f"unknown card key {key!r}")
        node = node[p]
    return node


# --- shipped cards and card files --------------------------------------------------------------


def builtin_cards_dir() -> Path:
    """Directory of the cards shipped with the package: ``diffastro_bayes/cards`` in an
    installed wheel, ``models/`` in a source checkout.  A :class:`CardError` if neither
    holds ``default.toml`` (a broken install): never a silent fallback."""
    here = Path(__file__).resolve().parent
    packaged = here / "cards"  # the wheel's force-include of models/
    checkout = here.parent / "models"
    for cand in (packaged, checkout):
        if (cand / "default.toml").is_file():
            return cand
    raise CardError(f"the shipped model cards are missing (no default.toml in {packaged} or {checkout}); "
                    "reinstall diffastro_bayes")


def _shipped_names() -> str:
    return ", ".join(sorted(q.stem for q in builtin_cards_dir().glob("*.toml")))


def resolve_card_path(name_or_path: str | Path) -> Path:
    """The file of a card argument.

    An argument with a path separator or ending in ``.toml`` is a path and must be an
    existing ``.toml`` file; anything else is the name of a shipped card (``full_g16``).
    Nothing falls back: a missing path, a file without the ``.toml`` suffix and an
    unknown name are each a one-line :class:`CardError`."""
    text = str(name_or_path)
    p = Path(text)
    seps = {"/", os.sep} | ({os.altsep} if os.altsep else set())
    if any(s in text for s in seps) or text.endswith(".toml"):
        if not p.exists():
            raise CardError(f"no card file '{text}': it does not exist")
        if not p.is_file():
            raise CardError(f"card '{text}' is not a file")
        if p.suffix != ".toml":
            raise CardError(f"card '{text}' is not a card file: card files end in .toml")
        return p
    cand = builtin_cards_dir() / f"{text}.toml"
    if cand.is_file():
        return cand
    if p.exists():
        raise CardError(f"card '{text}' is not a shipped card, and the file or folder of that name is no card file: "
                        "card files end in .toml")
    raise CardError(f"no card '{text}' (neither a .toml file nor a shipped card: {_shipped_names()})")


def _read_card_file(path: Path) -> dict:
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as err:
        raise CardError(f"{path}: not UTF-8 text (byte {err.start}: {err.reason}); card files are UTF-8 TOML") from None
    except OSError as err:
        raise CardError(f"{path}: cannot read the card ({err.strerror or err})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise CardError(f"{path}: not valid TOML ({err})") from None


def prior_scale(card: dict, name: str) -> float:
    """The scale of prior ``priors.<name>`` in its card unit: ``priors.pm`` with
    ``population = true`` takes the synthetic field's population rms per component
    (:func:`physics.catalogue.pm_component_rms`; with a catalogue, ``scenario.catalogue``,
    there is no scenario population and ``scale`` applies), every other prior its ``scale``."""
    q = card["priors"][name]
    if q.get("population", False) and not card["scenario"]["catalogue"]:
        sc = card["scenario"]
        return pm_component_rms(sc["pm_median_masyr"], sc["pm_sigma_ln"], sc["pm_max_masyr"])
    return q["scale"]


def ac_cal_by_prior(card: dict) -> bool:
    """Whether the AF AC calibration is regularised by its prior rather than by gauge
    constraints: with 1-D faint AF windows (``observations.model`` other than ``"all_2d"``) and
    a proper ``priors.cal``.  Only the G < 13 stars then measure AF AC (a median of ~7 per AF
    CCD on the default card, 2 on the worst rows), so many AC coefficients are nearly or wholly
    unseen by the data: the prior, whose scales per degree are the simulated population's on
    the default card (``model.cal_prior_degree_factors``), fixes them, with honest z-scores
    because the truth is drawn from it (docs/gauge.md)."""
    return card["observations"]["model"] != "all_2d" and card["priors"]["cal"]["family"] != "flat"


def load_card(name_or_path: str | Path | None = None, overrides: list[str] | dict | None = None) -> dict:
    """Load a card file or shipped card (``None``: the default card, ``default.toml``),
    merged over the schema :data:`DEFAULTS`, with ``overrides`` (see :func:`override`)
    applied; validated."""
    path = resolve_card_path("default" if name_or_path is None else name_or_path)
    data = _read_card_file(path)
    card = copy.deepcopy(DEFAULTS)
    _merge(card, data)
    if "name" not in data:
        card["name"] = path.stem
    cat = card["scenario"]["catalogue"]
    if isinstance(cat, str) and cat and not Path(cat).expanduser().is_absolute():  # relative to the card's folder
        card["scenario"]["catalogue"] = str(path.resolve().parent / Path(cat).expanduser())
    return override(card, overrides)


def default_card(overrides: list[str] | dict | None = None) -> dict:
    """The default card: the shipped ``default.toml`` (with ``overrides``)."""
    return load_card(None, overrides)


def card_from_dict(data: dict) -> dict:
    """Validate a complete card, or a partial one merged over the schema :data:`DEFAULTS`
    (a recorded card, a test's small scenario)."""
    card = copy.deepcopy(DEFAULTS)
    _merge(card, data)
    return validate(card)


_TOML_ESCAPES = {'"': '\\"', "\\": "\\\\", "\n": "\\n", "\t": "\\t", "\r": "\\r"}


def dumps(card: dict) -> str:
    """The card as TOML text (what is recorded in output files)."""
    lines: list[str] = []

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):  # a TOML basic string: escape quotes, backslashes, control characters
            return '"' + "".join(_TOML_ESCAPES.get(ch) or (f"\\u{ord(ch):04x}" if ord(ch) < 0x20 or ord(ch) == 0x7F
                                                           else ch) for ch in v) + '"'
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    def emit(table: dict, prefix: str):
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
        if prefix and scalars:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {val(v)}")
        if scalars:
            lines.append("")
        for k, v in table.items():
            if isinstance(v, dict):
                emit(v, f"{prefix}.{k}" if prefix else k)

    emit(card, "")
    return "\n".join(lines).rstrip() + "\n"


def loads(text: str) -> dict:
    """Parse a card recorded by :func:`dumps` (as stored in a simulation file)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise CardError(f"recorded card is not valid TOML ({err})") from None
    return card_from_dict(data)
