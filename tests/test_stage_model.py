"""The simulated stage shows each feature of its data file in a measured FRF."""

import numpy as np
import pytest

from hal.frf import design_multisine, estimate_frf
from sim_backend.experiment import SafetyLimits, run_injection, run_motion
from sim_backend.population import UnknownMachine
from sim_backend.reference_controllers import pid_lowpass
from sim_backend.stage_model import load_stage, nominal_parameters
from sim_backend.trajectory import build_task, forward_back


def _measure(nonlinear: bool):
    stage = load_stage("wb-ref")
    desc = pid_lowpass(stage, bandwidth_hz=100.0, ff=False)
    # log grid: few enough lines that each carries well above the Coulomb friction force
    ms = design_multisine(
        stage.fs, 10_000, 5.0, 4000.0, n_lines=300, grid="log", phases="low_crest", rms=20.0
    )
    w = ms.signal(1 + 4)
    res = run_injection(stage, desc, w, seed=3, nonlinear=nonlinear)
    assert res.ok, res.reason
    est = estimate_frf(ms, res.u, res.y, w=w, transient_periods=1)
    return stage, est


@pytest.fixture(scope="module")
def measured():
    """A realistic measurement: noise, quantisation, friction; 5 Hz .. 4 kHz."""
    return _measure(nonlinear=True)


@pytest.fixture(scope="module")
def measured_without_friction():
    """Noise and quantisation, but no Coulomb friction, cable or ripple."""
    return _measure(nonlinear=False)


def _normalised(stage, est):
    f = est.frequencies_hz
    return f, np.abs(est.response) * (2 * np.pi * f) ** 2 * stage.moving_mass_kg


def _peak(f, mag, lo, hi):
    sel = (f > lo) & (f < hi)
    return f[sel][np.argmax(mag[sel])]


def test_rigid_body_slope_and_mass_line(measured):
    stage, est = measured
    f = est.frequencies_hz
    sel = (f >= 50) & (f <= 150)
    slope = np.polyfit(np.log10(f[sel]), 20 * np.log10(np.abs(est.response[sel])), 1)[0]
    assert slope == pytest.approx(-40.0, abs=1.5)  # dB/decade
    _, norm = _normalised(stage, est)
    # above the frame mode the encoder sees stage relative to a free frame: 1/m + 1/m_frame
    m, mf = stage.moving_mass_kg, stage.params["frame"]["mass_kg"]
    assert np.median(norm[sel]) == pytest.approx(1 + m / mf, rel=0.05)


def test_base_frame_mode_where_the_data_file_puts_it(measured_without_friction):
    # Coulomb friction acts as extra damping at the low velocities of this band and moves the
    # measured peak by several Hz (what a real measurement sees too), so the mode is located
    # on a friction-free measurement. The encoder measures stage relative to frame, so the
    # mode shows as an anti-resonance / resonance pair that brackets the isolator frequency.
    stage, est = measured_without_friction
    f, norm = _normalised(stage, est)
    f_frame = nominal_parameters()["frame"]["isolator_frequency_hz"]
    sel = (f > 0.5 * f_frame) & (f < 2 * f_frame)
    f_anti, f_res = f[sel][np.argmin(norm[sel])], f[sel][np.argmax(norm[sel])]
    assert f_anti < f_frame < f_res
    assert np.sqrt(f_anti * f_res) == pytest.approx(f_frame, rel=0.08)
    # mass ratio 1.5/25: the pair moves the magnitude by ~20 %, well above the noise
    assert np.max(norm[sel]) / np.min(norm[sel]) > 1.1


def test_both_resonances_where_the_data_file_puts_them(measured):
    stage, est = measured
    p = nominal_parameters()
    f, norm = _normalised(stage, est)
    f_stack = p["stack"]["frequency_hz"]
    assert _peak(f, norm, 0.7 * f_stack, 1.5 * f_stack) == pytest.approx(f_stack, rel=0.03)
    for mode in p["modes"]:
        fm = mode["frequency_hz"]
        assert _peak(f, norm, 0.75 * fm, 1.25 * fm) == pytest.approx(fm, rel=0.03)
        # a resonance, not a ripple: at least 6 dB above the mass line
        assert _peak_height(f, norm, fm) > 2.0


def _peak_height(f, norm, fm):
    sel = (f > 0.75 * fm) & (f < 1.25 * fm)
    return float(np.max(norm[sel]))


