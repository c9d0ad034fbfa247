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

import math

import numpy as np

_erf = np.vectorize(math.erf, otypes=[np.float64])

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


def _regions(paper: np.ndarray):
    known = np.isfinite(paper)
    P = np.where(known, paper, 0.0).astype(np.float64)
    I = np.where(known, 1.0 - P, 0.0)
    return P, I, (~known).astype(np.float64)


def _scores(g: np.ndarray, regions, side: float, us: np.ndarray, vs: np.ndarray, ridge: float, blur: float = 0.0):
    """(explained (nv, nu), gains (nv, nu, 4)) for every candidate centre (us[i], vs[j])."""
    S = g.shape[0]
    Cu, Cv = coverage(S, us, side, blur), coverage(S, vs, side, blur)
    Cu2, Cv2 = Cu * Cu, Cv * Cv
    P, I, T = regions
    R = (P, I, T)

    def corr(M, a=Cv, b=Cu):
        return a.T @ M @ b

    shape = (len(vs), len(us))
    G = np.zeros(shape + (4, 4))
    v = np.zeros(shape + (4,))
    G[..., 0, 0] = g.size
    v[..., 0] = g.sum()
    cross = {(0, 0): P * P, (0, 1): P * I, (1, 1): I * I, (2, 2): T}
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


BLURS = (0.0, 0.5, 1.0, 1.5, 2.0)
"""The projector defocus stds (crop px) the fine search tries; the best explains most."""


def fit_square_centre(g: np.ndarray, paper: np.ndarray, side: float, fine: float = 0.125,
                      ridge: float = 1e-6, blurs=BLURS) -> tuple[tuple[float, float], tuple[float, ...], float]:
    """``((u, v), gains, explained)``: the centre (crop px) of the square of ``side`` px that
    best explains the added light ``g`` (S, S) over ``paper`` (S, S: paper coverage in [0, 1],
    NaN beyond the pattern's known region; gen.core.tagimage.tag_pattern's ``paper``).

    Searched on whole pixels over the crop, then at ``fine`` px within 1.5 px of the best,
    with a parabola through the best and its neighbours. Gains as :class:`SquareFit`;
    ``explained`` as its field."""
    g = np.asarray(g, np.float64)
    S = g.shape[0]
    R = _regions(paper)
    grid = np.arange(S + 1, dtype=np.float64)
    sc, _ = _scores(g, R, side, grid, grid, ridge)
    j, i, _, _ = _peak(sc)
    loc = np.arange(-1.5, 1.5 + 1e-9, fine)
    us, vs = grid[i] + loc, grid[j] + loc
    sc, theta = max((_scores(g, R, side, us, vs, ridge, b) for b in blurs), key=lambda st: float(st[0].max()))
    j, i, dv, du = _peak(sc)
    var = float(((g - g.mean()) ** 2).sum())
    expl = float((sc[j, i] - g.sum() ** 2 / g.size) / var) if var > 0 and np.isfinite(sc[j, i]) else 0.0
    return (float(us[i] + du * fine), float(vs[j] + dv * fine)), tuple(float(t) for t in theta[j, i]), expl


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


def fit_square(added: np.ndarray, ambient_luma: np.ndarray, paper: np.ndarray, side: float) -> SquareFit:
    """The square of ``side`` px (the highlight's side in crop px) in a tag-plane crop:
    ``added`` (S, S) the added light, ``ambient_luma`` (S, S) the ambient crop's luma (any
    linear-ish scale), ``paper`` the tag's pattern (:func:`fit_square_centre`)."""
    S = added.shape[0]
    du, dv = fit_tag_shift(ambient_luma, paper)
    (u, v), gains, expl = fit_square_centre(added, shift_pattern(paper, du, dv), side)
    return SquareFit((u, v), (S / 2 + du, S / 2 + dv), gains, expl)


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
                highlight_rgb=(1.0, 0.0, 0.0)) -> np.ndarray:
    """(2,) tag sides: the highlight's displacement from the tag in a fine tag-plane crop pair
    ``x6`` of ``span`` tag sides, by the square fit (:func:`fit_square`; ``paper``: the tag's
    pattern in that view, ``highlight_ratio``: the highlight's side over the tag's)."""
    S = x6.shape[0]
    dI, luma = added_difference(x6, highlight_rgb)
    return fit_square(dI, luma, paper, S / span * highlight_ratio).displacement(S, span)
