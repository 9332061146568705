"""The EMG pipeline: causal band-pass, RMS envelopes, per-tick features and calibration."""

from __future__ import annotations

import json

import numpy as np
import pytest
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from kneeclinic import emg
from kneeclinic.api import EMG_RATE_HZ
from kneeclinic.emg import (
    CalibrationError,
    CausalBandpass,
    EmgCalibration,
    EmgPipeline,
    TickRms,
    WindowedRms,
    bandpass_causal,
    bandpass_zero_phase_offline,
    causal_tick_rms,
    design_bandpass,
    tick_rms,
    window_rms,
)

FS = EMG_RATE_HZ


def _signal(n: int, seed: int = 0, offset_uv: float = 35.0) -> np.ndarray:
    """Broadband noise with a DC offset per channel, like a raw electrode signal."""
    rng = np.random.default_rng(seed)
    return rng.standard_normal((n, 2)) * np.array([20.0, 12.0]) + np.array([offset_uv, -offset_uv / 2])


def _sine(freq_hz: float, amplitude: float, n: int) -> np.ndarray:
    t = np.arange(n) / FS
    wave = amplitude * np.sin(2 * np.pi * freq_hz * t)
    return np.column_stack([wave, 0.5 * wave])


def _chunks(x: np.ndarray, sizes: list[int]) -> list[np.ndarray]:
    """Split x by the given sizes (cycled), covering it entirely."""
    out, i, k = [], 0, 0
    while i < len(x):
        size = sizes[k % len(sizes)]
        out.append(x[i : i + size])
        i += size
        k += 1
    return out


chunk_sizes = st.lists(st.integers(min_value=0, max_value=97), min_size=1, max_size=12).filter(lambda s: any(s))


# ---------------------------------------------------------------------------- design


def test_design_is_two_sections_order_two_per_edge() -> None:
    sos = design_bandpass()
    assert sos.shape == (2, 6)  # 4th-order band-pass = 2nd-order high-pass + 2nd-order low-pass
    reference = scipy.signal.butter(2, [20, 450], btype="band", fs=FS, output="sos")
    np.testing.assert_array_equal(sos, reference)
    _, h = scipy.signal.freqz_sos(sos, worN=[20.0, 450.0], fs=FS)
    np.testing.assert_allclose(np.abs(h), 1 / np.sqrt(2), rtol=1e-6)  # -3 dB at both cut-offs


def test_design_rejects_bad_band() -> None:
    with pytest.raises(ValueError, match="band"):
        design_bandpass(band_hz=(450.0, 20.0))
    with pytest.raises(ValueError, match="fs/2"):
        design_bandpass(band_hz=(20.0, 1000.0))


# ------------------------------------------------------------------- chunked filter


@pytest.mark.parametrize("initial", ["first-sample", "zeros"])
@pytest.mark.parametrize("fast_kernel", [True, False])
@given(sizes=chunk_sizes, seed=st.integers(0, 2**16))
@settings(max_examples=40, deadline=None, derandomize=True)
def test_chunked_filter_equals_one_shot_sosfilt(initial: str, fast_kernel: bool, sizes: list[int], seed: int) -> None:
    x = _signal(701, seed)
    filt = CausalBandpass(initial=initial, fast_kernel=fast_kernel)  # type: ignore[arg-type]
    zi = filt.initial_state(x[0])
    expected, zf = scipy.signal.sosfilt(filt.sos, x, axis=0, zi=zi)
    got = np.concatenate([filt.process(c) for c in _chunks(x, sizes)], axis=0)
    assert got.shape == x.shape
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(filt.state, zf, rtol=0, atol=1e-9)


def test_zero_length_chunks_change_nothing() -> None:
    x = _signal(200, 3)
    a, b = CausalBandpass(), CausalBandpass()
    out_a = a.process(x)
    parts = [b.process(np.empty((0, 2))), b.process(x[:1]), b.process(np.empty((0,))), b.process(x[1:])]
    np.testing.assert_allclose(np.concatenate(parts), out_a, rtol=0, atol=1e-12)


def test_first_sample_priming_removes_the_dc_transient() -> None:
    x = np.full((400, 2), 250.0)  # a pure electrode offset
    assert np.max(np.abs(CausalBandpass(initial="first-sample").process(x))) < 1e-9
    assert np.max(np.abs(CausalBandpass(initial="zeros").process(x))) > 50.0


