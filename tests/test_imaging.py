"""Stage D (imaging): the reference preset against pymust SIMUS, the faster presets against the reference,
geometry of point targets, speckle statistics, determinism and edge cases."""
import dataclasses

import numpy as np
import pytest

from deformus_ros import imaging
from deformus_ros.imaging.pymust_chain import pymust_image, pymust_rf
from deformus_ros.metrics import FULLY_DEVELOPED_SPECKLE_SNR, envelope_snr, rayleigh_kl_divergence

MM = 1e-3


def correlation(a, b) -> float:
    return float(np.corrcoef(np.ravel(a), np.ravel(b))[0, 1])


def normalised_inner(a, b) -> float:
    """Normalised correlation without mean removal, as for zero-mean RF."""
    return float(np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b)))


@pytest.fixture(scope="module")
def probe(scene):
    return scene.probe


@pytest.fixture(scope="module")
def small_acq(scene):
    """The paper's acquisition reduced to two plane waves at the extreme steering angles and a 12 x 10 mm
    crop (fast enough for pymust)."""
    return dataclasses.replace(scene.acquisition, n_plane_waves=2, crop_x_m=(-6 * MM, 6 * MM),
                               crop_z_m=(1 * MM, 11 * MM))


def speckle(rng, n, x_mm, z_mm, y_mm=(-2.5, 2.5)):
    pos = np.stack([rng.uniform(*x_mm, n), rng.uniform(*y_mm, n), rng.uniform(*z_mm, n)], axis=1) * MM
    return pos, rng.standard_normal(n)


@pytest.fixture(scope="module")
def pymust_case(small_acq):
    """400 scatterers (3-D) and what pymust makes of them: SIMUS RF per transmit, and the compounded envelope
    of its plane-wave chain (rf2iq -> dasmtx, linear, the same f-number -> sum over transmits)."""
    pytest.importorskip("pymust")
    pos, rc = speckle(np.random.default_rng(3), 400, (-7, 7), (0.5, 12))
    return pos, rc, pymust_image(pos, rc, small_acq)


def test_reference_rf_matches_pymust_simus(pymust_case, probe, small_acq):
    pos, rc, theirs = pymust_case
    for angle, transmit in zip(small_acq.steering_angles_rad, theirs.transmits):
        sig = transmit.rf
        ours = imaging.simulate_rf(pos, rc, probe, small_acq, [angle], fs_hz=transmit.fs_hz,
                                   n_samples=sig.shape[0])[0]
        assert normalised_inner(ours, sig) >= 0.99
        # same amplitude: pymust's RF is ours over its irfft length (within 5 %)
        assert np.sum(ours * sig) / np.sum(sig * sig) / transmit.n_fft == pytest.approx(1.0, abs=0.05)


def test_reference_envelope_matches_pymust_chain(pymust_case, probe, small_acq):
    pos, rc, theirs = pymust_case
    image = imaging.simulate_image(pos, rc, probe, small_acq, "reference")
    assert correlation(image.envelope, theirs.envelope) >= 0.99


def test_reference_rf_with_part_of_the_aperture_coupled_matches_pymust(probe, small_acq):
    """The reference sums over the coupled elements only; pymust gets the same aperture as a zero transmit
    apodisation for the others and their RF zeroed."""
    pytest.importorskip("pymust")
    pos, rc = speckle(np.random.default_rng(6), 300, (-8, 4), (1, 10))
    coupled = np.zeros(probe.n_elements, bool)
    coupled[10:40] = True  # a probe tilted onto one edge couples a run of elements
    angle = small_acq.steering_angles_rad[0]
    transmit = pymust_rf(pos, rc, small_acq, angle, coupled_elements=coupled)
    ours = imaging.simulate_rf(pos, rc, probe, small_acq, [angle], fs_hz=transmit.fs_hz,
                               n_samples=transmit.rf.shape[0], coupled_elements=coupled)[0]
    assert not ours[:, ~coupled].any()
    assert normalised_inner(ours, transmit.rf) >= 0.99
    assert np.sum(ours * transmit.rf) / np.sum(transmit.rf ** 2) / transmit.n_fft == pytest.approx(1.0, abs=0.05)


