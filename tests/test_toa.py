"""foxhunt toa: SigMF recordings -> TOAs with their own sigmas (foxhunt.signal).

Recordings are written with the `sigmf` package from known waveforms and noise at known fractional
delays (FFT phase ramp), and must pass sigmf's validation. Statistical checks are seeded and state
their tolerance: the standard deviation of errors / reported sigma over T trials is within
[0.9, 1.2] (for a true 1, the estimate's relative standard deviation is 1 / sqrt(2 T): 4 % at T = 300).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from _flight import invoke
from foxhunt.flight import gpstime
from foxhunt.signal import correlation, sigmf_io, synth, toa
from foxhunt.signal.sigmf_io import Recording, Segment

sigmf = pytest.importorskip("sigmf")

FS = 2e6
FC = 433.92e6
T0 = 1_450_000_000_000_000_123  # GPS ns of the first sample of UAV 1's recording (2025-12)


def _rec(x: np.ndarray, t0: int = T0) -> Recording:
    return Recording(Path("mem"), x.astype(np.complex64), FS, FC, "cf32_le", [Segment(0, len(x), t0)])


def _write(tmp: Path, name: str, x: np.ndarray, t0: int | list[int] = T0, **kw) -> Path:
    return sigmf_io.write_recording(tmp / name, x, kw.pop("rate", FS), kw.pop("freq", FC), t0, **kw)


def _valid(meta: Path) -> None:
    rec = sigmf.fromfile(str(meta))
    rec.validate()  # raises on a schema or hash error


# --------------------------------------------------------------------------- reading


def test_datetime_is_read_exactly_to_the_ns_on_gps_time():
    assert sigmf_io.parse_datetime("1980-01-06T00:00:00Z") == 0
    # 2026: Unix - 315964800 + 18 leap seconds, the fraction kept to the ns
    unix = 1_797_897_600  # date -u -d 2026-12-22 +%s
    assert sigmf_io.parse_datetime("2026-12-22T00:00:00.000000001Z") == (unix - 315_964_800 + 18) * 10**9 + 1
    assert sigmf_io.datetime_text(sigmf_io.parse_datetime("2026-12-22T10:30:00.123456789Z")) == (
        "2026-12-22T10:30:00.123456789Z"
    )
    with pytest.raises(ValueError):
        sigmf_io.parse_datetime("2026-12-22 10:30")


@pytest.mark.parametrize("datatype", ["cf32_le", "ci16_le"])
def test_a_written_recording_validates_and_reads_back(tmp_path, datatype):
    rng = np.random.default_rng(0)
    x = synth.noise(5000, rng, 0.05)
    meta = _write(tmp_path, "r", x, datatype=datatype)
    _valid(meta)
    rec = sigmf_io.read_recording(meta)
    assert rec.datatype == datatype and rec.sample_rate == FS and rec.frequency == FC
    assert rec.segments == [Segment(0, 5000, T0)]
    tol = 1e-6 if datatype == "cf32_le" else 2**-15
    np.testing.assert_allclose(rec.samples, x, atol=tol)
    assert rec.time_ns(2000.5) == T0 + 1_000_250  # 2000.5 samples at 2 MS/s


# --------------------------------------------------------------------------- numerics


def test_rms_bandwidth_and_the_bound_in_closed_form():
    # a flat spectrum over |f| < W/2 has B_rms = W / sqrt(12)
    n = 4096
    p = (np.abs(np.fft.fftfreq(n)) < 0.25).astype(float)
    assert correlation.rms_bandwidth(p, FS) == pytest.approx(0.5 * FS / np.sqrt(12), rel=1e-3)
    assert float(correlation.crb_sigma(1e5, 100.0)) == pytest.approx(1 / (2 * np.pi * 1e5 * np.sqrt(200)))


@pytest.mark.parametrize("method", correlation.PEAK_METHODS)
def test_sub_sample_peaks_of_a_noiseless_delay(method):
    rng = np.random.default_rng(1)
    s = synth.pn_burst(512, rng)
    x = synth.place(2048, s, 300.37)
    z = np.fft.fft(x) * np.conj(np.fft.fft(s, 2048))
    tau = correlation.refine_peak(z, 300, method)
    # sinc and the upsampled FFT are near exact; the parabola is biased by the peak's shape
    assert abs(tau - 300.37) < {"sinc": 1e-6, "upsample": 2e-3, "parabolic": 0.1}[method]


def _mf_errors(snr_db: float, trials: int, seed: int, offset_hz: float = 0.0) -> tuple[np.ndarray, np.ndarray, int]:
    """Errors [s] and sigmas [s] of the matched filter on one burst (L = 500) in 20000 samples of
    noise, at SNR after integration snr_db; and how many bursts were not passed on."""
    rng = np.random.default_rng(seed)
    length, n = 500, 20000
    w = synth.pn_burst(length, rng)
    amp = np.sqrt(10 ** (snr_db / 10) / length)  # E / N0 = amp^2 L at unit noise power
    errs, sigmas, missed = [], [], 0
    for _ in range(trials):
        d = rng.uniform(1000, n - length - 1000)
        x = synth.place(n, w, d, offset_hz / FS, amp * np.exp(2j * np.pi * rng.uniform())) + synth.noise(n, rng)
        ms, _ = toa.matched_filter_toas(_rec(x), w, toa.Settings(), 1)
        if not ms:
            missed += 1
            continue
        m = max(ms, key=lambda m: m.snr)
        errs.append((m.toa_ns - T0) * 1e-9 - d / FS)
        sigmas.append(m.sigma)
    return np.array(errs), np.array(sigmas), missed


@pytest.mark.parametrize("snr_db", [18.0, 24.0, 30.0])
def test_matched_filter_sigma_is_calibrated_above_the_threshold(snr_db):
    # with a carrier offset of 400 Hz (found by the fine offset estimate); errors are quantised to the
    # ns by toa.csv's text: well below the sigmas here (> 2 ns)
    errs, sigmas, missed = _mf_errors(snr_db, 300, seed=int(snr_db), offset_hz=400.0)
    assert missed == 0
    ratio = np.std(errs / sigmas)
    assert 0.9 <= ratio <= 1.2, ratio
    assert abs(np.mean(errs / sigmas)) < 0.2  # unbiased
    # and the RMSE is the Cramér-Rao bound at the true SNR (the same burst as _mf_errors draws first)
    w = synth.pn_burst(500, np.random.default_rng(int(snr_db)))
    crb = correlation.crb_sigma(correlation.rms_bandwidth(np.abs(np.fft.fft(w, 2000)) ** 2, FS), 10 ** (snr_db / 10))
    assert 0.85 <= np.sqrt(np.mean(errs**2)) / crb <= 1.2


def test_a_burst_below_the_threshold_is_left_out_never_passed_on_with_a_small_sigma():
    _, sigmas, missed = _mf_errors(8.0, 40, seed=3)
    assert missed >= 30  # an 8 dB burst is rarely (by its noise) estimated above min_snr_db = 15 dB
    # whatever passes carries at least the bound's sigma at 15 dB (the PN burst is flat over |f| < fs / 4)
    b_rms = 0.5 * FS / np.sqrt(12)
    assert np.all(sigmas >= 0.99 * correlation.crb_sigma(b_rms, 10 ** (toa.Settings().min_snr_db / 10)))


def _gcc_errors(snr_db: float, trials: int, seed: int, weighting: str = "plain", offset_hz: float = 150.0):
    """Errors [samples] and sigmas [samples] of GCC between two noisy copies (per-sample SNR snr_db) of
    band-limited noise (80 % of the band), the second delayed by a fractional delay and offset in
    carrier by offset_hz; n = 8192 samples."""
    rng = np.random.default_rng(seed)
    n, pad = 8192, 200
    settings = toa.Settings(weighting=weighting)
    bins = int(np.ceil(300.0 * 2 * n / FS))
    amp = 10 ** (snr_db / 20)
    errs, sigmas, snrs = [], [], []
    for _ in range(trials):
        s = synth.band_limited_noise(n + 2 * pad, rng)
        d = rng.uniform(-40, 40)
        x1 = amp * s[pad : pad + n] + synth.noise(n, rng)
        xj = synth.place(n + 2 * pad, s, d)[pad : pad + n]
        xj = amp * xj * np.exp(2j * np.pi * offset_hz / FS * np.arange(n)) + synth.noise(n, rng)
        tau, var, snr, _ = toa.gcc_pair(x1, xj, 100, bins, settings)
        errs.append(tau - d)
        sigmas.append(np.sqrt(var))
        snrs.append(snr)
    return np.array(errs), np.array(sigmas), np.array(snrs)


@pytest.mark.parametrize("weighting", toa.GCC_WEIGHTS)
@pytest.mark.parametrize("snr_db", [-10.0, 0.0, 10.0, 30.0])
def test_gcc_sigma_is_calibrated_with_a_doppler_offset(snr_db, weighting):
    """Both weightings: PHAT picks the integer lag, the fraction and its sigma are plain's (PHAT's own
    first-order sigma was up to 5x too small)."""
    errs, sigmas, snrs = _gcc_errors(snr_db, 300, seed=100 + int(snr_db), weighting=weighting)
    above = 10 * np.log10(snrs) >= toa.Settings().min_snr_db  # what the command passes on
    assert above.mean() > 0.5  # at -10 dB per sample about a quarter of 8192-sample windows fall below it
    ratio = np.std(errs[above] / sigmas[above])
    assert 0.9 <= ratio <= 1.2, ratio


# --------------------------------------------------------------------------- the command


def _bursts_scene(tmp: Path, n_uav: int, seed: int = 7, reflection: bool = False):
    """n_uav recordings (cf32_le) of 3 bursts each at known fractional arrival times, a carrier offset of
    300 Hz, 0 dB... per sample SNR -5 dB (25 dB after integration); UAV 2 with a two-ray reflection
    (20 samples later, half the amplitude) if asked. Returns (meta paths, waveform path, true TOAs
    [ns after T0] (bursts, uavs))."""
    rng = np.random.default_rng(seed)
    length, n = 1000, 120_000
    w = synth.pn_burst(length, rng)
    np.save(tmp / "burst.npy", w)
    starts = [T0, T0 + 3_000_000 + 17, T0 - 2_000_000 + 5][:n_uav]  # the recordings start at different times
    truth = np.zeros((3, n_uav))
    metas = []
    amp = 10 ** (-5 / 20)
    for u in range(n_uav):
        x = synth.noise(n, rng)
        for b in range(3):
            arrival = 10_000_000 + b * 15_000_000 + rng.uniform(-30_000, 30_000)  # ns after T0
            truth[b, u] = arrival
            d = (arrival - (starts[u] - T0)) * 1e-9 * FS
            x += synth.place(n, w, d, 300.0 / FS, amp * np.exp(2j * np.pi * rng.uniform()))
            if reflection and u == 1:
                x += synth.place(n, w, d + 20, 300.0 / FS, 0.5 * amp * np.exp(2j * np.pi * rng.uniform()))
        metas.append(_write(tmp, f"uav{u + 1}", x, starts[u]))
    return metas, tmp / "burst.npy", truth


def _read_csv(path: Path) -> tuple[str, list[list[str]]]:
    lines = path.read_text(encoding="utf-8").splitlines()
    return lines[0], [line.split(",") for line in lines[1:]]


@pytest.mark.parametrize("n_uav", [2, 3])
def test_toa_with_a_waveform_gives_absolute_toas_within_their_sigmas(tmp_path, n_uav):
    metas, burst, truth = _bursts_scene(tmp_path, n_uav, reflection=n_uav == 3)
    for m in metas:
        _valid(m)
    out = tmp_path / "out"
    code, stdout, err = invoke(["toa", *map(str, metas), "--waveform", str(burst), "--out", str(out)])
    assert code == 0, err
    header, rows = _read_csv(out / "toa.csv")
    assert header == "gps_time,uav,toa,sigma_toa,snr_db"
    assert len(rows) == 3 * n_uav
    z = []
    for r in rows:
        gps_time, uav, t, sigma = gpstime.seconds(r[0]), int(r[1]), gpstime.seconds(r[2]), float(r[3])
        assert len(r[2].split(".")[1]) <= 9  # decimal text to the ns
        got = gpstime.to_ns(t) - T0
        b = int(np.argmin(np.abs(truth[:, uav - 1] - got)))
        assert gps_time <= t
        err_ns = got - truth[b, uav - 1]
        z.append(err_ns * 1e-9 / sigma)
        assert 1e-10 < sigma < 1e-7
    # the reflection 20 samples behind the direct path (UAV 2 of 3) leaves it within the sigmas too
    assert np.max(np.abs(z)) < 5
    summary = json.loads((out / "toa.json").read_text())
    assert summary["method"]["name"] == "matched_filter"
    assert summary["rows"] == 3 * n_uav and summary["emissions"] == 3
    assert summary["detections_per_uav"] == [3] * n_uav
    assert summary["dropped_total"] == 0
    assert "toa.csv" in stdout


def test_toa_without_a_waveform_gives_delays_relative_to_uav_1(tmp_path):
    rng = np.random.default_rng(11)
    n, pad = 100_000, 1000
    s = synth.band_limited_noise(n + 2 * pad, rng)
    delay = [0.0, 23.37, -41.81]  # samples of UAV j behind UAV 1
    metas = []
    for u, d in enumerate(delay):
        x = synth.place(n + 2 * pad, s, d)[pad : pad + n] * np.exp(2j * np.pi * 100.0 * u / FS * np.arange(n))
        metas.append(_write(tmp_path, f"u{u}", 0.5 * x + synth.noise(n, rng), T0, datatype="ci16_le"))
    out = tmp_path / "out"
    code, _, err = invoke(["toa", *map(str, metas), "--out", str(out)])
    assert code == 0, err
    _, rows = _read_csv(out / "toa.csv")
    by_window: dict[str, dict[int, tuple[int, float]]] = {}
    for r in rows:
        by_window.setdefault(r[0], {})[int(r[1])] = (gpstime.to_ns(gpstime.seconds(r[2])), float(r[3]))
    assert len(by_window) == 5  # 5 windows of 10 ms in 50 ms
    for tag, w in by_window.items():
        assert gpstime.to_ns(gpstime.seconds(tag)) == w[1][0] and w[1][1] == 0.0  # UAV 1: the reference
        for j in (2, 3):
            dt = (w[j][0] - w[1][0]) * 1e-9
            assert abs(dt - delay[j - 1] / FS) < 5 * w[j][1] + 1e-9
    summary = json.loads((out / "toa.json").read_text())
    assert summary["method"]["name"] == "gcc" and summary["method"]["weighting"] == "plain"


# --------------------------------------------------------------------------- bad input


def _good_pair(tmp: Path, n: int = 20_000, **second) -> list[Path]:
    rng = np.random.default_rng(5)
    a = _write(tmp, "a", synth.noise(n, rng))
    b = _write(tmp, "b", synth.noise(n, rng), second.pop("t0", T0), **second)
    return [a, b]


def _refused(tmp: Path, metas: list[Path], *more: str) -> str:
    out = tmp / "out"
    out.mkdir(exist_ok=True)
    (out / "keep.txt").write_text("before")
    code, stdout, err = invoke(["toa", *map(str, metas), *more, "--out", str(out)])
    assert code == 2
    assert stdout == "" and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]  # --out as it was
    return err


def test_refuses_sample_rates_that_differ(tmp_path):
    metas = _good_pair(tmp_path, rate=2.4e6)
    err = _refused(tmp_path, metas)
    assert "b.sigmf-meta" in err and "sample rate" in err


def test_refuses_centre_frequencies_that_differ(tmp_path):
    metas = _good_pair(tmp_path, freq=FC + 1e3)
    err = _refused(tmp_path, metas)
    assert "b.sigmf-meta" in err and "centre frequency" in err


def test_refuses_a_recording_without_datetime(tmp_path):
    metas = _good_pair(tmp_path)
    meta = json.loads(metas[1].read_text())
    del meta["captures"][0]["core:datetime"]
    metas[1].write_text(json.dumps(meta))
    err = _refused(tmp_path, metas)
    assert "b.sigmf-meta" in err and "core:datetime" in err


def test_refuses_recordings_that_overlap_nowhere(tmp_path):
    metas = _good_pair(tmp_path, t0=T0 + 10**9)  # 1 s later, 10 ms long
    err = _refused(tmp_path, metas)
    assert "b.sigmf-meta" in err and "overlaps" in err


def test_refuses_a_truncated_data_file(tmp_path):
    metas = _good_pair(tmp_path)
    data = metas[1].with_name("b.sigmf-data")
    data.write_bytes(data.read_bytes()[:-3])
    err = _refused(tmp_path, metas)
    assert "b.sigmf-meta" in err and "truncated" in err


def test_refuses_non_finite_samples(tmp_path):
    rng = np.random.default_rng(5)
    x = synth.noise(20_000, rng)
    x[1234] = np.nan
    metas = [_write(tmp_path, "a", synth.noise(20_000, rng)), _write(tmp_path, "b", x)]
    err = _refused(tmp_path, metas)
    assert "b.sigmf-meta" in err and "non-finite" in err and "1234" in err


def test_refuses_a_waveform_longer_than_the_recording(tmp_path):
    metas = _good_pair(tmp_path, n=2000)
    np.save(tmp_path / "w.npy", synth.pn_burst(4000, np.random.default_rng(0)))
    err = _refused(tmp_path, metas, "--waveform", str(tmp_path / "w.npy"))
    assert "a.sigmf-meta" in err and "longer than the recording" in err


# --------------------------------------------------------------------------- into ingest


def test_ingest_reads_toa_csv_with_time_base_gps(tmp_path):
    """toa.csv goes into `foxhunt ingest --time-base gps` as it is (SPEC section 8): the TOAs are
    absolute GPS times within 1 s of gps_time, and each UAV's reception instant is its toa."""
    pytest.importorskip("pymavlink")
    import test_ingest as ti

    t_start = ti.T0 + 20 * gpstime.NS  # the recordings start 20 s into the synthetic flight
    rng = np.random.default_rng(3)
    w = synth.pn_burst(1000, rng)
    burst = tmp_path / "burst.npy"
    np.save(burst, w)
    n = 120_000
    arrivals = [10_000_000.0, 10_000_000.0 + 12_345.6]  # ns after t_start: UAV 2 hears it 12.3456 us later
    metas = []
    for u, arrival in enumerate(arrivals):
        x = synth.noise(n, rng) + synth.place(n, w, arrival * 1e-9 * FS, 0.0, 0.5)
        metas.append(_write(tmp_path, f"f{u}", x, t_start))
    out = tmp_path / "toa"
    code, _, err = invoke(["toa", *map(str, metas), "--waveform", str(burst), "--out", str(out)])
    assert code == 0, err
    logs = []
    for u, (dlat, dlon) in enumerate([(1e-4, 0.0), (0.0, 1e-4)]):
        line = ti.Line(47.0 + 0.01 * u, 8.0, 500.0, dlat, dlon, 0.0)
        logs.append(ti.write_tlog(tmp_path / f"uav{u + 1}.tlog", line.t, line.lat_e7, line.lon_e7, line.h * 1000))
    flight = tmp_path / "flight"
    code, _, err = invoke(
        [
            "ingest",
            str(out / "toa.csv"),
            "--uav-log",
            str(logs[0]),
            "--uav-log",
            str(logs[1]),
            "--time-base",
            "gps",
            "--out",
            str(flight),
        ]
    )
    assert code == 0, err
    header, rows = _read_csv(flight / "log.csv")
    assert header.split(",") == ["time", "uav", "lat", "lon", "alt", "toa", "sigma_toa"] and len(rows) == 2
    tdoa = float(rows[1][5]) - float(rows[0][5])
    _, toas = _read_csv(out / "toa.csv")
    assert [float(r[6]) for r in rows] == [float(t[3]) for t in toas]  # each row's sigma carried as it is
    assert json.loads((flight / "ingest.json").read_text())["sigma_toa"] == "carried per row"
    sigma = np.hypot(float(toas[0][3]), float(toas[1][3]))  # a 24 dB burst: some 24 ns each
    assert abs(tdoa - 12_345.6e-9) < 4 * sigma