def test_reset_restarts_the_filter() -> None:
    x = _signal(300, 4)
    filt = CausalBandpass()
    first = filt.process(x)
    filt.reset()
    np.testing.assert_array_equal(filt.process(x), first)


def test_filter_rejects_wrong_shape() -> None:
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        CausalBandpass().process(np.zeros((10, 3)))


# ----------------------------------------------------------------------- frequency


@pytest.mark.parametrize(
    ("freq_hz", "low", "high"),
    [(5.0, 0.0, 0.1), (100.0, 0.97, 1.03), (800.0, 0.0, 0.1)],
)
def test_bandpass_attenuates_out_of_band_and_passes_in_band(freq_hz: float, low: float, high: float) -> None:
    x = _sine(freq_hz, 100.0, 4 * FS)
    y = bandpass_causal(x, initial="zeros")
    settled = slice(FS, None)  # skip the first second
    gain = np.sqrt(np.mean(y[settled] ** 2, axis=0)) / np.sqrt(np.mean(x[settled] ** 2, axis=0))
    assert np.all((low <= gain) & (gain <= high)), gain


def test_zero_phase_offline_variant_has_no_lag_and_is_separate() -> None:
    x = _sine(100.0, 50.0, 2 * FS)
    y = bandpass_zero_phase_offline(x)
    middle = slice(FS // 2, 3 * FS // 2)
    np.testing.assert_allclose(y[middle], x[middle], atol=0.5)  # in band, no phase shift
    assert not np.allclose(bandpass_causal(x)[middle], x[middle], atol=0.5)  # the causal one lags


# ----------------------------------------------------------------------------- RMS


def test_window_rms_of_a_known_sine() -> None:
    # 100 Hz at 2000 Hz: exactly one period per 20-sample window, RMS = A / sqrt(2)
    x = _sine(100.0, 10.0, 400)
    rms = window_rms(x)
    assert rms.shape == (20, 2)
    np.testing.assert_allclose(rms[:, 0], 10.0 / np.sqrt(2), rtol=1e-12)
    np.testing.assert_allclose(rms[:, 1], 5.0 / np.sqrt(2), rtol=1e-12)
    np.testing.assert_allclose(tick_rms(x), 10.0 / np.sqrt(2) * np.array([[1.0, 0.5]] * 10), rtol=1e-12)


def test_window_rms_drops_a_partial_window() -> None:
    assert window_rms(np.ones((59, 2))).shape == (2, 2)
    assert window_rms(np.ones((19, 2))).shape == (0, 2)


def test_pipeline_rms_of_a_sine_after_settling() -> None:
    pipe = EmgPipeline()
    x = _sine(100.0, 40.0, FS)
    results = [pipe.process_tick(c) for c in _chunks(x, [40])]
    tick = np.array([r.tick_rms_uv for r in results[10:]])
    np.testing.assert_allclose(tick[:, 0], 40.0 / np.sqrt(2), rtol=0.01)
    np.testing.assert_allclose(tick[:, 1], 20.0 / np.sqrt(2), rtol=0.01)
    rms100 = np.concatenate([r.rms_100hz_uv for r in results[10:]])
    assert rms100.shape == (2 * len(results[10:]), 2)
    np.testing.assert_allclose(rms100[:, 0], 40.0 / np.sqrt(2), rtol=0.01)


@given(sizes=chunk_sizes, seed=st.integers(0, 2**16))
@settings(max_examples=60, deadline=None, derandomize=True)
def test_chunked_rms_equals_whole_signal_rms(sizes: list[int], seed: int) -> None:
    x = _signal(613, seed)
    windower = WindowedRms()
    got = np.concatenate([windower.process(c) for c in _chunks(x, sizes)], axis=0)
    np.testing.assert_allclose(got, window_rms(x), rtol=0, atol=1e-9)
    assert windower.pending_samples == 613 % 20
    assert windower.windows_emitted == 613 // 20


@given(sizes=chunk_sizes, seed=st.integers(0, 2**16))
@settings(max_examples=60, deadline=None, derandomize=True)
def test_pipeline_chunked_equals_one_shot(sizes: list[int], seed: int) -> None:
    """Filter, 100 Hz RMS and tick RMS through process_tick with jittery tick sizes."""
    x = _signal(777, seed)
    filtered = bandpass_causal(x)
    pipe = EmgPipeline(EmgCalibration([1.0, 1.0], [50.0, 40.0]))
    seen = 0
    out_filtered, out_rms = [], []
    for chunk in _chunks(x, sizes):
        result = pipe.process_tick(chunk)
        out_filtered.append(result.filtered_uv)
        out_rms.append(result.rms_100hz_uv)
        seen += len(chunk)
        assert result.n_samples == len(chunk)
        assert result.stale == (len(chunk) == 0)
        window = filtered[max(0, seen - 40) : seen]
        expected_tick = np.sqrt(np.mean(window**2, axis=0)) if seen else np.zeros(2)  # nothing yet: rest
        np.testing.assert_allclose(result.tick_rms_uv, expected_tick, rtol=0, atol=1e-9)
        np.testing.assert_allclose(result.features, pipe.calibration.normalise(expected_tick), atol=1e-9)
    np.testing.assert_allclose(np.concatenate(out_filtered), filtered, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.concatenate(out_rms), window_rms(filtered), rtol=0, atol=1e-9)
    assert pipe.samples_total == 777
    assert pipe.rms_windows_total == 777 // 20


def test_nominal_ticks_give_the_tick_rms_of_each_block() -> None:
    x = _signal(40 * 30, 5)
    pipe = EmgPipeline()
    got = np.array([pipe.process_tick(c).tick_rms_uv for c in _chunks(x, [40])])
    np.testing.assert_allclose(got, causal_tick_rms(x), rtol=0, atol=1e-9)


def test_jittery_ticks_keep_a_20ms_window() -> None:
    x = _signal(40 * 10, 6)
    filtered = bandpass_causal(x)
    pipe = EmgPipeline()
    pipe.process_tick(x[:38])
    result = pipe.process_tick(x[38:80])  # 42 samples
    assert result.n_samples == 42
    np.testing.assert_allclose(result.tick_rms_uv, np.sqrt(np.mean(filtered[40:80] ** 2, axis=0)), atol=1e-9)


def test_empty_tick_repeats_the_last_value_flagged() -> None:
    pipe = EmgPipeline(EmgCalibration([2.0, 2.0], [60.0, 50.0]))
    first = pipe.process_tick(_signal(40, 7))
    for empty in (np.empty((0, 2)), np.empty((0,)), []):
        again = pipe.process_tick(empty)
        assert again.stale and again.n_samples == 0
        assert again.filtered_uv.shape == (0, 2) and again.rms_100hz_uv.shape == (0, 2)
        np.testing.assert_array_equal(again.tick_rms_uv, first.tick_rms_uv)
        np.testing.assert_array_equal(again.features, first.features)
    assert not first.stale


def test_empty_first_tick_reads_rest() -> None:
    pipe = EmgPipeline(EmgCalibration([2.0, 2.0], [60.0, 50.0]))
    result = pipe.process_tick(np.empty((0, 2)))
    assert result.stale
    np.testing.assert_array_equal(result.tick_rms_uv, [0.0, 0.0])
    np.testing.assert_array_equal(result.features, [0.0, 0.0])


def test_uncalibrated_features_are_nan_and_calibration_can_be_installed() -> None:
    pipe = EmgPipeline()
    result = pipe.process_tick(_signal(40, 8))
    assert np.all(np.isnan(result.features)) and np.all(np.isfinite(result.tick_rms_uv))
    pipe.set_calibration(EmgCalibration([1.0, 1.0], [100.0, 100.0]))
    assert np.all(np.isfinite(pipe.process_tick(np.empty((0, 2))).features))
    assert np.all(np.isfinite(pipe.process_tick(_signal(40, 9)).features))


def test_non_finite_samples_are_repaired_not_propagated() -> None:
    x = _signal(400, 10)
    bad = x.copy()
    bad[45, 0] = np.nan
    bad[46, 0] = np.inf
    bad[120, 1] = -np.inf
    pipe = EmgPipeline()
    results = [pipe.process_tick(c) for c in _chunks(bad, [40])]
    assert sum(r.repaired_samples for r in results) == 3
    assert all(np.all(np.isfinite(r.filtered_uv)) and np.all(np.isfinite(r.tick_rms_uv)) for r in results)
    repaired = bad.copy()
    repaired[45, 0] = repaired[46, 0] = x[44, 0]
    repaired[120, 1] = x[119, 1]  # the first sample of a tick takes the previous tick's last
    np.testing.assert_allclose(np.concatenate([r.filtered_uv for r in results]), bandpass_causal(repaired), atol=1e-9)


def test_pipeline_rejects_wrong_channel_count() -> None:
    with pytest.raises(ValueError, match=r"shape \(n, 2\)"):
        EmgPipeline().process_tick(np.zeros((40, 3)))


def test_reset_forgets_history() -> None:
    x = _signal(120, 11)
    pipe = EmgPipeline()
    a = [pipe.process_tick(c).tick_rms_uv for c in _chunks(x, [40])]
    pipe.reset()
    b = [pipe.process_tick(c).tick_rms_uv for c in _chunks(x, [40])]
    np.testing.assert_array_equal(np.array(a), np.array(b))
    assert pipe.samples_total == 120


def test_tick_rms_window_before_forty_samples_uses_what_arrived() -> None:
    tick = TickRms()
    assert tick.update(np.empty((0, 2))) is None
    np.testing.assert_allclose(tick.update(np.full((4, 2), 3.0)), [3.0, 3.0])


# --------------------------------------------------------------------- calibration


def test_normalise_maps_floor_to_zero_and_mvc_to_one() -> None:
    cal = EmgCalibration(rest_floor_uv=[4.0, 2.0], mvc_uv=[104.0, 52.0])
    np.testing.assert_allclose(cal.normalise([4.0, 2.0]), [0.0, 0.0])
    np.testing.assert_allclose(cal.normalise([104.0, 52.0]), [1.0, 1.0])
    np.testing.assert_allclose(cal.normalise([54.0, 27.0]), [0.5, 0.5])
    np.testing.assert_allclose(cal.normalise([1.0, 0.0]), [0.0, 0.0])  # below the floor clips to 0
    np.testing.assert_allclose(cal.normalise([204.0, 102.0]), [2.0, 2.0])  # above MVC is kept
    batch = cal.normalise(np.array([[4.0, 2.0], [104.0, 52.0], [54.0, 27.0]]))
    np.testing.assert_allclose(batch, [[0.0, 0.0], [1.0, 1.0], [0.5, 0.5]])
    out = cal.normalise([np.nan, 10.0])
    assert np.isnan(out[0]) and out[1] > 0
    with pytest.raises(ValueError, match="2 channels"):
        cal.normalise([1.0, 2.0, 3.0])


def test_zero_floor_is_allowed() -> None:
    np.testing.assert_allclose(EmgCalibration([0.0, 0.0], [10.0, 20.0]).normalise([5.0, 5.0]), [0.5, 0.25])


@pytest.mark.parametrize(
    ("floor", "mvc", "message"),
    [
        ([5.0, 5.0], [5.0, 50.0], r"mvc_uv of channel 0 \(rectus_femoris\).*must exceed its rest floor"),
        ([5.0, 5.0], [50.0, 4.0], r"mvc_uv of channel 1 \(biceps_femoris\).*must exceed"),
        ([np.nan, 5.0], [50.0, 50.0], r"rest_floor_uv of channel 0 .* must be finite"),
        ([5.0, 5.0], [50.0, np.inf], r"mvc_uv of channel 1 .* must be finite"),
        ([-1.0, 5.0], [50.0, 50.0], r"rest_floor_uv of channel 0 .* must be >= 0"),
        ([5.0], [50.0, 50.0], r"rest_floor_uv must hold 2 values"),
        ([5.0, 5.0], [[50.0, 50.0, 1.0]], r"mvc_uv must hold 2 values"),
        (["a", 5.0], [50.0, 50.0], r"rest_floor_uv must be 2 numbers"),
    ],
)
def test_bad_calibration_is_refused(floor: object, mvc: object, message: str) -> None:
    with pytest.raises(CalibrationError, match=message):
        EmgCalibration(rest_floor_uv=floor, mvc_uv=mvc)  # type: ignore[arg-type]


def test_calibration_round_trips_through_dict_and_json() -> None:
    cal = EmgCalibration([3.25, 2.5], [120.0, 75.5], method="test")
    data = cal.to_dict()
    assert EmgCalibration.from_dict(json.loads(json.dumps(data))) == cal
    # as h5py gives attributes back: numpy arrays and byte strings
    h5_like = {
        "rest_floor_uv": np.array(data["rest_floor_uv"]),
        "mvc_uv": np.array(data["mvc_uv"]),
        "method": b"test",
        "channels": np.array([b"rectus_femoris", b"biceps_femoris"]),
    }
    assert EmgCalibration.from_dict(h5_like) == cal
    assert cal.rest_floor_uv.flags.writeable is False


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"mvc_uv": [1.0, 2.0]}, "'rest_floor_uv' is missing"),
        ({"rest_floor_uv": [1.0, 1.0], "mvc_uv": [9.0, 9.0], "gain": 2}, "unknown calibration field"),
        ({"rest_floor_uv": [1.0, 1.0], "mvc_uv": [9.0, 9.0], "channels": ["biceps_femoris", "rectus_femoris"]}, "channels"),
        ({"rest_floor_uv": [1.0, 1.0], "mvc_uv": [0.5, 9.0]}, "must exceed"),
    ],
)
def test_from_dict_refuses_bad_data(data: dict[str, object], message: str) -> None:
    with pytest.raises(CalibrationError, match=message):
        EmgCalibration.from_dict(data)