def test_reference_2d_rf_matches_pymust(probe, small_acq):
    pytest.importorskip("pymust")
    pos, rc = speckle(np.random.default_rng(4), 300, (-6, 6), (1, 10))
    angle = small_acq.steering_angles_rad[1]
    transmit = pymust_rf(pos, rc, small_acq, angle, elevation=False)
    ours = imaging.simulate_rf(pos, rc, probe, small_acq, [angle], elevation=False, fs_hz=transmit.fs_hz,
                               n_samples=transmit.rf.shape[0])[0]
    assert normalised_inner(ours, transmit.rf) >= 0.99


def test_fast_and_preview_correlate_with_reference(probe, small_acq):
    acq = dataclasses.replace(small_acq, n_plane_waves=5, crop_x_m=(-8 * MM, 8 * MM), crop_z_m=(0.0, 14 * MM))
    pos, rc = speckle(np.random.default_rng(5), 3000, (-9, 9), (0, 15))
    reference = imaging.simulate_image(pos, rc, probe, acq, "reference").envelope
    assert correlation(imaging.simulate_image(pos, rc, probe, acq, "fast").envelope, reference) >= 0.9
    assert correlation(imaging.simulate_image(pos, rc, probe, acq, "preview").envelope, reference) >= 0.75


@pytest.mark.parametrize("preset", ["reference", "fast", "preview"])
def test_point_target_at_its_pixel_for_any_steering(probe, small_acq, preset):
    acq = dataclasses.replace(small_acq, n_plane_waves=3)
    target = np.array([[2.03 * MM, 0.0, 7.02 * MM]])
    for compounding in (True, False):
        image = imaging.simulate_image(target, [1.0], probe, acq, preset, compounding=compounding)
        row, col = np.unravel_index(np.argmax(image.envelope), image.envelope.shape)
        assert abs(image.z_m[row] - target[0, 2]) <= acq.pixel_size_m
        assert abs(image.x_m[col] - target[0, 0]) <= acq.pixel_size_m
    # each steered wave alone puts the target at the same place
    for angle in acq.steering_angles_rad:
        single = dataclasses.replace(acq, n_plane_waves=1, steering_min_rad=angle, steering_max_rad=angle)
        env = imaging.simulate_image(target, [1.0], probe, single, preset).envelope
        row, col = np.unravel_index(np.argmax(env), env.shape)
        assert abs(acq.z_m[row] - target[0, 2]) <= acq.pixel_size_m
        assert abs(acq.x_m[col] - target[0, 0]) <= acq.pixel_size_m