# --------------------------------------------------------------------------- sigma_toa per row into locate


def _row_sigma_log(sigmas: list[float] | None, n_uav: int = 3):
    """A flight log of 6 emissions from n_uav UAVs (exact TOAs of an emitter at (6000, 8000) m), with a
    sigma_toa column of `sigmas` (one per UAV) or none."""
    from foxhunt import geodesy
    from foxhunt.flight import flightlog

    origin = geodesy.Origin(47.0, 8.0, 400.0)
    header = ["time", "uav", "lat", "lon", "alt", "toa"] + (["sigma_toa"] if sigmas is not None else [])
    rows = [header]
    for k in range(6):
        for i in range(n_uav):
            x, y, z = 1500.0 * i + 200.0 * k, -300.0 * i + 150.0 * k * (i - 1), 1000.0
            lat, lon, alt = (float(v) for v in geodesy.to_geodetic(x, y, z, origin))
            toa = float(np.sqrt((6000.0 - x) ** 2 + (8000.0 - y) ** 2 + z**2) / 299_792_458.0)
            rows.append([repr(float(k)), str(i + 1), repr(lat), repr(lon), repr(alt), repr(toa)])
            if sigmas is not None:
                rows[-1].append(repr(float(sigmas[i])))
    return flightlog.parse_rows(rows, n_uav), origin


