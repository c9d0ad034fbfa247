"""A classical reader of the highlight in the tag plane: a square of known side fitted to the
added light over the tag's known cells.

Why (docs/design.md, "The square fit"): under a glossy tag's broad reflection of the room the
tag's ink adds almost nothing to the frame where the projector lights it (its diffuse part is
scaled by its albedo, the reflection is not), so the highlight is seen on the paper cells
alone. A reader that takes the lit pixels' centroid (a network's footprint, a threshold) then
sits where the paper cells' own centroid is, up to a cell away. A square whose side is known
is still pinned by its paper: where its edges cross the white margin they show, where they do
not the margin stays dark. So the added light ``g`` is modelled, per crop pixel, as

    g = b + (a_paper P + a_ink I + a_beyond T) m(c)

with ``m(c)`` the square's area coverage at centre ``c``, ``P`` / ``I`` the pixel's paper / ink
coverage from the tag's bit pattern, ``T`` the crop beyond the pattern's known region (the
table), and four gains fitted by least squares for every candidate ``c``: the gains take up how
much each kind of surface shows, so the same fit serves a matte tag (all gains alike) and a
drowned ink (``a_ink`` near 0). ``c`` is the candidate that explains most of ``g``. The tag's own
centre in the same crop is fitted to the ambient crop with the same pattern
(:func:`fit_tag_shift`), so a bias of the detector's corners cancels from the displacement.

Coordinates: crop pixel (col, row) covers [col, col + 1] x [row, row + 1] in continuous crop
px, its centre at +0.5 (gen.core.tagimage.tag_plane_crop_matrix); tag-plane x = (u / S - 0.5)
span, y = (0.5 - v / S) span (tag sides, x right, y up).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _erf(x: np.ndarray) -> np.ndarray:
    """erf, vectorised: Abramowitz and Stegun 7.1.26 (absolute error under 1.5e-7, far under
    a coverage's noise; math.erf element by element cost most of a fit)."""
    x = np.asarray(x, np.float64)
    a = np.abs(x)
    t = 1.0 / (1.0 + 0.3275911 * a)
    y = 1.0 - t * (0.254829592 + t * (-0.284496736 + t * (1.421413741 + t * (-1.453152027 + t * 1.061405429)))) \
        * np.exp(-a * a)
    return np.sign(x) * y


SQUARE_CHECK_M = 1e-3
"""The square check's default distance (m, in the tag plane) between the network's reading and
the fit's beyond which the fit's is taken: the success bar (eval.config.EvalConfig.success_m),
by definition, as for the sigma gate; kept by the rule of docs/design.md, "The square check"."""


@dataclass(frozen=True)
class SquareFit:
    """The fitted square in a tag-plane crop."""

    centre_px: tuple[float, float]
    """The square's centre (u, v), continuous crop px from the crop's top-left corner."""
    tag_centre_px: tuple[float, float]
    """The tag's centre (u, v) fitted in the same crop (crop px)."""
    gains: tuple[float, float, float, float]
    """(b, a_paper, a_ink, a_beyond): the fit's background and the added light over each kind
    of surface (units of ``g``)."""
    explained: float
    """The fraction of ``g``'s variance about its mean that the fit explains (0-1)."""
    side_px: tuple[float, float] = (0.0, 0.0)
    """The side the fit took along u and v (crop px; :data:`SIDE_STEPS`)."""

    def displacement(self, size: int, span: float) -> np.ndarray:
        """(2,) the square's centre from the tag's, tag sides (x right, y up), in a crop of
        ``size`` px over ``span`` tag sides."""
        k = span / size
        return np.array([(self.centre_px[0] - self.tag_centre_px[0]) * k,
                         -(self.centre_px[1] - self.tag_centre_px[1]) * k])


def coverage(size: int, centres: np.ndarray, side: float, blur: float = 0.0) -> np.ndarray:
    """(size, n): the square's profile along one axis at pixel x (spanning [x, x + 1]) for each
    centre c of ``centres`` (n,): the length of the span inside [c - side/2, c + side/2]
    (``side`` >= 1 px), or with ``blur`` > 0 that box convolved with a Gaussian of std ``blur``
    px (the projector's defocus) and averaged over the pixel (its variance plus 1/12)."""
    x = np.arange(size, dtype=np.float64)[:, None] + 0.5
    r = x - np.asarray(centres, np.float64)[None, :]
    if blur <= 0:
        return np.clip(side / 2 + 0.5 - np.abs(r), 0.0, 1.0)
    k = 1.0 / (np.sqrt(2.0) * np.sqrt(blur * blur + 1.0 / 12.0))
    return 0.5 * (_erf((r + side / 2) * k) - _erf((r - side / 2) * k))


def _regions(paper: np.ndarray, weight: np.ndarray | None = None):
    """(P, I, T, W): paper, ink and beyond-the-pattern coverage (S, S), each times the pixel's
    weight W (S, S; 0 or 1: :func:`readable`; None: all 1), and W."""
    known = np.isfinite(paper)
    W = np.ones(paper.shape) if weight is None else np.asarray(weight, np.float64)
    P = np.where(known, paper, 0.0).astype(np.float64)
    I = np.where(known, 1.0 - P, 0.0)
    return P * W, I * W, (~known) * W, W


def _scores(g: np.ndarray, regions, side, us: np.ndarray, vs: np.ndarray, ridge: float, blur: float = 0.0):
    """(explained (nv, nu), gains (nv, nu, 4)) for every candidate centre (us[i], vs[j]) of a
    square of ``side`` px (or (along u, along v)), by least squares over the pixels
    :func:`_regions`' weight keeps (binary, so ``W R_k R_l`` is the product of the weighted
    regions)."""
    S = g.shape[0]
    su, sv = (side, side) if np.ndim(side) == 0 else side
    Cu, Cv = coverage(S, us, su, blur), coverage(S, vs, sv, blur)
    Cu2, Cv2 = Cu * Cu, Cv * Cv
    P, I, T, W = regions
    R = (P, I, T)

    def corr(M, a=Cv, b=Cu):
        return a.T @ M @ b

    shape = (len(vs), len(us))
    G = np.zeros(shape + (4, 4))
    v = np.zeros(shape + (4,))
    G[..., 0, 0] = W.sum()
    v[..., 0] = (W * g).sum()
    cross = {(0, 0): P * P, (0, 1): P * I, (1, 1): I * I, (2, 2): T}  # T is binary: T * T = T
    for k, Rk in enumerate(R):
        G[..., 0, k + 1] = G[..., k + 1, 0] = corr(Rk)
        v[..., k + 1] = corr(Rk * g)
    for (k, l), M in cross.items():
        G[..., k + 1, l + 1] = G[..., l + 1, k + 1] = corr(M, Cv2, Cu2)
    G += ridge * g.size * np.eye(4)
    theta = np.linalg.solve(G, v[..., None])[..., 0]
    explained = (theta * v).sum(-1)
    return np.where(theta[..., 1] > 0, explained, -np.inf), theta


def _peak(score: np.ndarray) -> tuple[int, int, float, float]:
    """(j, i, dv, du): the best cell and its parabolic sub-cell offsets (cells)."""
    j, i = np.unravel_index(int(np.argmax(score)), score.shape)

    def para(a, b, c):
        den = a - 2 * b + c
        return 0.0 if not np.isfinite(den) or den >= 0 else float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))

    du = para(score[j, i - 1], score[j, i], score[j, i + 1]) if 0 < i < score.shape[1] - 1 else 0.0
    dv = para(score[j - 1, i], score[j, i], score[j + 1, i]) if 0 < j < score.shape[0] - 1 else 0.0
    return int(j), int(i), dv, du