def test_image_grid_and_calibrated_bmode(probe, small_acq):
    pos, rc = speckle(np.random.default_rng(6), 2000, (-6, 6), (1, 11), (-0.5, 0.5))  # ~17 / mm^3
    acq = dataclasses.replace(small_acq, gain_db=3.0, tgc_depths_m=(2 * MM, 8 * MM), tgc_gains_db=(0.0, 6.0))
    image = imaging.simulate_image(pos, rc, probe, acq, "fast")
    assert image.envelope.shape == image.bmode.shape == (len(acq.z_m), len(acq.x_m))
    assert image.envelope.dtype == np.float32 and image.bmode.dtype == np.uint8
    np.testing.assert_array_equal(image.x_m, acq.x_m)
    np.testing.assert_array_equal(image.z_m, acq.z_m)
    dr = acq.dynamic_range_db
    tgc = np.interp(acq.z_m, [2 * MM, 8 * MM], [0.0, 6.0])[:, None]
    level = 20 * np.log10(image.envelope / image.reference_level) + 3.0 + tgc
    expected = np.clip(255 * (level - imaging.bmode.WHITE_LEVEL_DB + dr) / dr, 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(image.bmode, expected)
    assert image.fs_hz == acq.sampling_factor * probe.center_frequency_hz
    assert {"rf", "beamform", "envelope"} <= set(image.stage_seconds)
    # one scale for every frame of a run: another frame, a tenth of the scatterers, the same reference level
    other = imaging.simulate_image(pos[:200], rc[:200], probe, acq, "fast")
    assert other.reference_level == image.reference_level
    assert other.bmode.mean() < image.bmode.mean() - 20
    # per-frame normalisation (an option): the brightest pixel is white whatever the gain
    normalised = imaging.simulate_image(pos[:200], rc[:200], probe,
                                        dataclasses.replace(acq, normalize_per_frame=True), "fast")
    assert normalised.bmode.max() == 255 and normalised.bmode.mean() > other.bmode.mean() + 20


@pytest.mark.parametrize("preset", ["reference", "fast", "preview"])
def test_deterministic(probe, small_acq, preset):
    pos, rc = speckle(np.random.default_rng(7), 400, (-6, 6), (1, 11))
    first = imaging.simulate_image(pos, rc, probe, small_acq, preset)
    second = imaging.simulate_image(pos, rc, probe, small_acq, preset)
    assert first.envelope.tobytes() == second.envelope.tobytes()


@pytest.mark.parametrize("preset", ["reference", "fast", "preview"])
def test_empty_input_gives_black_image(probe, small_acq, preset):
    for acq in (small_acq, dataclasses.replace(small_acq, normalize_per_frame=True)):
        image = imaging.simulate_image(np.empty((0, 3)), np.empty(0), probe, acq, preset)
        assert image.envelope.shape == (len(acq.z_m), len(acq.x_m))
        assert not image.envelope.any() and not image.bmode.any()


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning", "ignore:invalid value:RuntimeWarning")
@pytest.mark.parametrize("preset", ["reference", "fast", "preview"])
def test_non_finite_input_or_envelope_is_refused_never_black(probe, small_acq, preset):
    pos, rc = speckle(np.random.default_rng(10), 50, (-5, 5), (2, 10))
    bad_pos = pos.copy()
    bad_pos[3, 1], bad_pos[7, 2] = np.nan, np.inf
    with pytest.raises(imaging.ImagingError, match=r"scatterer positions: 2 of 150 values are not finite"):
        imaging.simulate_image(bad_pos, rc, probe, small_acq, preset)
    bad_rc = rc.copy()
    bad_rc[0] = -np.inf
    with pytest.raises(imaging.ImagingError, match=r"scatterer amplitudes: 1 of 50 values"):
        imaging.simulate_image(pos, bad_rc, probe, small_acq, preset)
    # finite inputs whose echoes overflow: the envelope is not finite, and that is said, not shown black
    with pytest.raises(imaging.ImagingError, match=r"envelope: \d+ of \d+ values are not finite"):
        imaging.simulate_image(pos, np.full(50, 1e300), probe, small_acq, preset)
    assert issubclass(imaging.ImagingError, RuntimeError)


def _echo_energy(image) -> float:
    return float(np.sum(image.envelope.astype(float) ** 2))


@pytest.mark.parametrize("preset", ["reference", "fast", "preview"])
def test_uncoupled_elements_neither_transmit_nor_receive(probe, scene, preset):
    acq = dataclasses.replace(scene.acquisition, n_plane_waves=3)
    left_uncoupled = probe.element_x_m >= 0  # element 0 is at the most negative x
    for x_mm, kept in ((-12, (0, 0.01)), (12, (0.8, 1.25))):
        target = np.array([[x_mm * MM, 0.0, 10 * MM]])
        whole = imaging.simulate_image(target, [1.0], probe, acq, preset)
        half = imaging.simulate_image(target, [1.0], probe, acq, preset, coupled_elements=left_uncoupled)
        ratio = _echo_energy(half) / _echo_energy(whole)
        assert kept[0] <= ratio <= kept[1], (x_mm, ratio)
        assert half.reference_level == whole.reference_level  # the display scale does not follow coupling
    pos, rc = speckle(np.random.default_rng(11), 300, (-10, 10), (2, 18))
    silent = imaging.simulate_image(pos, rc, probe, acq, preset, coupled_elements=np.zeros(probe.n_elements, bool))
    assert not silent.envelope.any() and not silent.bmode.any()


@pytest.mark.parametrize("preset", ["fast", "preview"])
def test_scatterers_no_coupled_element_hears_change_no_pixel(probe, scene, preset):
    """fast and preview compute the transmit field only of the scatterers a coupled element hears (most of
    a tilted frame's imaging): scatterers beyond every coupled element's aperture, within the others' ranges
    of depth, elevation and |x|, leave every pixel as it was; heard by a coupled element, they change it."""
    acq = dataclasses.replace(scene.acquisition, n_plane_waves=3)
    pos, rc = speckle(np.random.default_rng(13), 400, (-10, 18), (2, 18))
    far = pos[pos[:, 0] > 5 * MM] * [-1, 1, 1]  # mirrored: 17 mm and more from the coupled end at depth < 18 mm
    right_end = probe.element_x_m >= 12 * MM
    heard_alone = imaging.simulate_image(pos, rc, probe, acq, preset, coupled_elements=right_end)
    with_far = imaging.simulate_image(np.vstack([pos, far]), np.concatenate([rc, rc[pos[:, 0] > 5 * MM]]), probe,
                                      acq, preset, coupled_elements=right_end)
    np.testing.assert_array_equal(with_far.envelope, heard_alone.envelope)
    assert heard_alone.envelope.any()
    all_coupled = np.ones(probe.n_elements, bool)
    changed = imaging.simulate_image(np.vstack([pos, far]), np.concatenate([rc, rc[pos[:, 0] > 5 * MM]]), probe,
                                     acq, preset, coupled_elements=all_coupled)
    assert np.abs(changed.envelope - imaging.simulate_image(pos, rc, probe, acq, preset).envelope).max() > 0
    # one coupled element still hears a scatterer at the edge of the aperture the preset receives with
    from deformus_ros.imaging.fast import FAST_APERTURE_MARGIN_M
    one = np.zeros(probe.n_elements, bool)
    one[100] = True
    depth = 10 * MM
    reach = depth / (2 * acq.receive_f_number) + (FAST_APERTURE_MARGIN_M if preset == "fast" else 0.0)
    edge = [[probe.element_x_m[100] + 0.99 * reach, 0.0, depth]]
    assert imaging.simulate_image(np.array(edge), [1.0], probe, acq, preset, coupled_elements=one).envelope.any()


def test_the_beamformer_skips_only_elements_that_received_nothing(probe, small_acq):
    """Skipping the silent elements changes no pixel; skipping one that received changes the image."""
    from deformus_ros.imaging.beamforming import beamform
    from deformus_ros.imaging.grid import image_grid
    from deformus_ros.imaging.transducer import transducer
    angles = small_acq.steering_angles_rad
    xd = transducer(probe, small_acq)
    grid = image_grid(probe, small_acq, tuple(angles), xd.fs)
    rng = np.random.default_rng(12)
    iq = (rng.standard_normal((probe.n_elements, len(angles), grid.n_samples))
          + 1j * rng.standard_normal((probe.n_elements, len(angles), grid.n_samples))).astype(np.complex64)
    received = np.zeros(probe.n_elements, bool)
    received[50:80] = True  # under the small grid (x within 6 mm of the centre)
    iq[~received] = 0
    everything = beamform(xd, iq, grid)
    np.testing.assert_array_equal(np.abs(beamform(xd, iq, grid, received=received)), np.abs(everything))
    one_less = received.copy()
    one_less[64] = False
    assert np.abs(beamform(xd, iq, grid, received=one_less) - everything).max() > 0


def test_coupling_mask_is_checked(probe, small_acq):
    for mask in (np.ones(probe.n_elements - 1, bool), np.ones(probe.n_elements)):
        with pytest.raises(ValueError, match=r"coupled_elements: .* expected a boolean mask of shape \(128,\)"):
            imaging.simulate_image(np.zeros((1, 3)), [1.0], probe, small_acq, "fast", coupled_elements=mask)


def test_speckle_is_fully_developed(probe, scene):
    """Many scatterers per resolution cell (1000 / mm^2 in the image plane, 2-D): Rayleigh statistics.
    (Real reflectivities need that many: with fewer the I/Q is not circular and the SNR falls below 1.91;
    at the paper's 20 / mm^3 over the 5 mm slab it is 1.35-1.8, lowest near the elevation focus.)"""
    acq = dataclasses.replace(scene.acquisition, crop_x_m=(-4 * MM, 4 * MM), crop_z_m=(7 * MM, 13 * MM))
    pos, rc = speckle(np.random.default_rng(8), 1000 * 10 * 8, (-5, 5), (6, 14), (0, 0))
    env = imaging.simulate_image(pos, rc, probe, acq, "fast", elevation=False).envelope
    region = env[5:-5, 5:-5]
    assert envelope_snr(region) == pytest.approx(FULLY_DEVELOPED_SPECKLE_SNR, abs=0.1)
    assert rayleigh_kl_divergence(region) < 0.02
    # a handful of scatterers per cell is visibly not fully developed
    sparse = imaging.simulate_image(pos[:2000], rc[:2000], probe, acq, "fast", elevation=False).envelope
    assert envelope_snr(sparse[5:-5, 5:-5]) < 1.8


def test_switches_change_the_image(probe, small_acq):
    pos, rc = speckle(np.random.default_rng(9), 400, (-6, 6), (1, 11))
    base = imaging.simulate_image(pos, rc, probe, small_acq, "fast").envelope
    for switch in ("elevation", "attenuation", "compounding"):
        other = imaging.simulate_image(pos, rc, probe, small_acq, "fast", **{switch: False})
        assert not np.array_equal(other.envelope, base), switch
    single = imaging.simulate_image(pos, rc, probe, small_acq, "fast", compounding=False)
    np.testing.assert_array_equal(single.angles_rad, [0.0])


def test_bad_arguments(probe, small_acq):
    with pytest.raises(ValueError, match="preset"):
        imaging.simulate_image(np.zeros((1, 3)), [1.0], probe, small_acq, "ultra")
    with pytest.raises(ValueError, match="amplitudes"):
        imaging.simulate_image(np.zeros((2, 3)), [1.0], probe, small_acq, "fast")


def test_warm_up_returns_seconds(probe, small_acq):
    assert imaging.warm_up(probe, small_acq, "fast") > 0


@pytest.fixture(scope="module")
def calibrated_speckle(probe, scene):
    """The three presets on the same unit-echogenicity speckle at the reference density (20 / mm^3, a 3 mm
    slab that holds the elevation beam at the focus), without attenuation, two realisations: each preset's
    envelope / its reference level."""
    acq = dataclasses.replace(scene.acquisition, n_plane_waves=3, crop_x_m=(-14 * MM, 14 * MM),
                              crop_z_m=(2 * MM, 20 * MM))
    n = int(30 * 3 * 19 * imaging.bmode.REFERENCE_DENSITY_PER_M3 * 1e-9)
    levels = {"reference": [], "fast": [], "preview": []}
    for seed in (12, 13):
        pos, rc = speckle(np.random.default_rng(seed), n, (-15, 15), (1.5, 20.5), (-1.5, 1.5))
        for preset, realisations in levels.items():
            image = imaging.simulate_image(pos, rc, probe, acq, preset, attenuation=False)
            realisations.append(image.envelope / image.reference_level)
    return acq, {preset: np.array(realisations) for preset, realisations in levels.items()}


def test_reference_level_is_the_mean_speckle_envelope_at_the_focus(calibrated_speckle, probe):
    """The documented 0 dB: speckle of unit echogenicity at the reference density has, at the elevation
    focus, the mean intensity (4 / pi) reference^2 of fully developed speckle whose mean envelope is the
    reference level (intensity, not envelope: at 20 / mm^3 the speckle is not fully developed)."""
    acq, levels = calibrated_speckle
    focus = np.abs(acq.z_m - probe.elevation_focus_m) <= 1 * MM
    for preset, level in levels.items():
        intensity_db = 10 * np.log10(np.mean(level[:, focus].astype(float) ** 2) * np.pi / 4)
        assert abs(intensity_db) <= 1.0, (preset, intensity_db)


def test_presets_agree_in_mean_speckle_level(calibrated_speckle):
    _, levels = calibrated_speckle
    mean_db = {preset: 20 * np.log10(np.mean(level)) for preset, level in levels.items()}
    for preset in ("fast", "preview"):
        assert abs(mean_db[preset] - mean_db["reference"]) <= 1.0, mean_db


def test_no_depth_bands_beyond_the_reference(calibrated_speckle):
    """The mean log level per millimetre of depth (both realisations) steps between neighbouring
    millimetres no more than 0.5 dB beyond the reference's own steps (the PSF preview once showed bands at
    its PSF depths)."""
    acq, levels = calibrated_speckle
    band = np.floor(acq.z_m / MM + 1e-9).astype(int)
    depths = np.unique(band)

    def steps(level):
        log = 20 * np.log10(np.maximum(level, 1e-30))
        return np.diff([np.mean(log[:, band == d]) for d in depths])

    for preset in ("fast", "preview"):
        excess = np.abs(steps(levels[preset]) - steps(levels["reference"]))
        assert excess.max() <= 0.5, (preset, np.round(excess, 2))


def test_display_options_from_the_scene(scene_path):
    from deformus_ros.scene import SceneError, load_scene
    acq = load_scene(scene_path, ["acquisition.gain_dB=-3", "acquisition.tgc_depths_mm=[5, 15]",
                                  "acquisition.tgc_gains_dB=[1, 4.5]"]).acquisition
    assert acq.gain_db == -3.0 and acq.tgc_depths_m == pytest.approx((5 * MM, 15 * MM))
    assert acq.tgc_gains_db == (1.0, 4.5) and acq.normalize_per_frame is False
    np.testing.assert_allclose(imaging.bmode.time_gain_db(acq, np.array([0, 10, 20]) * MM), [1, 2.75, 4.5])
    for override, message in (("acquisition.gain_dB=90", r"acquisition.gain_dB: got 90, expected in \[-60, 60\]"),
                              ("acquisition.tgc_gains_dB=[0, 1]", "one gain per depth of tgc_depths_mm"),
                              ("acquisition.tgc_depths_mm=[0, 10, 5]", "strictly increasing depths"),
                              ("acquisition.tgc_depths_mm=[-1, 10, 20]", "depths >= 0 mm"),
                              ("acquisition.normalize_per_frame=1", "true or false")):
        with pytest.raises(SceneError, match=message):
            load_scene(scene_path, [override])


def test_fresnel_integrals_match_scipy():
    """The fast and preview presets' own Fresnel integrals (table below |x| = 3, asymptotic beyond) against
    scipy's, at both sides of the switch too."""
    import scipy.special

    from deformus_ros.imaging.fast_kernels import fresnel_integrals

    x = np.concatenate([np.linspace(-40, 40, 80001), np.linspace(2.99, 3.01, 2001), np.linspace(-6.1, -5.9, 2001),
                        [0.0, 1e-9, -1e-9]])
    ours_c, ours_s = np.empty(len(x)), np.empty(len(x))
    fresnel_integrals(x, ours_c, ours_s)
    s, c = scipy.special.fresnel(x)
    assert np.max(np.abs(ours_c - c)) < 1e-7
    assert np.max(np.abs(ours_s - s)) < 1e-7


def test_elements_within_a_reach_are_what_searchsorted_finds(probe, scene):
    """The arithmetic element search against searchsorted on the element centres, at random points and
    reaches and where rounding is closest: at the centres themselves and at the half-pitch edges."""
    from deformus_ros.imaging.transducer import transducer

    xd = transducer(probe, scene.acquisition)
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(-30, 30, 20000) * MM, xd.element_x, xd.element_x + xd.pitch / 2,
                        xd.element_x, [0.0, 1.0, -1.0]])
    reach = np.concatenate([rng.uniform(0, 20, 20000) * MM, np.zeros(probe.n_elements),
                            np.full(probe.n_elements, xd.pitch / 2), np.full(probe.n_elements, 3 * xd.pitch),
                            [np.inf, 0.0, 0.0]])
    lo, hi = xd.elements_within(x, reach)
    np.testing.assert_array_equal(lo, np.searchsorted(xd.element_x, x - reach, side="left"))
    np.testing.assert_array_equal(hi, np.searchsorted(xd.element_x, x + reach, side="right"))