def _locate(sigmas, sigma_toa=1e-8, n_uav=3):
    from foxhunt.flight import flightlog

    log, origin = _row_sigma_log(sigmas, n_uav)
    return flightlog.locate(log, origin, np.array([5000.0, 5000.0]), 9e6 * np.eye(2), sigma_toa, estimator="ekf")


def test_equal_row_sigmas_are_the_scalar_sigma_and_others_change_r():
    plain = _locate(None)
    same = _locate([1e-8] * 3, sigma_toa=5e-9)  # the rows' sigmas win over the scalar
    np.testing.assert_allclose(same.mean, plain.mean, rtol=0, atol=1e-6)
    np.testing.assert_allclose(same.cov, plain.cov, rtol=1e-9)
    # GCC's rows (UAV 1 the reference at 0, each pair's error at UAV j): for two UAVs R = 2 (c s)^2 either way
    two = _locate(None, n_uav=2)
    gcc = _locate([0.0, np.sqrt(2) * 1e-8], n_uav=2)
    np.testing.assert_allclose(gcc.cov, two.cov, rtol=1e-9)
    # for three the differences no longer share UAV 1's noise: another R, another covariance
    gcc3 = _locate([0.0, np.sqrt(2) * 1e-8, np.sqrt(2) * 1e-8])
    assert not np.allclose(gcc3.cov, plain.cov, rtol=1e-3)
    # twice the sigma: the covariance near four times (the 3 km prior weighs little after 6 emissions)
    wide = _locate([2e-8] * 3)
    assert 3.5 < np.trace(wide.cov) / np.trace(plain.cov) < 4.01