def _peak_height(score: np.ndarray) -> float:
    """The score's maximum with the parabolas of :func:`_peak` through it (each axis adds
    ``(a - c)^2 / (8 |a - 2b + c|)``), so fits on the same grid compare at their sub-cell
    optimum, not at whichever falls nearer a grid point."""
    j, i, dv, du = _peak(score)
    h = float(score[j, i])
    for off, a, c in ((du, score[j, i - 1] if i > 0 else None, score[j, i + 1] if i < score.shape[1] - 1 else None),
                      (dv, score[j - 1, i] if j > 0 else None, score[j + 1, i] if j < score.shape[0] - 1 else None)):
        if off != 0.0:
            h += float((a - c) ** 2 / (8.0 * abs(a - 2 * score[j, i] + c)))
    return h


BLURS = (0.0, 0.5, 1.0, 1.5, 2.0)
"""The projector defocus stds (crop px) the fine search tries; the best explains most."""
SIDE_STEPS = tuple(k / 160 for k in range(-6, 3))
"""Changes of the square's side for :func:`fit_square_centre`'s ``sides`` (fractions of the
nominal, both axes alike: -3.75 % to +1.25 %, 0.5 px steps at 80 px). A projector's response
shrinks the lit square: its blur acts on the pattern's values and its gamma then darkens the
blurred rim, so the edge's half level sits inside the drawn one (on the pseudo-real proxy's
trials, gamma 2.2 after a 0.8 px blur, the best side was 2-3 px short of 80). The square
check's ``side`` reader searches these (docs/design.md, "The square's side and clipped
pixels")."""
SQUARE_READERS = ("nominal", "side")
"""The square check's readers (:func:`read_square`): nominal, the highlight's drawn side over
every pixel; side, the side searched (:data:`SIDE_STEPS`) over the pixels the frame can show
(:func:`readable`)."""
SQUARE_READER = "side"
"""The square check's default reader (:data:`SQUARE_READERS`; docs/design.md, "The square's
side and clipped pixels")."""


