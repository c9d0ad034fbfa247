"""Sim-to-real gap metrics: KID, FID, the domain classifier, PSNR/SSIM, against known answers."""
import math

import numpy as np
import pytest

from eval.gap_metrics import (
    ClassifierConfig, domain_classifier_accuracy, fid, frechet_distance, kid, median_ratio, mmd2_unbiased,
    psnr, region_box, ssim, ssim_map,
)
from gen.core.errors import ProcamError


def _k(x, y):
    return (float(np.dot(x, y)) / len(x) + 1.0) ** 3


def _mmd2_loops(x, y):
    """Unbiased MMD² by explicit double loops (the definition, term by term)."""
    m, n = len(x), len(y)
    sxx = sum(_k(x[i], x[j]) for i in range(m) for j in range(m) if i != j) / (m * (m - 1))
    syy = sum(_k(y[i], y[j]) for i in range(n) for j in range(n) if i != j) / (n * (n - 1))
    sxy = sum(_k(x[i], y[j]) for i in range(m) for j in range(n)) / (m * n)
    return sxx + syy - 2 * sxy


# ------------------------------------------------------------------------------------ KID


def test_kid_matches_the_double_loop_definition():
    """N = 5 = subset size: every subset is the whole set (in some order), so each subset's
    estimate is the full unbiased MMD²; 1e-12 relative is float64 summation round-off."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(5, 3)), rng.normal(1.0, 2.0, size=(5, 3))
    want = _mmd2_loops(a, b)
    mean, std = kid(a, b, np.random.default_rng(1), n_subsets=4, subset_size=50)
    assert mean == pytest.approx(want, rel=1e-12, abs=1e-12)
    assert std < 1e-12 * abs(want) + 1e-14  # identical subsets up to order
    # Unequal sizes (the estimator itself): same check.
    c = rng.normal(size=(7, 3))
    assert mmd2_unbiased(a, c) == pytest.approx(_mmd2_loops(a, c), rel=1e-12, abs=1e-12)


def test_kid_same_distribution_is_near_zero_and_unbiased():
    d, n = 64, 300
    rng = np.random.default_rng(2)
    a, b = rng.normal(size=(n, d)), rng.normal(size=(n, d))
    same, same_std = kid(a, b, np.random.default_rng(3), n_subsets=50, subset_size=100)
    # The mean over overlapping subsets spreads no more than one subset's estimate (std).
    assert abs(same) < 3 * same_std

    # Unbiasedness: whole-set estimates over 10 independent seeds average to 0 within
    # 4 standard errors (t with 9 dof: p ~ 0.003 two-sided).
    vals, biased = [], []
    for s in range(10):
        g = np.random.default_rng(100 + s)
        x, y = g.normal(size=(n, d)), g.normal(size=(n, d))
        vals.append(kid(x, y, g, n_subsets=1, subset_size=n)[0])
        # The biased V-statistic (diagonal kept), to show the test can tell: its bias is
        # about 2 (E k(x,x) - E k(x,y)) / n = 2 (8 - 1) / 300 ~ 0.05.
        kxx, kyy, kxy = [(p @ q.T / d + 1) ** 3 for p, q in ((x, x), (y, y), (x, y))]
        biased.append(kxx.mean() + kyy.mean() - 2 * kxy.mean())
    bound = 4 * np.std(vals, ddof=1) / math.sqrt(len(vals))
    assert abs(np.mean(vals)) < bound
    assert np.mean(biased) > 5 * bound

    # Shifted means: far above the same-domain value and its spread.
    shifted, _ = kid(a, b + 0.5, np.random.default_rng(3), n_subsets=50, subset_size=100)
    assert shifted > 10 * (abs(same) + same_std)


def test_kid_is_deterministic_for_a_seed():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(40, 8)), rng.normal(size=(30, 8))
    r1 = kid(a, b, np.random.default_rng(9), n_subsets=10, subset_size=20)
    r2 = kid(a, b, np.random.default_rng(9), n_subsets=10, subset_size=20)
    assert r1 == r2


# ------------------------------------------------------------------------------------ FID


def _with_moments(rng, n, mean, cov):
    """(n, d) data whose sample mean is ``mean`` and sample covariance (ddof 1) is ``cov``
    exactly (up to round-off): whiten a normal draw, then colour it with chol(cov)."""
    z = rng.normal(size=(n, len(mean)))
    z -= z.mean(0)
    w, v = np.linalg.eigh(np.cov(z, rowvar=False))
    z = z @ (v / np.sqrt(w)) @ v.T
    return z @ np.linalg.cholesky(cov).T + mean


def test_fid_identical_sets_is_zero():
    a = np.random.default_rng(5).normal(size=(500, 8)) @ np.diag(np.arange(1.0, 9.0))
    # sqrt of the eigenvalues of Sa² carries ~sqrt(eps)-level error only for eigenvalues
    # near 0; Sa here is well conditioned, so 1e-8 of tr(Sa) is ample.
    assert fid(a, a) <= 1e-8 * np.trace(np.cov(a, rowvar=False))


def test_fid_diagonal_closed_form():
    """Diagonal covariances commute: tr(Sa + Sb - 2 (Sa Sb)^½) = Σ (sa - sb)², s the std devs."""
    rng = np.random.default_rng(6)
    sa, sb = np.array([0.5, 1.0, 2.0, 3.0]), np.array([1.5, 1.0, 0.25, 4.0])
    ma, mb = np.array([0.0, 1.0, -2.0, 0.5]), np.array([1.0, 1.0, 0.0, -0.5])
    a = _with_moments(rng, 200, ma, np.diag(sa ** 2))
    b = _with_moments(rng, 150, mb, np.diag(sb ** 2))
    want = np.sum((ma - mb) ** 2) + np.sum((sa - sb) ** 2)
    assert fid(a, b) == pytest.approx(want, rel=1e-6)  # constructed moments exact to ~1e-13
    # A common rotation changes neither term.
    q, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    assert fid(a @ q, b @ q) == pytest.approx(want, rel=1e-6)


def test_fid_non_commuting_2x2_closed_form():
    """For 2x2 PSD M, tr √M = sqrt(tr M + 2 sqrt(det M)); with M = Sa^½ Sb Sa^½:
    tr M = tr(Sa Sb), det M = det Sa det Sb. No eigendecomposition involved."""
    sa = np.array([[2.0, 0.8], [0.8, 1.0]])
    sb = np.array([[0.5, -0.3], [-0.3, 3.0]])
    ma, mb = np.array([0.0, 0.0]), np.array([1.0, -2.0])
    cross = math.sqrt(np.trace(sa @ sb) + 2 * math.sqrt(np.linalg.det(sa) * np.linalg.det(sb)))
    want = 5.0 + np.trace(sa) + np.trace(sb) - 2 * cross
    assert frechet_distance(ma, sa, mb, sb) == pytest.approx(want, rel=1e-12)
    rng = np.random.default_rng(7)
    got = fid(_with_moments(rng, 100, ma, sa), _with_moments(rng, 80, mb, sb))
    assert got == pytest.approx(want, rel=1e-9)  # moments exact to round-off


# ------------------------------------------------------------------------ domain classifier


def test_domain_classifier_same_distribution_is_at_chance():
    """Same-distribution halves, 5 independent datasets of 2 x 200 rows (d = 16).

    One dataset: 400 held-out predictions, binomial std 0.5 / sqrt(400) = 0.025. CV
    predictions are correlated (shared training folds; a held-out point pulls its own
    class's training mean away from it), which widens that: over 100 null datasets the
    accuracy had mean 0.503 and std 0.030 (1.2x binomial; one single draw tried while
    writing this test gave 0.40). The mean of 5 datasets has std 0.030 / sqrt(5) = 0.0134;
    band 0.5 ± 3 of those = ± 0.04.
    """
    accs = []
    for s in range(5):
        x = np.random.default_rng(s).normal(size=(400, 16))
        res = domain_classifier_accuracy(x[:200], x[200:], np.random.default_rng(100 + s), folds=5)
        assert res["n_per_domain"] == 200 and res["folds"] == 5 and res["chance"] == 0.5
        accs.append(res["accuracy"])
    assert abs(np.mean(accs) - 0.5) < 3 * 0.030 / math.sqrt(5)


def test_domain_classifier_separated_and_deterministic():
    rng = np.random.default_rng(9)
    a, b = rng.normal(size=(80, 16)), rng.normal(3.0, 1.0, size=(120, 16))
    res = domain_classifier_accuracy(a, b, np.random.default_rng(1), folds=4)
    assert res["accuracy"] > 0.95
    assert res["n_per_domain"] == 80  # the larger set subsampled to the smaller's size
    assert domain_classifier_accuracy(a, b, np.random.default_rng(1), folds=4) == res
    # Leave-one-out (folds = n) is allowed; fewer samples than folds is an error.
    small = domain_classifier_accuracy(a[:4], b[:6], np.random.default_rng(2), folds=4,
                                       config=ClassifierConfig(l2=0.1))
    assert small["n_per_domain"] == 4 and 0.0 <= small["accuracy"] <= 1.0
    with pytest.raises(ProcamError) as e:
        domain_classifier_accuracy(a[:3], b, np.random.default_rng(2), folds=5)
    assert e.value.field == "feats_a"


# ------------------------------------------------------------------------------ PSNR, SSIM


def _texture(rng, h=48, w=64, ch=None):
    """Smooth random uint8 image on 20..230 (room for offsets without clipping)."""
    import cv2

    shape = (h, w) if ch is None else (h, w, ch)
    img = cv2.GaussianBlur(rng.uniform(0, 255, size=shape), (0, 0), 2.0)
    img = (img - img.min()) / (img.max() - img.min())
    return np.round(20 + 210 * img).astype(np.uint8)


def test_psnr_constant_offset_and_identity():
    a = _texture(np.random.default_rng(10), ch=3)
    b = a + np.uint8(5)
    assert psnr(a, b) == pytest.approx(20 * math.log10(255 / 5), rel=1e-12)  # MSE = 25 exactly
    assert psnr(a, a) == math.inf
    assert psnr(a[..., 0], b[..., 0], peak=1.0) == pytest.approx(20 * math.log10(1 / 5), rel=1e-12)


def test_ssim_matches_wang_valid_window_definition():
    """Interior of the blurred map = Wang's 'valid' filtering with the normalized 11x11
    Gaussian (sigma 1.5); written here with explicit windows. 1e-10: float64 round-off."""
    rng = np.random.default_rng(11)
    a = _texture(rng, 24, 27).astype(np.float64)
    b = np.clip(a + rng.normal(0, 20, size=a.shape), 0, 255)
    g = np.exp(-((np.arange(11) - 5) ** 2) / (2 * 1.5 ** 2))
    win = np.outer(g, g) / np.outer(g, g).sum()
    sw = np.lib.stride_tricks.sliding_window_view

    def f(img):
        return np.einsum("ijkl,kl->ij", sw(img, (11, 11)), win)

    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    mx, my = f(a), f(b)
    vx, vy, cxy = f(a * a) - mx ** 2, f(b * b) - my ** 2, f(a * b) - mx * my
    want = np.mean((2 * mx * my + c1) * (2 * cxy + c2) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2)))
    assert ssim(a, b) == pytest.approx(want, rel=1e-10)


def test_ssim_identity_luminance_and_noise():
    rng = np.random.default_rng(12)
    a = _texture(rng)
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    # Constant images: zero variances, so the contrast-structure factor is C2 / C2 = 1 and
    # SSIM = (2 μa μb + C1) / (μa² + μb² + C1). 1e-6: blur round-off on 1e4-sized squares.
    c1 = (0.01 * 255) ** 2
    for c in (5, 20, 60):
        for shape in ((20, 20), (20, 20, 3)):
            x, y = np.full(shape, 100, np.uint8), np.full(shape, 100 + c, np.uint8)
            want = (2 * 100 * (100 + c) + c1) / (100 ** 2 + (100 + c) ** 2 + c1)
            assert ssim(x, y) == pytest.approx(want, abs=1e-6)
    # More noise, less similarity (one draw per level, same image).
    vals = [ssim(a, np.clip(a + rng.normal(0, s, a.shape), 0, 255)) for s in (5, 15, 40)]
    assert 1.0 > vals[0] > vals[1] > vals[2]


def test_masks_restrict_psnr_and_ssim():
    rng = np.random.default_rng(13)
    a = _texture(rng, 64, 64, ch=3)
    b = a.copy()
    b[:, 48:] = 255 - b[:, 48:]  # differs only in columns 48..63
    mask = np.zeros((64, 64), bool)
    mask[10:50, 8:40] = True  # 8 px (> the window's 5 px reach) from the changed columns
    assert psnr(a, b, mask=mask) == math.inf
    assert ssim(a, b, mask=mask) == pytest.approx(1.0, abs=1e-12)
    assert psnr(a, b) < 20 and ssim(a, b) < 0.9
    # The same pixels picked by a box crop give the same answer.
    y0, y1, x0, x1 = 10, 50, 8, 40
    assert ssim(a[y0:y1, x0:x1], b[y0:y1, x0:x1]) == pytest.approx(1.0, abs=1e-12)
    assert ssim_map(a, b).shape == (64, 64)


def test_region_box():
    corners = np.array([[10.0, 20.0], [30.0, 20.0], [30.0, 40.0], [10.0, 40.0]])
    # Box x 10..30, y 20..40; margin 0.5 of 20 px -> x 0..40, y 10..50; pixel x covers
    # [x - 0.5, x + 0.5), so the last pixel touched is 40 (x1 = 41, half-open).
    assert region_box(corners, 0.5, (100, 100)) == (10, 51, 0, 41)
    assert region_box(corners, 0.0, (100, 100, 3)) == (20, 41, 10, 31)
    assert region_box(corners, 1.0, (45, 35)) == (0, 45, 0, 35)  # clipped
    with pytest.raises(ProcamError) as e:
        region_box(corners + 500, 0.1, (100, 100))
    assert e.value.field == "corners_px"


# ------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("call, field", [
    (lambda a, b, r: kid(a, b[:, :3], r), "feats_b"),
    (lambda a, b, r: fid(a[:1], b), "feats_a"),
    (lambda a, b, r: fid(a, b[:, :3]), "feats_b"),
    (lambda a, b, r: domain_classifier_accuracy(a, b[:, :2], r), "feats_b"),
    (lambda a, b, r: kid(a, b, None), "rng"),
    (lambda a, b, r: kid(a, b, r, subset_size=1), "subset_size"),
    (lambda a, b, r: kid(a[0], b, r), "feats_a"),
    (lambda a, b, r: fid(a, np.full_like(b, np.nan)), "feats_b"),
])
def test_bad_features(call, field):
    rng = np.random.default_rng(14)
    a, b = rng.normal(size=(10, 4)), rng.normal(size=(10, 4))
    with pytest.raises(ProcamError) as e:
        call(a, b, rng)
    assert e.value.field == field


@pytest.mark.parametrize("call, field", [
    (lambda a: psnr(a, a[:-1]), "b"),
    (lambda a: ssim(a, a[..., 0]), "b"),
    (lambda a: ssim(a, a, mask=np.ones((3, 3), bool)), "mask"),
    (lambda a: psnr(a, a, mask=np.zeros(a.shape[:2], bool)), "mask"),
    (lambda a: ssim(a[:8, :8], a[:8, :8]), "a"),
    (lambda a: psnr(a, a, peak=0), "peak"),
])
def test_bad_images(call, field):
    a = np.zeros((16, 16, 3), np.uint8)
    with pytest.raises(ProcamError) as e:
        call(a)
    assert e.value.field == field


# ----------------------------------------------------------------------- the gap ratio


def test_median_ratio_bootstrap_known_answer():
    """Set a: two sequences of one frame, errors 1 and 3 (median 2); set b: one, error 1. A
    resample of a is {1, 1}, {1, 3}, {3, 1} or {3, 3}: the ratio is 1, 2 or 3 with chances
    1/4, 1/2, 1/4, so the 5th and 95th percentiles fall inside the atoms at 1 and 3 (exact
    for any draw in which each atom holds over 5 % of the 2000 resamples; the seed is fixed)."""
    r = median_ratio([1.0, 3.0], ["A", "B"], [1.0], ["s"], np.random.default_rng(0), resamples=2000, level=0.9)
    assert r["ratio"] == 2.0 and r["medians"] == [2.0, 1.0]
    assert (r["low"], r["high"]) == (1.0, 3.0)
    assert r["groups"] == [2, 1] and r["frames"] == [2, 1] and r["level"] == 0.9
    again = median_ratio([1.0, 3.0], ["A", "B"], [1.0], ["s"], np.random.default_rng(0), resamples=2000, level=0.9)
    assert again == r  # the same generator state gives the same interval


def test_median_ratio_resamples_sequences_not_frames():
    """Sequence A: 9 frames at 1.0; sequence B: 1 frame at 3.0. Drawing sequences, {B, B}
    (chance 1/4) has median 3, so the 95th percentile is 3. Drawing the 10 frames instead,
    a median of 3 needs 6 of 10 draws on B's frame (chance about 1e-4): the upper end would
    be 1. So an upper end of 3 says the frames of a sequence are drawn together."""
    e = [1.0] * 9 + [3.0]
    g = ["A"] * 9 + ["B"]
    r = median_ratio(e, g, [1.0, 1.0], ["s", "t"], np.random.default_rng(3))
    assert r["ratio"] == 1.0 and r["low"] == 1.0 and r["high"] == 3.0
    assert r["groups"] == [2, 2] and r["frames"] == [10, 2]
    # constant errors: the interval has no width and sits on the exact ratio
    c = median_ratio([0.6] * 6, [0, 0, 1, 1, 2, 2], [0.4] * 4, [5, 5, 6, 7], np.random.default_rng(4), resamples=50)
    assert c["ratio"] == pytest.approx(1.5, rel=1e-12) and c["low"] == pytest.approx(1.5, rel=1e-12)
    assert c["high"] == pytest.approx(1.5, rel=1e-12)


@pytest.mark.parametrize("kwargs, field", [
    (dict(errors_a=[]), "errors_a"),
    (dict(errors_b=[1.0, np.nan], groups_b=[0, 1]), "errors_b"),
    (dict(errors_a=[-1.0]), "errors_a"),
    (dict(groups_a=[0, 1]), "groups_a"),
    (dict(level=1.0), "level"),
    (dict(resamples=0), "resamples"),
    (dict(rng=None), "rng"),
])
def test_median_ratio_bad_input(kwargs, field):
    args = dict(errors_a=[1.0], groups_a=[0], errors_b=[1.0], groups_b=[0], rng=np.random.default_rng(0))
    args.update(kwargs)
    with pytest.raises(ProcamError) as e:
        median_ratio(**args)
    assert e.value.field == field


def test_gap_ratio_splits_truth_and_steps():
    """gap.json's open-loop records -> eval.gap.gap_ratio. Real frame 0 (step 0): label
    (10, 0) mm, error (1, 0), so the prediction is (11, 0); its true label (10.5, 0) leaves
    0.5 mm against the truth. Real frame 1 (step 1): label (0, 2), error (0, 3), true label
    (0, 2): 3 mm both ways. Synthetic: 2 mm at step 0, 1 mm at step 1 (one sequence)."""
    from eval.config import GapConfig
    from eval.gap import gap_ratio

    real = [{"sequence": "s0", "step": 0, "label": [10.0, 0.0], "error": [1.0, 0.0], "error_l2_mm": 1.0,
             "true_label": [10.5, 0.0]},
            {"sequence": "s1", "step": 1, "label": [0.0, 2.0], "error": [0.0, 3.0], "error_l2_mm": 3.0,
             "true_label": [0.0, 2.0]}]
    sim = [{"sequence": 7, "step": 0, "label": [20.0, 0.0], "error": [0.0, 2.0], "error_l2_mm": 2.0},
           {"sequence": 7, "step": 1, "label": [0.0, 1.0], "error": [1.0, 0.0], "error_l2_mm": 1.0}]
    g = gap_ratio({"real": {"per_frame": real}, "sim": {"per_frame": sim}}, GapConfig(ratio_resamples=20),
                  np.random.default_rng(0))
    assert g["against_labels"]["medians"] == [2.0, 1.5]  # median(1, 3); median(2, 1)
    assert g["against_truth"]["medians"] == pytest.approx([1.75, 1.5], abs=1e-12)  # median(0.5, 3)
    assert g["by_step_against"] == "truth"
    s0, s1 = g["by_step"]
    assert (s0["step"], s0["frames"], s0["offset_mm"]) == (0, [1, 1], [10.5, 20.0])
    assert s0["median_mm"] == pytest.approx([0.5, 2.0]) and s0["ratio"] == pytest.approx(0.25)
    assert s1["median_mm"] == pytest.approx([3.0, 1.0]) and s1["ratio"] == pytest.approx(3.0)
    # one frame a set at each step: every resample is that frame, so the interval is the ratio
    assert (s0["low"], s0["high"]) == pytest.approx((0.25, 0.25)) and (s1["low"], s1["high"]) == pytest.approx((3.0, 3.0))
    # without a synthetic set there is no ratio; without truth, labels only
    assert gap_ratio({"real": {"per_frame": real}}, GapConfig(), np.random.default_rng(0)) is None
    plain = [{k: v for k, v in f.items() if k != "true_label"} for f in real]
    g2 = gap_ratio({"real": {"per_frame": plain}, "sim": {"per_frame": sim}}, GapConfig(ratio_resamples=20),
                   np.random.default_rng(0))
    assert "against_truth" not in g2 and g2["by_step_against"] == "labels"
    assert g2["by_step"][0]["median_mm"] == [1.0, 2.0]