def test_preview_transmit_share_matches_scipys_fresnel_integrals(probe, scene):
    """preview's coupled share of each scatterer's transmit, sum over the plane waves of the coupled runs'
    aperture factor over the whole array's (each the Fresnel integrals across its edges), against the same
    sums of scipy's Fresnel integrals: two runs coupled (one ending where the array does, sharing that edge),
    points beside, inside and outside them, from the skin to 20 mm."""
    import scipy.special

    from deformus_ros.imaging.fast import coupled_runs, run_edges
    from deformus_ros.imaging.preview import coupling_weight
    from deformus_ros.imaging.transducer import transducer

    xd = transducer(probe, scene.acquisition)
    angles = scene.acquisition.steering_angles_rad
    coupled = np.zeros(probe.n_elements, bool)
    coupled[20:60] = coupled[90:] = True
    rng = np.random.default_rng(14)
    pos = np.column_stack([rng.uniform(-18, 18, 400), np.zeros(400), rng.uniform(0.2, 20, 400)]) * MM
    # f-number 0: every element receives every point, so the receive share is the coupled fraction
    ours = coupling_weight(xd, pos, angles, 0.0, coupled)
    np.testing.assert_array_equal(coupling_weight(xd, pos, angles, 0.0, np.ones(probe.n_elements, bool)), 1.0)

    def fresnel(u):
        s, c = scipy.special.fresnel(u)
        return c + 1j * s

    k = 2 * np.pi * xd.fc / xd.c
    foot = pos[:, :1] - pos[:, 2:] * np.tan(angles)[None, :]
    scale = np.sqrt(k * np.cos(angles)[None, :] ** 3 / pos[:, 2:] / np.pi)

    def aperture(runs):
        lo, hi = run_edges(xd, runs)
        return sum(fresnel((b - foot) * scale) - fresnel((a - foot) * scale) for a, b in zip(lo, hi)).sum(axis=1)

    expected = aperture(coupled_runs(coupled)) / aperture([(0, probe.n_elements - 1)])
    expected *= coupled.mean()  # the receive share of a point every element hears
    assert np.max(np.abs(ours - expected)) < 1e-6
    assert np.ptp(np.abs(expected)) > 0.3  # inside the coupled runs and in their shadow