def test_a_sigma_toa_out_of_range_is_refused():
    from foxhunt.flight import flightlog  # the log's line names it

    bad = [["time", "uav", "lat", "lon", "alt", "toa", "sigma_toa"], ["0", "1", "47", "8", "400", "0", "-1e-9"]]
    bad.append(["0", "2", "47.01", "8", "400", "0", "1e-9"])
    with pytest.raises(flightlog.LogError, match="sigma_toa"):
        flightlog.parse_rows(bad, 2)


def test_a_second_capture_counts_from_its_own_datetime(tmp_path):
    """Two captures (a gap in the recording): a burst in the second is timed from the second's core:datetime."""
    rng = np.random.default_rng(21)
    w = synth.pn_burst(1000, rng)
    np.save(tmp_path / "w.npy", w)
    n1, n2 = 40_000, 60_000
    second = T0 + 5_000_000_017  # 5 s later (the receiver was off in between)
    metas = []
    for u, d in enumerate([20_000.25, 20_030.75]):  # samples into the second capture
        x = np.concatenate([synth.noise(n1, rng), synth.noise(n2, rng) + synth.place(n2, w, d, 0.0, 1.0)])
        metas.append(_write(tmp_path, f"c{u}", x, [T0, second], starts=[0, n1]))
        _valid(metas[-1])
    res = toa.toa(metas, tmp_path / "w.npy", toa.Settings())
    assert [m.uav for _, m in res.rows] == [1, 2]
    for (_, m), d in zip(res.rows, [20_000.25, 20_030.75]):
        assert abs((m.toa_ns - second) - d / FS * 1e9) < 5 * m.sigma * 1e9 + 1  # ns after the second capture