def test_delay_phase(measured):
    """Between the modes the phase is the rigid body minus 1.5 samples and the current loop."""
    stage, est = measured
    f = est.frequencies_hz
    sel = (f > 1500) & (f < 2000)
    phase = np.degrees(np.unwrap(np.angle(est.response)))[sel]
    fc = stage.params["axis"]["current_loop_bandwidth_hz"]
    expected = -180 - 360 * f[sel] * 1.5 / stage.fs - np.degrees(np.arctan(f[sel] / fc))
    offset = np.round((phase - expected).mean() / 360) * 360  # unwrap start is arbitrary
    assert np.max(np.abs(phase - offset - expected)) < 5.0


def test_measured_frf_agrees_with_ground_truth_within_reported_uncertainty(measured):
    stage, est = measured
    f = est.frequencies_hz
    sel = (f > 30) & (f < 3000)
    truth = stage.true_frf(f[sel])
    rel = np.abs(est.response[sel] / truth - 1)
    assert np.median(rel) < 0.02  # friction and noise leave a small systematic error


def test_population_is_deterministic_and_spread():
    a1, a2, b = load_stage("wb-001"), load_stage("wb-001"), load_stage("wb-002")
    assert a1.params == a2.params
    assert a1.params != b.params
    ref = load_stage("wb-ref")
    masses = np.array([load_stage(f"wb-{i:03d}").moving_mass_kg for i in range(1, 41)])
    rel = masses / ref.moving_mass_kg - 1
    assert 0.005 < rel.std() < 0.05  # "several %" spread, not identical, not absurd
    modes = np.array(
        [load_stage(f"wb-{i:03d}").params["modes"][0]["frequency_hz"] for i in range(1, 41)]
    )
    assert np.ptp(modes) > 20.0
    with pytest.raises(UnknownMachine, match="machine_id"):
        load_stage("wb-x1")


def test_closed_loop_poles_agree_with_simulated_stability():
    stage = load_stage("wb-ref")
    good = pid_lowpass(stage, 150.0, ff=False)
    assert stage.is_closed_loop_stable(good)
    bad = pid_lowpass(stage, 900.0, ff=False)  # crossover far into the resonances
    assert not stage.is_closed_loop_stable(bad)
    w = np.zeros(20_000)
    w[10] = 1.0
    limits = SafetyLimits(max_abs_force_n=stage.force_limit_n)
    assert run_injection(stage, good, w, noise=False, limits=limits).ok
    # the unstable loop saturates the amplifier: the force trip catches it
    res = run_injection(stage, bad, w, noise=False, limits=limits)
    assert res.status == "tripped" and "max_abs_force_n" in res.reason
    assert 10 < res.trip_sample < 20_000 and res.y.size == res.trip_sample + 1


def test_trips_report_reason_and_sample():
    stage = load_stage("wb-ref")
    desc = pid_lowpass(stage, 150.0)
    sig = build_task(forward_back(), stage.fs)
    tight = run_motion(stage, desc, sig, limits=SafetyLimits(max_abs_error_m=1e-6))
    assert tight.status == "tripped" and tight.reason.startswith("|e| =")
    assert abs(tight.e[-1]) > 1e-6 and np.all(np.abs(tight.e[:-1]) <= 1e-6)
    short = run_motion(stage, desc, sig, limits=SafetyLimits(max_duration_s=0.01))
    assert short.status == "tripped" and "max_duration_s" in short.reason and short.e.size == 100
    ok = run_motion(stage, desc, sig, repetitions=3, seed=4)
    assert ok.ok and ok.e.size == 3 * sig.n and ok.segments.shape == (6, 3)
    again = run_motion(stage, desc, sig, repetitions=3, seed=4)
    np.testing.assert_array_equal(ok.e, again.e)  # seeded noise: reproducible


def test_zoh_has_the_block_structure_the_kernel_relies_on():
    """modal.kernel_plant (the sample loop's plant) skips every entry outside this pattern."""
    rows = {i: [0, 1, 2, 3, 4, 5, 10] for i in range(6)}
    rows.update({6: [6, 7, 10], 7: [6, 7, 10], 8: [8, 9, 10], 9: [8, 9, 10], 10: [10]})
    allowed = np.zeros((11, 11), bool)
    for i, cols in rows.items():
        allowed[i, cols] = True
    inputs = np.zeros((11, 3), bool)
    inputs[:, 0] = True  # the force command reaches every state through the current loop
    inputs[:6, 1:] = True  # friction/cable/ripple and the stack-stiffness force: mechanics only
    for mid in ("wb-ref", "wb-001", "wb-017"):
        stage = load_stage(mid)
        for position in (0.0, 0.03):
            ad, bd, _ = stage.discrete(position)
            assert np.all(ad[~allowed] == 0.0) and np.all(bd[~inputs] == 0.0)