def reader_problem(reader) -> str | None:
    """What is wrong with ``reader`` as a square check's reader (one line), or None: the one
    check behind every ``--square-reader``."""
    return None if reader in SQUARE_READERS else f"must be one of {', '.join(SQUARE_READERS)}"


SIDE_TEST = 9.0
"""A side other than the nominal is taken only where it explains more than this many times
the residual variance per pixel more of the added light (a likelihood-ratio test of one
more parameter at about 3 sigma), so where an edge cannot be seen (a clipped margin, a
drowned ink) the side stays nominal instead of following noise."""


def fit_square_centre(g: np.ndarray, paper: np.ndarray, side: float, fine: float = 0.125,
                      ridge: float = 1e-6, blurs=BLURS, weight: np.ndarray | None = None, sides=(0.0,)
                      ) -> tuple[tuple[float, float], tuple[float, ...], float, tuple[float, float]]:
    """``((u, v), gains, explained, (side_u, side_v))``: the centre (crop px) of the square of
    about ``side`` px that best explains the added light ``g`` (S, S) over ``paper`` (S, S:
    paper coverage in [0, 1], NaN beyond the pattern's known region;
    gen.core.tagimage.tag_pattern's ``paper``), over the pixels ``weight`` (S, S, bool; None:
    all) keeps (:func:`readable`), and the side it took on each axis.

    Searched on whole pixels over the crop with the nominal side, then at ``fine`` px within
    1.5 px of the best: the defocus of ``blurs`` that explains most; with ``sides`` other than
    0 (changes of the side, fractions of ``side``, both axes alike: :data:`SIDE_STEPS`) the
    side that explains most where it passes :data:`SIDE_TEST`, with the defocus again; and a
    parabola through the best centre and its neighbours. Gains as :class:`SquareFit`;
    ``explained`` as its field. The defaults (every pixel, the nominal side) are the square
    check's ``nominal`` reader (:func:`read_square`)."""
    g = np.asarray(g, np.float64)
    S = g.shape[0]
    R = _regions(paper, weight)
    g = g * R[3]  # ignored pixels add nothing to any sum
    grid = np.arange(S + 1, dtype=np.float64)
    sc, _ = _scores(g, R, side, grid, grid, ridge)
    j, i, _, _ = _peak(sc)
    loc = np.arange(-1.5, 1.5 + 1e-9, fine)
    us, vs = grid[i] + loc, grid[j] + loc
    n = float(R[3].sum())

    def run(b, sd):
        sc, theta = _scores(g, R, sd, us, vs, ridge, b)
        return float(sc.max()), sc, theta, b, sd

    def best_blur(sd):
        return max((run(b, sd) for b in blurs), key=lambda r: r[0])

    best = best_blur((side, side))
    alts = [run(best[3], (side * (1 + k),) * 2) for k in sides if k != 0]
    if alts:  # compared at their sub-cell peaks, against the residual variance per pixel
        height = lambda r: _peak_height(r[1])  # noqa: E731
        noise = max(float((g * g).sum()) - height(best), 0.0) / max(n, 1.0)
        alt = max(alts, key=height)
        if height(alt) - height(best) > SIDE_TEST * noise:
            best = best_blur(alt[4])
    _, sc, theta, _, sides_px = best
    j, i, dv, du = _peak(sc)
    mean = g.sum() / max(n, 1.0)
    var = float((R[3] * (g - mean) ** 2).sum())
    expl = float((sc[j, i] - g.sum() ** 2 / n) / var) if var > 0 and np.isfinite(sc[j, i]) else 0.0
    return ((float(us[i] + du * fine), float(vs[j] + dv * fine)), tuple(float(t) for t in theta[j, i]), expl,
            (float(sides_px[0]), float(sides_px[1])))


