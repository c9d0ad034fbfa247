"""Sim-to-real gap metrics: feature-set distances, a domain classifier, image similarity.

Feature-set metrics take (N, d) arrays (one row per image, e.g. pooled CNN features; the
caller extracts them) and compare two sets, "a" (e.g. synthetic) and "b" (e.g. real):

* :func:`kid`: Kernel Inception Distance, unbiased, the one to trust at small N.
* :func:`fid`: Fréchet distance; biased at small N, compare only sets of equal size.
* :func:`domain_classifier_accuracy`: cross-validated accuracy of a logistic regression
  telling the sets apart; 0.5 means indistinguishable (to that classifier).

Image metrics compare two aligned images (H, W) or (H, W, C) on the 0–255 scale:
:func:`psnr`, :func:`ssim`, optionally over a mask, and :func:`region_box` for a crop box
around a quadrilateral (e.g. a tag's detected corners).

Every random draw comes from the ``np.random.Generator`` passed in. Bad input raises
:class:`gen.core.errors.ProcamError` naming the argument.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from gen.core.errors import ProcamError

# ----------------------------------------------------------------------------- validation


def _features(x, name: str) -> np.ndarray:
    """(N, d) finite float64 copy of ``x``, N >= 2, d >= 1."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ProcamError(name, f"is not a numeric array ({e})") from None
    if arr.ndim != 2:
        raise ProcamError(name, "must be a 2-D array (N samples, d features)", arr.shape)
    if arr.shape[0] < 2:
        raise ProcamError(name, "needs at least 2 samples", arr.shape)
    if arr.shape[1] < 1:
        raise ProcamError(name, "needs at least 1 feature", arr.shape)
    if not np.all(np.isfinite(arr)):
        raise ProcamError(name, "contains NaN or inf")
    return arr


def _feature_pair(feats_a, feats_b) -> tuple[np.ndarray, np.ndarray]:
    a, b = _features(feats_a, "feats_a"), _features(feats_b, "feats_b")
    if a.shape[1] != b.shape[1]:
        raise ProcamError("feats_b", f"has {b.shape[1]} features, feats_a has {a.shape[1]}", b.shape)
    return a, b


def _rng(rng) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ProcamError("rng", "must be a numpy.random.Generator", type(rng).__name__)
    return rng


