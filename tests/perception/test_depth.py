"""The robot's depth preparation: the noise estimate against noise of a known deviation, and the
smoothing's effect on a noisy step (noise averaged away, the step kept)."""
import numpy as np

from perception.depth import NOISE_FLOOR_M, noise_std, prepare, smooth_noise


def _tilted_step(h=120, w=160):
    """A plane tilted 1 mm per 10 px, with a 3 cm step down across its middle column."""
    rows, cols = np.mgrid[0:h, 0:w]
    depth = 0.70 + 0.0001 * cols + 0.00005 * rows
    depth[:, w // 2:] += 0.03
    return depth.astype(np.float32)


def test_noise_estimate_recovers_the_deviation_of_white_noise():
    rng = np.random.default_rng(0)
    clean = _tilted_step()
    assert noise_std(clean) < 1e-4  # a plane and a step: no noise
    for sigma in (0.001, 0.002, 0.004):
        noisy = clean + rng.normal(0.0, sigma, clean.shape).astype(np.float32)
        assert abs(noise_std(noisy) - sigma) < 0.1 * sigma


def test_a_clean_image_is_used_as_it_is():
    clean = _tilted_step()
    assert smooth_noise(clean) is clean
    quiet = (clean + np.random.default_rng(1).normal(0, NOISE_FLOOR_M / 3, clean.shape)
             ).astype(np.float32)
    assert smooth_noise(quiet) is quiet  # noise under the floor: left alone


def test_smoothing_averages_noise_away_and_keeps_the_step():
    clean = _tilted_step()
    noisy = clean + np.random.default_rng(2).normal(0.0, 0.002, clean.shape).astype(np.float32)
    out = smooth_noise(noisy)
    inner = np.s_[8:-8, 8:-8]
    error = (out - clean)[inner]
    assert np.sqrt(np.mean(error**2)) < 0.002 / 3
    # the columns beside the step keep their own side's depth
    w = clean.shape[1]
    for col in (w // 2 - 2, w // 2 + 1):
        assert np.abs(out[8:-8, col] - clean[8:-8, col]).mean() < 0.001


def test_prepare_fills_holes_before_smoothing():
    clean = _tilted_step()
    noisy = clean + np.random.default_rng(3).normal(0.0, 0.002, clean.shape).astype(np.float32)
    noisy[40:42, 30:32] = 0.0
    out = prepare(noisy)
    assert (out[40:42, 30:32] > 0.69).all() and np.abs(out[40:42, 30:32] - clean[40:42, 30:32]).max() < 0.002