def _shift(a: np.ndarray, du: float, dv: float, border: float) -> np.ndarray:
    """``a`` (S, S) moved by (du, dv) px, bilinear; ``border`` where nothing moves in."""
    import cv2

    M = np.float32([[1, 0, du], [0, 1, dv]])
    return cv2.warpAffine(np.asarray(a, np.float32), M, a.shape[::-1], flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=border)


def shift_pattern(paper: np.ndarray, du: float, dv: float) -> np.ndarray:
    """The pattern's ``paper`` map (NaN beyond its known region) moved by (du, dv) crop px; a
    pixel stays known only where all it draws from was known."""
    known = _shift(np.isfinite(paper), du, dv, 0.0) > 0.999
    return np.where(known, _shift(np.nan_to_num(paper, nan=1.0), du, dv, 1.0), np.nan)


def _tag_r2(A: np.ndarray, P: np.ndarray, known: np.ndarray, du: float, dv: float) -> float:
    w = _shift(known, du, dv, 0.0) > 0.999
    p = _shift(P, du, dv, 0.0)[w].astype(np.float64)
    a = A[w]
    pc, ac = p - p.mean(), a - a.mean()
    spp, spa = float(pc @ pc), float(pc @ ac)
    if spp <= 0 or spa <= 0:  # ink darker than paper, or nothing to fit
        return -np.inf
    return spa * spa / spp / max(float(ac @ ac), 1e-12)


def fit_tag_shift(ambient_luma: np.ndarray, paper: np.ndarray, reach: float = 2.0) -> tuple[float, float]:
    """(du, dv) crop px: where the tag's pattern sits in the ambient crop, from where the crop
    puts it (its centre at (S/2, S/2)): the shift whose pattern ``A = alpha + beta P`` (beta > 0)
    explains most of the ambient over the known region, searched at 0.5 px up to ``reach``,
    then at 1/8 px within 0.5 px, with a parabola through the best. (0, 0) when none fits."""
    A = np.asarray(ambient_luma, np.float64)
    known = np.isfinite(paper).astype(np.float32)
    P = np.nan_to_num(paper, nan=0.0).astype(np.float32)
    best = (0.0, 0.0)
    for step, half, refine in ((0.5, reach, False), (0.125, 0.5, True)):  # coarse, then fine about it
        offs = np.arange(-half, half + 1e-9, step)
        score = np.array([[_tag_r2(A, P, known, best[0] + du, best[1] + dv) for du in offs] for dv in offs])
        if not np.isfinite(score).any():
            return 0.0, 0.0
        j, i, dj, di = _peak(score)
        k = step if refine else 0.0  # the parabola only on the fine grid
        best = (best[0] + offs[i] + di * k, best[1] + offs[j] + dj * k)
    return float(best[0]), float(best[1])