def _int_at_least(v, lo: int, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ProcamError(name, f"must be an integer >= {lo}", v)
    return int(v)


# ----------------------------------------------------------------------------------- KID


def _poly_kernel(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Cubic polynomial kernel (x·y / d + 1)^3, (n, d) x (m, d) -> (n, m)."""
    return (x @ y.T / x.shape[1] + 1.0) ** 3


def mmd2_unbiased(x: np.ndarray, y: np.ndarray) -> float:
    """Unbiased MMD² of two (m, d) float64 samples with :func:`_poly_kernel`.

    sum_{i≠j} k(x_i, x_j) / (m(m-1)) + sum_{i≠j} k(y_i, y_j) / (n(n-1)) - 2 mean k(x_i, y_j);
    its expectation is 0 when x and y come from the same distribution (it can be negative).
    """
    m, n = len(x), len(y)
    kxx, kyy, kxy = _poly_kernel(x, x), _poly_kernel(y, y), _poly_kernel(x, y)
    sxx = (kxx.sum() - np.trace(kxx)) / (m * (m - 1))
    syy = (kyy.sum() - np.trace(kyy)) / (n * (n - 1))
    return float(sxx + syy - 2.0 * kxy.mean())


def kid(feats_a, feats_b, rng: np.random.Generator, n_subsets: int = 100,
        subset_size: int = 1000) -> tuple[float, float]:
    """Kernel Inception Distance (Bińkowski et al. 2018) of (Na, d) and (Nb, d) features.

    Unbiased MMD² with the kernel (x·y / d + 1)^3, over ``n_subsets`` pairs of random
    subsets (drawn with ``rng``, without replacement within a subset) of
    m = min(subset_size, Na, Nb) rows each; computed in float64. Returns (mean, std) over
    the subsets; std is the spread of one subset's estimate (np.std, ddof 0), not the
    standard error of the mean, and is 0 when m = Na = Nb (every subset is the whole set).
    Unbiased: same-distribution sets give values scattered around 0, negatives included.
    Units: those of the features, to the 6th power over d³ (compare like with like).
    """
    a, b = _feature_pair(feats_a, feats_b)
    rng = _rng(rng)
    n_subsets = _int_at_least(n_subsets, 1, "n_subsets")
    m = min(_int_at_least(subset_size, 2, "subset_size"), len(a), len(b))
    vals = np.empty(n_subsets)
    for s in range(n_subsets):
        ia = rng.choice(len(a), m, replace=False)
        ib = rng.choice(len(b), m, replace=False)
        vals[s] = mmd2_unbiased(a[ia], b[ib])
    return float(vals.mean()), float(vals.std())


# ----------------------------------------------------------------------------------- FID


def _sym_sqrt(s: np.ndarray) -> np.ndarray:
    """Square root of a symmetric PSD matrix by eigendecomposition (negatives clipped to 0)."""
    w, v = np.linalg.eigh((s + s.T) / 2.0)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def frechet_distance(mu_a: np.ndarray, cov_a: np.ndarray, mu_b: np.ndarray, cov_b: np.ndarray) -> float:
    """Fréchet distance of N(mu_a, cov_a) and N(mu_b, cov_b): (d,), (d, d) each.

    |mu_a − mu_b|² + tr(Sa + Sb − 2 (Sa^½ Sb Sa^½)^½), square roots by symmetric
    eigendecomposition with tiny negative eigenvalues (round-off) clipped to 0.
    """
    ra = _sym_sqrt(cov_a)
    m = ra @ cov_b @ ra
    ev = np.linalg.eigvalsh((m + m.T) / 2.0)
    tr_cross = float(np.sqrt(np.clip(ev, 0.0, None)).sum())
    diff = mu_a - mu_b
    val = float(diff @ diff) + float(np.trace(cov_a) + np.trace(cov_b)) - 2.0 * tr_cross
    return max(val, 0.0)


def fid(feats_a, feats_b) -> float:
    """Fréchet (Inception) distance of Gaussians fitted to (Na, d) and (Nb, d) features.

    Means and covariances are the sample ones (np.cov, ddof 1), in float64; see
    :func:`frechet_distance`. FID is biased at small N: its expectation between two sets
    from the *same* distribution is positive and shrinks roughly like 1/N (and the
    covariance is rank-deficient when N <= d), so compare FIDs only between sets of equal
    size, and trust :func:`kid` (unbiased) when N is small (say under a few thousand).
    Units: those of the features, squared.
    """
    a, b = _feature_pair(feats_a, feats_b)
    return frechet_distance(a.mean(0), np.atleast_2d(np.cov(a, rowvar=False)),
                            b.mean(0), np.atleast_2d(np.cov(b, rowvar=False)))


# ----------------------------------------------------------------------- domain classifier


@dataclass(frozen=True)
class ClassifierConfig:
    """The logistic regression of :func:`domain_classifier_accuracy`."""

    l2: float = 1e-2
    """L2 penalty (l2 / 2)·|w|² added to the mean log-loss (standardized features; the
    bias is not penalized). Larger is smoother; with d >= N the data are separable and
    only this keeps the weights finite."""
    max_iter: int = 200
    """L-BFGS iterations at most per fold."""
    tol: float = 1e-9
    """Stop when the largest gradient component is below this."""


def _fit_logreg(x: np.ndarray, y: np.ndarray, cfg: ClassifierConfig) -> tuple[np.ndarray, float]:
    """L2-regularized logistic regression, full-batch L-BFGS (float64, one torch thread: deterministic).

    x (n, d) standardized features, y (n,) in {0, 1}. Returns (w (d,), bias).
    """
    import torch
    import torch.nn.functional as F

    xt = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))
    yt = torch.from_numpy(np.ascontiguousarray(y, dtype=np.float64))
    params = torch.zeros(x.shape[1] + 1, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([params], lr=1.0, max_iter=cfg.max_iter, history_size=20,
                            tolerance_grad=cfg.tol, tolerance_change=1e-15,
                            line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        w, bias = params[:-1], params[-1]
        loss = F.binary_cross_entropy_with_logits(xt @ w + bias, yt) + 0.5 * cfg.l2 * (w @ w)
        loss.backward()
        return loss

    # One thread: the tensors are small, and idle-spinning OpenMP workers make each of
    # L-BFGS's many tiny ops stall when another process holds a core (measured 70x slower).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.enable_grad():
            opt.step(closure)
    finally:
        torch.set_num_threads(threads)
    p = params.detach().numpy().copy()
    return p[:-1], float(p[-1])


def domain_classifier_accuracy(feats_a, feats_b, rng: np.random.Generator, folds: int = 5,
                               config: ClassifierConfig = ClassifierConfig()) -> dict:
    """Cross-validated accuracy of a logistic regression telling feats_a from feats_b.

    (Na, d), (Nb, d) features. Classes are balanced: the larger set is subsampled (with
    ``rng``) to n = min(Na, Nb) rows. Stratified k-fold: each domain's n rows are shuffled
    (``rng``) and split into ``folds`` near-equal parts; fold i tests on part i of both
    domains after fitting on the rest. Features are standardized with the training
    fold's mean and std (a zero std counts as 1). The fit (:class:`ClassifierConfig`) is
    deterministic, so the result depends only on the inputs and the rng state.

    Returns {"accuracy": pooled test accuracy over all 2n held-out predictions (the mean
    of the fold accuracies, weighted by fold size), "std": std of the fold accuracies
    (ddof 0), "chance": 0.5, "n_per_domain": n, "folds": k}. Near 0.5 means the
    classifier cannot tell the domains apart; its binomial noise is about 0.5/sqrt(2n).

    Tiny sets are an error, not a fallback: n < folds raises ProcamError (lower
    ``folds``; folds = n is leave-one-out per domain).
    """
    a, b = _feature_pair(feats_a, feats_b)
    rng = _rng(rng)
    k = _int_at_least(folds, 2, "folds")
    n = min(len(a), len(b))
    if n < k:
        name = "feats_a" if len(a) <= len(b) else "feats_b"
        raise ProcamError(name, f"has {n} samples, fewer than folds={k}", n,
                          hint="give more samples or lower folds (folds = n is leave-one-out)")
    parts_a = np.array_split(rng.permutation(len(a))[:n], k)
    parts_b = np.array_split(rng.permutation(len(b))[:n], k)
    correct, accs = 0, []
    for i in range(k):
        tr_a = np.concatenate([p for j, p in enumerate(parts_a) if j != i])
        tr_b = np.concatenate([p for j, p in enumerate(parts_b) if j != i])
        x_tr = np.concatenate([a[tr_a], b[tr_b]])
        y_tr = np.concatenate([np.zeros(len(tr_a)), np.ones(len(tr_b))])
        x_te = np.concatenate([a[parts_a[i]], b[parts_b[i]]])
        y_te = np.concatenate([np.zeros(len(parts_a[i])), np.ones(len(parts_b[i]))])
        mu, sd = x_tr.mean(0), x_tr.std(0)
        sd = np.where(sd > 0, sd, 1.0)
        w, bias = _fit_logreg((x_tr - mu) / sd, y_tr, config)
        pred = (((x_te - mu) / sd) @ w + bias) > 0
        c = int(np.sum(pred == (y_te > 0.5)))
        correct += c
        accs.append(c / len(y_te))
    return {"accuracy": correct / (2 * n), "std": float(np.std(accs)), "chance": 0.5,
            "n_per_domain": n, "folds": k}


# ------------------------------------------------------------------------- image metrics

#: SSIM constants of Wang et al. 2004: 11x11 Gaussian window, sigma 1.5, K1, K2, L.
SSIM_WIN, SSIM_SIGMA, SSIM_K1, SSIM_K2, SSIM_L = 11, 1.5, 0.01, 0.03, 255.0


def _image_pair(a, b) -> tuple[np.ndarray, np.ndarray]:
    """Two float64 images of equal shape (H, W) or (H, W, C)."""
    out = []
    for name, x in (("a", a), ("b", b)):
        arr = np.asarray(x)
        if arr.dtype == bool or not np.issubdtype(arr.dtype, np.number):
            raise ProcamError(name, "must be a numeric image (uint8 on 0-255)", str(arr.dtype))
        if arr.ndim not in (2, 3) or arr.size == 0:
            raise ProcamError(name, "must be an image (H, W) or (H, W, C)", arr.shape)
        out.append(arr.astype(np.float64))
    if out[0].shape != out[1].shape:
        raise ProcamError("b", f"has shape {out[1].shape}, a has {out[0].shape}", out[1].shape)
    return out[0], out[1]


def _mask(mask, shape: tuple[int, ...]) -> np.ndarray | None:
    """(H, W) bool mask (nonzero = inside), or None."""
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != tuple(shape[:2]):
        raise ProcamError("mask", f"must have the images' shape {tuple(shape[:2])}", m.shape)
    m = m != 0
    if not m.any():
        raise ProcamError("mask", "is empty")
    return m


def psnr(a, b, mask=None, peak: float = 255.0) -> float:
    """Peak signal-to-noise ratio (dB) of images a, b (H, W) or (H, W, C).

    10·log10(peak² / MSE), MSE over all pixels and channels, or over the pixels where the
    (H, W) ``mask`` is nonzero (all channels). Identical images give inf.
    """
    x, y = _image_pair(a, b)
    m = _mask(mask, x.shape)
    if not (peak > 0):
        raise ProcamError("peak", "must be > 0", peak)
    err = (x - y) ** 2
    mse = float(err.mean() if m is None else err[m].mean())
    return math.inf if mse == 0.0 else 10.0 * math.log10(peak * peak / mse)


def ssim_map(a, b) -> np.ndarray:
    """SSIM map (H, W) of images (H, W) or (H, W, C), channels averaged; see :func:`ssim`.

    Local statistics by cv2.GaussianBlur (11x11, sigma 1.5, BORDER_REFLECT_101) in float64.
    """
    x, y = _image_pair(a, b)
    if x.shape[0] < SSIM_WIN or x.shape[1] < SSIM_WIN:
        raise ProcamError("a", f"is smaller than the {SSIM_WIN}x{SSIM_WIN} SSIM window", x.shape)
    c1, c2 = (SSIM_K1 * SSIM_L) ** 2, (SSIM_K2 * SSIM_L) ** 2
    if x.ndim == 2:
        x, y = x[..., None], y[..., None]
    maps = []
    for ch in range(x.shape[2]):
        xc, yc = np.ascontiguousarray(x[..., ch]), np.ascontiguousarray(y[..., ch])

        def blur(img):
            return cv2.GaussianBlur(img, (SSIM_WIN, SSIM_WIN), SSIM_SIGMA, sigmaY=SSIM_SIGMA,
                                    borderType=cv2.BORDER_REFLECT_101)

        mx, my = blur(xc), blur(yc)
        vx, vy, cxy = blur(xc * xc) - mx * mx, blur(yc * yc) - my * my, blur(xc * yc) - mx * my
        maps.append(((2 * mx * my + c1) * (2 * cxy + c2))
                    / ((mx * mx + my * my + c1) * (vx + vy + c2)))
    return np.mean(maps, axis=0)


def ssim(a, b, mask=None) -> float:
    """Structural similarity (Wang et al. 2004) of images a, b (H, W) or (H, W, C), 0–255.

    Gaussian window 11x11, sigma 1.5, K1 = 0.01, K2 = 0.03, L = 255. Colour images: SSIM per
    channel, maps averaged over channels (as skimage's channel_axis; convert to grey first
    for a luma SSIM). The map is averaged over the interior (5 px from the border dropped,
    Wang's "valid" region), and with an (H, W) ``mask`` over the interior pixels where the
    mask is nonzero. Each map value sees its 11x11 neighbourhood, so pixels within 5 px
    inside the mask's edge still feel differences just outside it (erode the mask by 5 px
    to exclude them). Images need at least 11x11 px. 1.0 for identical images.
    """
    smap = ssim_map(a, b)
    m = _mask(mask, smap.shape)
    r = SSIM_WIN // 2
    inner = np.zeros(smap.shape, bool)
    inner[r:smap.shape[0] - r, r:smap.shape[1] - r] = True
    if m is not None:
        inner &= m
        if not inner.any():
            raise ProcamError("mask", f"has no pixel at least {r} px from the image border")
    return float(smap[inner].mean())


def region_box(corners_px, margin: float, shape) -> tuple[int, int, int, int]:
    """Crop box (y0, y1, x0, x1) around a polygon, e.g. a tag's (4, 2) detected corners.

    ``corners_px`` (K, 2) (x, y) pixel coordinates (OpenCV: pixel centres at integers).
    The corners' bounding box grows by ``margin`` times its width (x) and height (y) on
    each side, then takes every pixel it touches, clipped to ``shape`` (H, W[, C]); use as
    ``image[y0:y1, x0:x1]``. Raises ProcamError if the box misses the image.
    """
    c = np.asarray(corners_px, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 2:
        raise ProcamError("corners_px", "must be a (K, 2) array of (x, y) pixel corners, K >= 2", c.shape)
    if not np.all(np.isfinite(c)):
        raise ProcamError("corners_px", "contains NaN or inf")
    try:
        margin = float(margin)
    except (TypeError, ValueError):
        raise ProcamError("margin", "must be a number", margin) from None
    if not (math.isfinite(margin) and margin >= 0):
        raise ProcamError("margin", "must be a finite number >= 0", margin)
    shape = tuple(shape)
    if len(shape) < 2 or shape[0] < 1 or shape[1] < 1:
        raise ProcamError("shape", "must be an image shape (H, W[, C])", shape)
    h, w = int(shape[0]), int(shape[1])
    (xmin, ymin), (xmax, ymax) = c.min(0), c.max(0)
    dx, dy = margin * (xmax - xmin), margin * (ymax - ymin)
    # Pixel i covers [i - 0.5, i + 0.5): touched pixels are round-down(x + 0.5).
    x0 = max(int(math.floor(xmin - dx + 0.5)), 0)
    x1 = min(int(math.floor(xmax + dx + 0.5)) + 1, w)
    y0 = max(int(math.floor(ymin - dy + 0.5)), 0)
    y1 = min(int(math.floor(ymax + dy + 0.5)) + 1, h)
    if x0 >= x1 or y0 >= y1:
        raise ProcamError("corners_px", f"box lies outside the {h}x{w} image",
                          [[float(v) for v in row] for row in c])
    return y0, y1, x0, x1


# ------------------------------------------------------------------ the ratio of two sets' errors


def median_ratio(errors_a, groups_a, errors_b, groups_b, rng: np.random.Generator, resamples: int = 2000,
                 level: float = 0.9) -> dict:
    """How many times set a's median error is set b's, with a bootstrap interval over groups.

    ``errors_a`` (N,), ``errors_b`` (M,): one non-negative error per frame (e.g. the open
    loop's L2, mm); ``groups_a`` (N,), ``groups_b`` (M,): each frame's group (its sequence).
    Frames of one sequence share a scene, so their errors are not independent: the interval
    resamples whole groups of each set with replacement (``resamples`` times, from ``rng``)
    and gives the central ``level`` of the ratio's bootstrap distribution (percentiles,
    numpy's linear interpolation). Returns ``ratio`` (median(a) / median(b)), ``low``,
    ``high``, ``level``, ``resamples``, ``medians`` [a, b], ``groups`` [a, b] and
    ``frames`` [a, b]. ``ratio`` is inf where b's median is 0."""
    rng = _rng(rng)
    resamples = _int_at_least(resamples, 1, "resamples")
    if not 0 < level < 1:
        raise ProcamError("level", "must lie in (0, 1)", level)
    sets = []
    for e, g, name in ((errors_a, groups_a, "a"), (errors_b, groups_b, "b")):
        e = np.asarray(e, float)
        g = np.asarray(g).tolist()
        if e.ndim != 1 or len(e) == 0 or not np.all(np.isfinite(e)) or np.any(e < 0):
            raise ProcamError(f"errors_{name}", "must be a non-empty 1-D array of finite errors >= 0", e.shape)
        if len(g) != len(e):
            raise ProcamError(f"groups_{name}", f"must give one group per error ({len(e)})", len(g))
        by = {}  # group -> its frames' errors, in first-seen order (the draw does not depend on sorting)
        for x, k in zip(e, g):
            by.setdefault(k, []).append(x)
        sets.append([np.array(v) for v in by.values()])

    def med(parts):
        return float(np.median(np.concatenate(parts)))

    def ratio(ma, mb):
        return ma / mb if mb > 0 else float("inf")

    ma, mb = med(sets[0]), med(sets[1])
    boot = np.empty(resamples)
    for k in range(resamples):
        pa = [sets[0][j] for j in rng.integers(0, len(sets[0]), len(sets[0]))]
        pb = [sets[1][j] for j in rng.integers(0, len(sets[1]), len(sets[1]))]
        boot[k] = ratio(med(pa), med(pb))
    tail = 50.0 * (1.0 - level)
    lo, hi = np.percentile(boot, [tail, 100.0 - tail])
    return {"ratio": ratio(ma, mb), "low": float(lo), "high": float(hi), "level": float(level),
            "resamples": resamples, "medians": [ma, mb], "groups": [len(sets[0]), len(sets[1])],
            "frames": [int(sum(map(len, sets[0]))), int(sum(map(len, sets[1])))]}