def test_elevation_group_path_is_the_phase_slope(probe, small_acq):
    """The closed-form d(phase)/dk of the elevation factor against a centred difference (+-0.01 % of k),
    wherever the factor is within 20 dB of its in-plane value."""
    from deformus_ros.imaging.transducer import transducer
    from deformus_ros.imaging.transducer_kernels import elevation_factor, elevation_factor_and_slope

    xd = transducer(probe, small_acq)
    k = 2 * np.pi * xd.fc / xd.c
    dk = 1e-4 * k
    checked = 0
    for y in np.linspace(-4 * MM, 4 * MM, 17):
        for r in np.linspace(1 * MM, 40 * MM, 40):
            e, slope = elevation_factor_and_slope(k, y, r, xd.inv_focus, xd.height, True)
            if abs(e) < 0.1 * abs(elevation_factor(k, 0.0, r, xd.inv_focus, xd.height)):
                continue
            hi = elevation_factor(k + dk, y, r, xd.inv_focus, xd.height)
            lo = elevation_factor(k - dk, y, r, xd.inv_focus, xd.height)
            difference = np.angle(hi * np.conj(lo)) / (2 * dk)
            assert (slope * np.conj(e)).imag / abs(e) ** 2 == pytest.approx(difference, abs=5e-6)
            checked += 1
    assert checked > 300