def fit_square(added: np.ndarray, ambient_luma: np.ndarray, paper: np.ndarray, side: float,
               weight: np.ndarray | None = None, sides=(0.0,)) -> SquareFit:
    """The square of about ``side`` px (the highlight's side in crop px) in a tag-plane crop:
    ``added`` (S, S) the added light, ``ambient_luma`` (S, S) the ambient crop's luma (any
    linear-ish scale), ``paper`` the tag's pattern; ``weight`` (the pixels fitted over) and
    ``sides`` (the side's changes tried) as :func:`fit_square_centre`'s."""
    S = added.shape[0]
    du, dv = fit_tag_shift(ambient_luma, paper)
    (u, v), gains, expl, side_px = fit_square_centre(added, shift_pattern(paper, du, dv), side, weight=weight,
                                                     sides=sides)
    return SquareFit((u, v), (S / 2 + du, S / 2 + dv), gains, expl, side_px)


def added_difference(x6: np.ndarray, highlight_rgb=(1.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """``(dI (S, S), ambient luma (S, S))``, linear: what the projector adds to the frame,
    weighted by the highlight's colour (its channels normalised to sum 1), and the ambient
    crop's mean over channels, from a tag-plane crop pair ``x6`` (S, S, 6) uint8 sRGB (frame,
    ambient). The difference, not the ratio to the ambient: the albedo that scales it is what
    the fit's per-surface gains take up."""
    from gen.core.camera_pipeline import srgb_to_linear

    lin, amb = srgb_to_linear(x6[..., :3]), srgb_to_linear(x6[..., 3:])
    h = np.asarray(highlight_rgb, np.float64).reshape(3)
    h = h / h.sum() if h.sum() > 0 else np.full(3, 1.0 / 3.0)
    return ((lin - amb) * h).sum(-1), amb.mean(-1)


def read_square(x6: np.ndarray, paper: np.ndarray, span: float, highlight_ratio: float,
                highlight_rgb=(1.0, 0.0, 0.0), reader: str = SQUARE_READER) -> np.ndarray:
    """(2,) tag sides: the highlight's displacement from the tag in a fine tag-plane crop pair
    ``x6`` of ``span`` tag sides, by the square fit (:func:`fit_square`; ``paper``: the tag's
    pattern in that view, ``highlight_ratio``: the highlight's side over the tag's), with the
    fit ``reader`` names (:data:`SQUARE_READERS`)."""
    if reader_problem(reader):
        from gen.core.errors import ProcamError

        raise ProcamError("--square-reader", reader_problem(reader), reader)
    S = x6.shape[0]
    dI, luma = added_difference(x6, highlight_rgb)
    kw = dict(weight=readable(x6[..., :3], highlight_rgb), sides=SIDE_STEPS) if reader == "side" else {}
    return fit_square(dI, luma, paper, S / span * highlight_ratio, **kw).displacement(S, span)


def readable(frame_u8: np.ndarray, highlight_rgb=(1.0, 0.0, 0.0)) -> np.ndarray:
    """(S, S) bool: the pixels whose added light the frame ``frame_u8`` (S, S, 3, sRGB) can
    show: none of the channels the highlight lights (``highlight_rgb`` > 0) is clipped (at or
    over gen.core.tagimage.CLIP_LEVEL). Where one is, the frame cannot rise with the
    projector's light, so the difference reads short: a bright margin under a warm lamp,
    clipped in red, shows a red highlight's edge nowhere (docs/design.md, "The square's side
    and clipped pixels"; :func:`fit_square`'s ``weight``, as the check's ``side`` reader uses it). The
    ambient is at most the frame, so the frame's clipping covers it."""
    from gen.core.tagimage import CLIP_LEVEL  # here: this module is imported by configs, which load no cv2

    lit = np.asarray(highlight_rgb, np.float64).reshape(3) > 0
    if not lit.any():
        lit = np.ones(3, bool)
    return ~np.any(np.asarray(frame_u8)[..., lit] >= CLIP_LEVEL, axis=-1)