def _recording(seconds: float, scale: tuple[float, float], seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = int(seconds * FS)
    noise = rng.standard_normal((n, 2)) * np.array(scale)
    return noise + np.array([80.0, -40.0])  # electrode offsets, removed by the filter


def test_from_recordings_uses_floor_mean_and_mvc_percentile() -> None:
    rest = _recording(3.0, (3.0, 4.0), 1)
    ext = _recording(3.0, (150.0, 20.0), 2)  # the extensor contracts, some co-contraction
    flex = _recording(3.0, (15.0, 90.0), 3)
    cal = EmgCalibration.from_recordings(rest, ext, flex)
    skip = 5  # 0.1 s settle
    np.testing.assert_allclose(cal.rest_floor_uv, causal_tick_rms(rest)[skip:].mean(axis=0))
    assert cal.mvc_uv[0] == pytest.approx(np.percentile(causal_tick_rms(ext)[skip:, 0], 95))
    assert cal.mvc_uv[1] == pytest.approx(np.percentile(causal_tick_rms(flex)[skip:, 1], 95))
    # band-limited white noise: RMS ~ sigma * sqrt(430 / 1000), the fraction of the band kept
    assert 1.7 < cal.rest_floor_uv[0] < 2.3 and 95.0 < cal.mvc_uv[0] < 130.0
    assert "p95" in cal.method
    # the live pipeline at rest then reads about 0, at MVC about 1
    pipe = EmgPipeline(cal)
    features = np.array([pipe.process_tick(c).features for c in _chunks(ext, [40])])[10:]
    assert 0.6 < np.median(features[:, 0]) < 1.05


def test_from_recordings_refuses_a_contraction_indistinguishable_from_rest() -> None:
    rest = _recording(2.0, (3.0, 3.0), 4)
    ext = _recording(2.0, (3.2, 3.0), 5)  # electrode off: nothing above rest
    flex = _recording(2.0, (3.0, 60.0), 6)
    with pytest.raises(CalibrationError, match=r"mvc-extension.*channel 0 \(rectus_femoris\).*check the electrode"):
        EmgCalibration.from_recordings(rest, ext, flex)


@pytest.mark.parametrize(
    ("which", "bad", "message"),
    [
        (0, np.zeros((100, 2)), "rest recording is too short"),
        (1, np.full((4000, 2), np.nan), "mvc-extension recording contains non-finite"),
        (2, np.zeros((4000, 3)), r"mvc-flexion recording must have shape \(n, 2\)"),
    ],
)
def test_from_recordings_refuses_bad_recordings(which: int, bad: np.ndarray, message: str) -> None:
    recordings = [_recording(2.0, (3.0, 3.0), 7), _recording(2.0, (90.0, 3.0), 8), _recording(2.0, (3.0, 90.0), 9)]
    recordings[which] = bad
    with pytest.raises(CalibrationError, match=message):
        EmgCalibration.from_recordings(*recordings)


def test_module_exports_resolve() -> None:
    for name in emg.__all__:
        assert hasattr(emg, name), name
