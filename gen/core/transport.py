"""Render once, relight many: frames composited from light-transport bases (no bpy).

For direct light from a point projector (docs/design.md#render-once-relight-many):

    frame = Σ_k gain_k ⊙ group_k + projector_white ⊙ F[emission ∘ π_proj](X)

``group_k`` are the Cycles light-group passes of one render (the world and each lamp; their
sum with unit gains is the ambient light), ``projector_white`` is the projector's pass with
it emitting white, ``X`` the surface point seen through each pixel and π_proj the
projection into the projector image with the *true* extrinsic. ``F`` is the camera's pixel
filter: Cycles averages each pixel's samples over Blender's default Blackman-Harris filter
(``filter_width`` 1.5 px; Cycles doubles it, so the support is ±1.5 px, σ = 0.42 px), and so
does the compositor: wherever the sampled pattern varies near a pixel, the emission is
sampled at :data:`FOOTPRINT_TAPS` sub-pixel offsets on the pixel's tangent plane (from
the Position and Normal passes) and averaged with Blackman-Harris weights; elsewhere one
sample at the pixel centre is exact. Sampling uses Blender's Image Texture filtering
(Linear = bilinear between pixel centres, Closest = nearest, CLIP = black outside).

Cycles writes the Position pass from each pixel's first sample only (measured with Blender
5.0.1: at the pixel centre to 0.001 px) and the Normal pass averaged over the samples. The
footprint is the pixel's tangent plane: the pixel-centre ray meets the plane through the
Position sample along the normal, and the taps follow that plane (bases without normals
estimate them from the positions).

Limits (measured in tests/test_transport.py and benchmarks/relight.py):
- light that bounces off the lit scene is rendered with a white pattern, so indirect
  light from the pattern is approximated by ``projector_white``'s indirect part scaled
  by the pattern at the *receiving* point;
- the filter is applied to the pattern, not to the product with ``projector_white``, so
  where the projector's light itself changes within a pixel (albedo and shadow edges)
  the product is approximated;
- at silhouettes the footprint stays on the surface of the pixel's first sample.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from gen.core import geometry as geo
from gen.core.camera_pipeline import kelvin_to_rgb
from gen.core.dataset_format import frame_labels
from gen.core.draws import draw_offset, uniform
from gen.core.errors import ProcamError
from gen.core.io import read_exr, write_exr
from gen.core.spec import SceneSpec

BASES_FILE = "bases.exr"

#: Blender's default pixel filter: Blackman-Harris, ``filter_width`` 1.5 px. Cycles builds
#: its filter table over ±filter_width for this filter (film.cpp doubles the width), and
#: draws x and y offsets independently (a separable filter).
FILTER_WIDTH_PX = 1.5
#: Spacing of the footprint taps (camera px): 5 x 5 taps over ±1 px less the 4 corners (21;
#: the Blackman-Harris weight beyond ±1 px is under 0.6 % of the centre's). A 1-D model of the test rig's edge (a
#: bilinear-filtered projector step, 0.55 camera px per projector px) puts the tap
#: approximation within 0.3 % RMS (2.7 % max) of the continuous filter; 0.25 px spacing
#: (81 taps) gains 0.2 % and costs 3x.
TAP_STEP_PX = 0.5


def blackman_harris(x: np.ndarray, width: float = FILTER_WIDTH_PX) -> np.ndarray:
    """Cycles' Blackman-Harris pixel filter (unnormalized) at offsets ``x`` (px), support ±width."""
    x = np.asarray(x, np.float64)
    v = 2 * np.pi * (x / (2 * width) + 0.5)
    f = 0.35875 - 0.48829 * np.cos(v) + 0.14128 * np.cos(2 * v) - 0.01168 * np.cos(3 * v)
    return np.where(np.abs(x) <= width, f, 0.0)


def footprint_taps(width: float = FILTER_WIDTH_PX, step: float = TAP_STEP_PX) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel offsets (K, 2) (px, x and y) and their weights (K,) summing to 1."""
    n = int(math.floor((width - 1e-9) / step))
    o = np.arange(-n, n + 1) * step
    w1 = blackman_harris(o, width)
    ox, oy = np.meshgrid(o, o)
    w = np.outer(w1, w1).ravel()
    keep = w >= 5e-3 * w.max()  # the 4 corner taps of 5 x 5 (0.3 % of the weight together) go
    offs = np.stack([ox.ravel(), oy.ravel()], axis=1)[keep]
    return offs.astype(np.float32), (w[keep] / w[keep].sum()).astype(np.float32)


FOOTPRINT_TAPS = footprint_taps()
_TAPS_T = (np.ascontiguousarray(FOOTPRINT_TAPS[0].T), FOOTPRINT_TAPS[1])  # (2, K) offsets, (K,) weights


@dataclass(frozen=True)
class Bases:
    """Per-scene light-transport bases, all (H, W, 3) float32, camera image grid."""

    ambient: np.ndarray
    """Everything but the projector (world, lamps), linear radiance (the sum of ``groups``)."""
    projector: np.ndarray
    """The projector alone, emitting white (1.0) over its whole image, linear radiance."""
    position: np.ndarray
    """World position (m) of the first hit of each pixel's first Cycles sample; zeros where
    nothing was hit."""
    normal: np.ndarray | None = None
    """World shading normal (unit vector, averaged over the pixel's samples); None in bases
    written before light groups and normals were stored (then estimated from positions)."""
    groups: tuple[tuple[str, np.ndarray], ...] = ()
    """The ambient light per emitter: (light-group name, linear radiance) for ``world`` and
    each ``lamp_<i>`` (spec.lights order); empty when only the sum was stored."""

    def group_names(self) -> tuple[str, ...]:
        return tuple(n for n, _ in self.groups) if self.groups else ("ambient",)

    def save(self, path) -> None:
        """Half-float colour and normals, float32 position (half would be 0.2 mm at 0.5 m), ZIP.

        With light groups only the groups are stored (ambient is their sum)."""
        layers = {"projector": self.projector, "position": self.position}
        if self.groups:
            layers.update({f"group_{n}": a for n, a in self.groups})
        else:
            layers["ambient"] = self.ambient
        if self.normal is not None:
            layers["normal"] = self.normal
        write_exr(path, layers, half=tuple(k for k in layers if k != "position"))

    @staticmethod
    def load(path) -> "Bases":
        layers = read_exr(path)
        return Bases._from_layers(layers, "group_", "ambient", "projector", "position", "normal")

    @staticmethod
    def from_render(layers: dict[str, np.ndarray]) -> "Bases":
        """From blender_scenes.render(data_passes=True) layers."""
        return Bases._from_layers(layers, "Combined_", "Combined_ambient", "Combined_projector", "Position", "Normal")

    @staticmethod
    def _from_layers(layers, prefix, ambient, projector, position, normal) -> "Bases":
        groups = [(k[len(prefix):], layers[k][..., :3]) for k in layers
                  if k.startswith(prefix) and k not in (ambient, projector)]
        groups.sort(key=lambda g: (g[0] != "world", len(g[0]), g[0]))  # world, lamp_0, lamp_1, ..., lamp_10
        if groups:
            amb = np.sum([a for _, a in groups], axis=0, dtype=np.float32)
        else:
            amb = layers[ambient][..., :3]
        n = layers[normal][..., :3] if normal in layers else None
        return Bases(amb, layers[projector][..., :3], layers[position][..., :3], n, tuple(groups))


def _camera_rays(spec: SceneSpec, h: int, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World rays through pixel centres, (H*W, 3), scaled to unit camera-z; their
    derivatives per pixel in x and y (3,); the camera centre (3,); all float32."""
    c = spec.camera
    Rw = c.T[:3, :3]
    K_inv = np.linalg.inv(c.K)
    M = (Rw @ K_inv).astype(np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    rays = xx.reshape(-1, 1) * M[:, 0] + yy.reshape(-1, 1) * M[:, 1] + M[:, 2]
    return rays, M[:, 0], M[:, 1], c.T[:3, 3].astype(np.float32)


def _estimate_normals(position: np.ndarray) -> np.ndarray:
    """Normals from the cross product of smoothed position gradients (bases without a Normal pass)."""
    P = cv2.blur(position.astype(np.float32), (5, 5))
    dx = np.zeros_like(P)
    dy = np.zeros_like(P)
    dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dy[1:-1] = P[2:] - P[:-2]
    return np.cross(dx, dy)


def pixel_footprints(spec: SceneSpec, position: np.ndarray, normal: np.ndarray | None):
    """Pixel-centre surface points and their derivatives along the image axes.

    Returns (X (H*W, 3) world m, dX/dx (H*W, 3), dX/dy (H*W, 3) m per px, all float32;
    valid (H*W,)).
    X is the pixel-centre ray's intersection with the plane through the Position sample
    along the normal; where that is ill-posed (no hit, grazing, or the plane point lies
    more than 2 px of footprint from the sample: a silhouette), X is the sample itself and
    the derivatives are zero (a point sample).
    """
    h, w = position.shape[:2]
    f32 = np.float32
    Xs = position.reshape(-1, 3).astype(f32)
    n = (normal if normal is not None else _estimate_normals(position)).reshape(-1, 3).astype(f32)
    r, a, b, C = _camera_rays(spec, h, w)  # float32 throughout: 0.1 um at 1 m, 10x faster than float64
    length = lambda v: np.sqrt(np.einsum("ij,ij->i", v, v))  # noqa: E731
    nlen, rlen = length(n), length(r)
    with np.errstate(divide="ignore", invalid="ignore"):
        nn = n / nlen[:, None]
        nr = np.einsum("ij,ij->i", nn, r)
        t = np.einsum("ij,ij->i", nn, Xs - C) / nr
        X = C + t[:, None] * r
        # dX/dδ for the ray r + δ a on the fixed plane: t (a - (n·a / n·r) r)
        dXdx = t[:, None] * (a[None] - (nn @ a / nr)[:, None] * r)
        dXdy = t[:, None] * (b[None] - (nn @ b / nr)[:, None] * r)
        px_m = length(dXdx) + length(dXdy)
        valid = ((nlen > 1e-6) & (np.abs(nr) > 0.02 * rlen) & (t > 0) & np.isfinite(px_m)
                 & (length(X - Xs) <= 2.0 * px_m) & (np.abs(Xs).sum(axis=1) > 0))
    X[~valid] = Xs[~valid]
    dXdx[~valid] = 0.0
    dXdy[~valid] = 0.0
    return X, dXdx, dXdy, valid


def projector_coords(spec: SceneSpec, X_world: np.ndarray, dX: tuple[np.ndarray, ...] = ()):
    """π_proj of world points (N, 3) with the true extrinsic -> (u, v) (N,) projector px
    (-1e6 behind the projector: sampled as black), and for each derivative dX (N, 3) in
    ``dX`` the derivative (du, dv)."""
    T = geo.invert_T(spec.T_world_from_proj)
    P = X_world @ T[:3, :3].T + T[:3, 3]
    K = spec.projector.K
    with np.errstate(divide="ignore", invalid="ignore"):
        z = P[:, 2]
        u = K[0, 0] * P[:, 0] / z + K[0, 2]
        v = K[1, 1] * P[:, 1] / z + K[1, 2]
        ders = []
        for d in dX:
            dP = d @ T[:3, :3].T
            ders.append((K[0, 0] * (dP[:, 0] * z - P[:, 0] * dP[:, 2]) / z ** 2,
                         K[1, 1] * (dP[:, 1] * z - P[:, 1] * dP[:, 2]) / z ** 2))
    bad = ~(z > 1e-6)
    u[bad] = -1e6
    v[bad] = -1e6
    for du, dv in ders:
        du[bad] = 0.0
        dv[bad] = 0.0
    return u, v, ders


def projector_maps(spec: SceneSpec, position: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """π_proj of each pixel's world position with the true extrinsic -> (map_u, map_v).

    Both (H, W) float32 projector pixel coordinates (OpenCV convention), for cv2.remap;
    pixels behind the projector get -1e6 (sampled as black).
    """
    h, w = position.shape[:2]
    u, v, _ = projector_coords(spec, position.reshape(-1, 3).astype(np.float64))
    return u.reshape(h, w).astype(np.float32), v.reshape(h, w).astype(np.float32)


#: Channel weights that turn a sampled pattern into one value for change detection
#: (incommensurate, so no change of one channel cancels another's).
_DETECT_W = np.array([[1.0, 1.618034, 2.718282, 3.141593]], np.float32)
_DETECT_K = np.ones((5, 5), np.uint8)
#: Block size (camera px) of the compositor's map bounds (Compositor.window).
_BLOCK = 16


def _block_bounds(map_u: np.ndarray, map_v: np.ndarray, jacobian: np.ndarray, projector: np.ndarray):
    """Per _BLOCK x _BLOCK block of camera pixels, the projector box (umin, umax, vmin, vmax)
    (each (H/B, W/B)) that its pixels' footprint taps can reach: centres ± the taps' reach
    (±2.5 camera px through each pixel's Jacobian, past the ±1.5 px filter and the 5 x 5
    change detection) ± 1 projector px of bilinear support. Pixels the projector does not
    light (``projector`` base 0: the composite adds 0 there whatever is sampled) and pixels
    behind it (maps at -1e6) count for nothing; a block of only those gets an empty box."""
    h, w = map_u.shape
    B = _BLOCK
    ph, pw = (-h) % B, (-w) % B
    reach_u = 2.5 * (np.abs(jacobian[..., 0]) + np.abs(jacobian[..., 1])) + 1.0
    reach_v = 2.5 * (np.abs(jacobian[..., 2]) + np.abs(jacobian[..., 3])) + 1.0
    valid = ((map_u > -1e5) & (map_v > -1e5) & np.isfinite(reach_u) & np.isfinite(reach_v)
             & (projector.max(axis=-1) > 0))

    def pool(a, fill, op):
        a = np.where(valid, a, fill)
        a = np.pad(a, ((0, ph), (0, pw)), constant_values=fill)
        return op(a.reshape((h + ph) // B, B, (w + pw) // B, B), axis=(1, 3))

    return (pool(map_u - reach_u, np.inf, np.min), pool(map_u + reach_u, -np.inf, np.max),
            pool(map_v - reach_v, np.inf, np.min), pool(map_v + reach_v, -np.inf, np.max))


class Compositor:
    """Composites any projector emission (and relit ambient light) for one scene in milliseconds.

    ``footprint=False`` samples the pattern once at each pixel centre (no pixel filter).
    """

    def __init__(self, spec: SceneSpec, bases: Bases, footprint: bool = True):
        self.spec = spec
        self.bases = bases
        self.footprint = footprint
        h, w = bases.position.shape[:2]
        X, dXdx, dXdy, self.valid = pixel_footprints(spec, bases.position, bases.normal)
        u, v, ((dudx, dvdx), (dudy, dvdy)) = projector_coords(spec, X, (dXdx, dXdy))
        f32 = lambda a: a.reshape(h, w).astype(np.float32)  # noqa: E731
        self.map_u, self.map_v = f32(u), f32(v)
        # camera rays that hit nothing (the world; Position (0, 0, 0)) see no projector light:
        # sampled black, not the pattern at the world origin
        empty = ~np.any(bases.position[..., :3] != 0, axis=-1)
        self.map_u[empty], self.map_v[empty] = -1e6, -1e6
        self.jacobian = np.stack([f32(dudx), f32(dudy), f32(dvdx), f32(dvdy)], axis=-1)
        """(H, W, 4) du/dx, du/dy, dv/dx, dv/dy: projector px per camera px at each pixel."""
        self._interp = cv2.INTER_LINEAR if spec.projector.interpolation == "Linear" else cv2.INTER_NEAREST
        # fixed-point maps: about twice as fast to remap, 1/32 px interpolation steps
        self._m1, self._m2 = cv2.convertMaps(self.map_u, self.map_v, cv2.CV_16SC2)
        self._means = None  # per-group mean radiance, for meter_ratio
        self._blocks = _block_bounds(self.map_u, self.map_v, self.jacobian, bases.projector)

    @property
    def nbytes(self) -> int:
        """Memory held by the bases and the projector maps (bytes)."""
        b = self.bases
        arrays = [b.ambient, b.projector, b.position, b.normal, *(a for _, a in b.groups), self.valid,
                  self.map_u, self.map_v, self.jacobian, self._m1, self._m2, *self._blocks]
        return int(sum(a.nbytes for a in arrays if a is not None))

    def sample(self, emission: np.ndarray, region=None) -> np.ndarray:
        """F[emission ∘ π_proj]: the projector image seen through each camera pixel (H, W, C).

        ``region`` (x0, y0, x1, y1) restricts it to that window of the camera image.
        """
        e = np.ascontiguousarray(emission, dtype=np.float32)
        m1, m2 = self._m1, self._m2
        x0, y0 = 0, 0
        if region is not None:
            x0, y0, x1, y1 = region
            m1, m2 = np.ascontiguousarray(m1[y0:y1, x0:x1]), np.ascontiguousarray(m2[y0:y1, x0:x1])
        s = cv2.remap(e, m1, m2, self._interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if s.ndim == 2:
            s = s[..., None]
        if self.footprint:
            self._filter_footprints(e, s, x0, y0)
        return s

    def _filter_footprints(self, e: np.ndarray, s: np.ndarray, x0: int, y0: int) -> None:
        """Replace, in place, the centre samples of pixels whose 5 x 5 neighbourhood of
        centre samples is not constant (the footprint, ±1.5 px, may see a change) by the
        Blackman-Harris-weighted mean over the footprint taps. Changes narrower than the
        sample spacing could hide between centre samples only where a projector pixel is
        under half a camera pixel."""
        c = s.shape[2]
        g = s[..., 0] if c == 1 else cv2.transform(s, _DETECT_W[:, :c])
        # 8-bit detection (a third of the float morphology's cost): changes under 1/510 of
        # the pattern's full scale are not refined (their footprint mean differs from the
        # centre sample by less than that)
        g8 = cv2.convertScaleAbs(g, alpha=255.0 / float(_DETECT_W[0, :c].sum()))
        idx = np.flatnonzero(cv2.morphologyEx(g8, cv2.MORPH_GRADIENT, _DETECT_K))
        if idx.size == 0:
            return
        ys, xs = np.divmod(idx, s.shape[1])
        gx, gy = xs + x0, ys + y0
        offs_t, wts = _TAPS_T
        J = self.jacobian[gy, gx]  # (N, 4)
        tu = self.map_u[gy, gx][:, None] + J[:, :2] @ offs_t  # (N, K) projector px
        tv = self.map_v[gy, gx][:, None] + J[:, 2:] @ offs_t
        # cv2.remap wants maps under 32767 rows and columns: lay the taps out in rows of 2048
        total = tu.size
        pad = (-total) % 2048
        mu = np.pad(tu.ravel(), (0, pad)).reshape(-1, 2048)
        mv = np.pad(tv.ravel(), (0, pad)).reshape(-1, 2048)
        taps = cv2.remap(e, mu, mv, self._interp, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        taps = taps.reshape(-1, c)[:total].reshape(len(xs), len(wts), c)
        s[ys, xs] = wts @ taps

    def ambient(self, gains: dict | None = None, region=None) -> np.ndarray:
        """Ambient light (H, W, 3): the bases' own, or Σ_k gains[k] ⊙ group_k for a relit
        scene (``gains`` from :meth:`Lighting.gains`; groups missing from it keep gain 1)."""
        if gains is None:
            amb = self.bases.ambient
            return amb if region is None else amb[region[1]:region[3], region[0]:region[2]]
        groups = self.bases.groups or (("ambient", self.bases.ambient),)
        out = None
        for name, a in groups:
            if region is not None:
                a = a[region[1]:region[3], region[0]:region[2]]
            g = np.asarray(gains.get(name, (1.0, 1.0, 1.0)), np.float32)
            out = a * g if out is None else cv2.add(out, a * g)
        return out

    def meter_ratio(self, gains: dict) -> float:
        """How a scene meter (gen.render.meter_scene: mean luma of the ambient light plus the
        projector's highlight at the true pose) changes its gain when the ambient light is
        relit with ``gains``: old mean / new mean (means of the bases, cached)."""
        from gen.core.camera_pipeline import LUMA
        from gen.core.pattern import highlight_emission

        if self._means is None:
            groups = self.bases.groups or (("ambient", self.bases.ambient),)
            proj = self.sample(highlight_emission(self.spec, self.spec.projector.T)) * self.bases.projector
            self._means = ({n: a.reshape(-1, 3).mean(axis=0) for n, a in groups}, proj.reshape(-1, 3).mean(axis=0))
        means, proj = self._means
        luma = np.asarray(LUMA)
        old = float((sum(means.values()) + proj) @ luma)
        new = float((sum(np.asarray(gains.get(n, (1.0, 1.0, 1.0))) * m for n, m in means.items()) + proj) @ luma)
        return old / new if new > 0 else 1.0

    def window(self, support) -> tuple[int, int, int, int] | None:
        """The camera window (x0, y0, x1, y1) holding every pixel whose footprint can sample
        the projector box ``support`` (u0, v0, u1, v1); None when no pixel can."""
        B, (umin, umax, vmin, vmax) = _BLOCK, self._blocks
        u0, v0, u1, v1 = support
        hit = (umax >= u0) & (umin <= u1) & (vmax >= v0) & (vmin <= v1)
        if not hit.any():
            return None
        rows, cols = np.flatnonzero(hit.any(axis=1)), np.flatnonzero(hit.any(axis=0))
        h, w = self.map_u.shape
        return (int(cols[0] * B), int(rows[0] * B), int(min((cols[-1] + 1) * B, w)), int(min((rows[-1] + 1) * B, h)))

    def composite(self, emission: np.ndarray, region=None, gains: dict | None = None, support=None,
                  ambient: np.ndarray | None = None) -> np.ndarray:
        """Linear frame (H, W, 3) float32 for a projector emission (H_p, W_p, 3|1).

        ``emission`` is what :func:`gen.core.pattern.projector_emission` returns; ``region``
        (x0, y0, x1, y1) composites only that window of the frame; ``gains`` relights the
        ambient light (:meth:`ambient`); ``support`` (u0, v0, u1, v1), a projector box
        outside which the emission is 0 (gen.core.pattern.highlight_support), lets the full
        frame resample only the pixels that can see it (the same frame, bit for bit).
        ``ambient``: :meth:`ambient` ``(gains, region)`` already computed (not modified), for
        a second emission under the same light (with ``region``; ignored with ``support``).
        """
        if support is not None and region is None:
            win = self.window(support)
            out = self.ambient(gains)
            out = out.copy() if gains is None else out  # relit: already a new array
            if win is not None:
                x0, y0, x1, y1 = win
                out[y0:y1, x0:x1] += self.sample(emission, win) * self.bases.projector[y0:y1, x0:x1]
            return out
        proj = self.bases.projector
        if region is not None:
            x0, y0, x1, y1 = region
            proj = proj[y0:y1, x0:x1]
        amb = self.ambient(gains, region) if ambient is None else ambient
        s = self.sample(emission, region)
        if s.shape[2] == 1:
            s = s * proj
        else:
            s *= proj
        s += amb
        return s


@dataclass(frozen=True)
class Lighting:
    """A re-drawn lighting of one scene's world and lamps, applied at composite time
    (the lamps keep their kind, position and size; only power and colour change)."""

    world_strength: float
    """World background strength (Blender units, ~W/m^2/sr)."""
    world_color: tuple[float, float, float]
    """World colour, linear RGB in [0, 1]."""
    lamp_power_w: tuple[float, ...] = ()
    """Power of each lamp (W), in spec.lights order."""
    lamp_color: tuple[tuple[float, float, float], ...] = ()
    """Colour of each lamp, linear RGB with max channel 1 (from a colour temperature)."""

    def gains(self, spec: SceneSpec) -> dict[str, tuple[float, float, float]]:
        """Per light group, the RGB gain that turns the bases' light into this lighting
        (``ambient``: the world's strength ratio, for bases stored without groups)."""
        def ratio(new_p, old_p, new_c, old_c):
            if old_p <= 0:
                return (0.0, 0.0, 0.0)  # nothing was rendered to scale
            return tuple(float(new_p / old_p * (n / o if o > 0 else 0.0)) for n, o in zip(new_c, old_c))

        w = spec.world
        out = {"world": ratio(self.world_strength, w.strength, self.world_color, w.color)}
        out["ambient"] = (self.world_strength / w.strength if w.strength > 0 else 1.0,) * 3
        for i, (l, p, c) in enumerate(zip(spec.lights, self.lamp_power_w, self.lamp_color)):
            out[f"lamp_{i}"] = ratio(p, l.power_w, c, l.color)
        return out

    def apply(self, spec: SceneSpec) -> SceneSpec:
        """``spec`` with this lighting (what a Cycles render of the relit scene is given)."""
        lights = tuple(dataclasses.replace(l, power_w=float(p), color=tuple(c))
                       for l, p, c in zip(spec.lights, self.lamp_power_w, self.lamp_color))
        world = dataclasses.replace(spec.world, strength=float(self.world_strength), color=tuple(self.world_color))
        return dataclasses.replace(spec, world=world, lights=lights)


def draw_lighting(spec: SceneSpec, rng: np.random.Generator, ranges) -> Lighting:
    """A new lighting for ``spec`` from the randomization ranges ``ranges``
    (a :class:`LightRanges`, or a gen.config.RandomizeConfig), as a scene of the dataset would draw it."""
    level = uniform(rng, ranges.light_level)
    strength = uniform(rng, ranges.world_strength) * level
    color = tuple(uniform(rng, ranges.world_color) for _ in range(3))
    powers, colors = [], []
    for _ in spec.lights:
        powers.append(uniform(rng, ranges.light_power_w) * level)
        colors.append(kelvin_to_rgb(uniform(rng, ranges.light_temperature_k)))
    return Lighting(strength, color, tuple(powers), tuple(colors))


@dataclass(frozen=True)
class LightRanges:
    """The ranges a relighting draws from: the keys of the same names in a config's
    ``[randomize]`` table (gen.config.RandomizeConfig), which any object with these
    attributes may stand in for. Each is ``(min, max)``."""

    light_level: tuple[float, float]
    """Overall light level, a factor on world strength and lamp power."""
    world_strength: tuple[float, float]
    """World background strength before the level (Blender units)."""
    world_color: tuple[float, float]
    """Each channel of the world's colour, linear [0, 1]."""
    light_power_w: tuple[float, float]
    """Lamp power before the level (W)."""
    light_temperature_k: tuple[float, float]
    """Lamp colour temperature (K)."""


def relight_ranges(config: dict) -> LightRanges | None:
    """The ranges to relight a dataset's scenes with, from its manifest's ``config`` dict;
    None when that config does not randomize (frames keep their light)."""
    r = config.get("randomize", {})
    if not r.get("enabled", True):
        return None
    names = [f.name for f in dataclasses.fields(LightRanges)]
    missing = [n for n in names if n not in r]
    if missing:
        raise ProcamError(f"manifest.config.randomize.{missing[0]}", "is missing; regenerate the dataset")
    return LightRanges(**{n: tuple(float(v) for v in r[n]) for n in names})


def load_compositor(scene_dir) -> Compositor:
    """A Compositor from a dataset's ``scenes/<id>/`` (spec.json + bases.exr)."""
    scene_dir = Path(scene_dir)
    spec = SceneSpec.from_json((scene_dir / "spec.json").read_text())
    return Compositor(spec, Bases.load(scene_dir / BASES_FILE))


def draw_frame(compositor: Compositor, rng: np.random.Generator, offset_range_m: float, dof: str = "xy",
               rot_range_rad: float = 0.0, pipeline=None, T_cam_from_tag: np.ndarray | None = None,
               region=None, relight=None, ambient: bool = False, offset=None, veil: float = 0.0,
               glare: tuple[float, float, float, float] | None = None):
    """An on-the-fly training frame: a new offset, composited (milliseconds).

    ``relight`` (a LightRanges or gen.config.RandomizeConfig, e.g. :func:`relight_ranges`) re-draws the
    world's and every lamp's intensity and colour (:func:`draw_lighting`) after the offset,
    so the labels of a seed do not depend on it; None keeps the rendered light. A metered
    pipeline (meter_gain != 1) re-meters the relit scene (:meth:`Compositor.meter_ratio`).

    Returns (sRGB (H, W, 3) uint8, labels dict as :func:`gen.core.dataset_format.frame_labels`).
    ``pipeline`` is a :class:`gen.core.camera_pipeline.CameraPipeline` (default: identity).
    ``region`` (x0, y0, x1, y1) renders only that window (pixel coordinates in the labels
    stay those of the full frame). ``ambient``: also return the same scene's frame with the
    projector showing black (same light and pipeline, its own noise, drawn after the
    frame's), as ``(img, labels, ambient_img)``. ``offset`` (len(dof's axes),): use this
    offset instead of drawing one. ``veil``: add this fraction of the window's mean ambient
    light (linear RGB, the room's colour) to every pixel of both frames, before the camera: a
    sheen that the projector's light does not change, as a glossy surface's reflection of the
    room or a lens's veiling glare (it lowers the added light's contrast most on dark ink).
    ``glare`` (x px, y px, radius px, peak): a lamp's reflection on a glossy tag or table,
    light the projector does not change either: ``peak`` x the window's mean ambient (linear
    RGB, the room's colour) times ``exp(-r² / 2 radius²)`` about the frame pixel (x, y),
    added to both frames before the camera; a peak of tens clips the camera there, so the
    highlight's light cannot show (train.tagplane.blind_shift).
    """
    from gen.core.camera_pipeline import CameraPipeline, apply
    from gen.core.pattern import highlight_emission, highlight_support

    spec = compositor.spec
    if offset is None:
        offset = draw_offset(rng, dof, offset_range_m, rot_range_rad)
    gains = None if relight is None else draw_lighting(spec, rng, relight).gains(spec)
    pipeline = pipeline or CameraPipeline()
    if gains is not None and pipeline.meter_gain != 1.0:  # the camera meters the new light as a new scene
        pipeline = dataclasses.replace(pipeline, meter_gain=pipeline.meter_gain * compositor.meter_ratio(gains))
    T_b = geo.apply_offset(spec.projector.T, offset)
    emission = highlight_emission(spec, T_b, T_cam_from_tag)
    support = highlight_support(spec, T_b, T_cam_from_tag) if region is None else None
    origin = (0, 0) if region is None else region[:2]
    size = (spec.camera.width, spec.camera.height)
    room = compositor.ambient(gains, region) if ambient and region is not None else None  # shared by both frames
    sheen = None
    if veil > 0 or glare is not None:
        lit = room if room is not None else compositor.ambient(gains, region)
        mean = lit.reshape(-1, 3).mean(axis=0).astype(np.float32)
        sheen = np.float32(veil) * mean
        if glare is not None:
            gx, gy, radius, peak = (float(v) for v in glare)
            h, w = lit.shape[:2]
            xs = np.arange(w, dtype=np.float32) + np.float32(origin[0] - gx)
            ys = np.arange(h, dtype=np.float32) + np.float32(origin[1] - gy)
            r2 = (xs[None, :] ** 2 + ys[:, None] ** 2) / np.float32(radius * radius)
            sheen = sheen + (np.float32(peak) * np.exp(np.float32(-0.5) * r2))[..., None] * mean
    veiled = (lambda x: x) if sheen is None else (lambda x: x + sheen)  # noqa: E731
    img = apply(veiled(compositor.composite(emission, region, gains, support=support, ambient=room)), pipeline, rng,
                origin=origin, frame_size=size)
    labels = frame_labels(spec, T_b, T_cam_from_tag, dof=dof)
    if not ambient:
        return img, labels
    from gen.core.pattern import projector_emission

    black = projector_emission(spec.projector, np.zeros((spec.projector.height, spec.projector.width, 1), np.float32))
    amb = apply(veiled(compositor.composite(black, region, gains, ambient=room)), pipeline, rng, origin=origin,
                frame_size=size)
    return img, labels, amb


# -- fidelity: where the highlight's edges are, and errors region by region --------------

#: Half-width of the edge band about the highlight's edges (camera px): the pixel filter's support.
EDGE_BAND_PX = 1.5
REGIONS = ("interior", "edge", "rest")


def highlight_regions(spec: SceneSpec, T_proj_from_cam_believed: np.ndarray, T_cam_from_tag=None,
                      band_px: float = EDGE_BAND_PX) -> dict[str, np.ndarray]:
    """Boolean (H, W) masks of the camera image: ``edge`` (pixel centres within ``band_px``
    of the highlight's edges, where it lands with the true projector), ``interior`` (inside
    it, beyond the band) and ``rest`` (outside, beyond the band)."""
    from gen.core.pattern import highlight_corners_px

    poly = highlight_corners_px(spec, T_proj_from_cam_believed, T_cam_from_tag)
    h, w = spec.camera.height, spec.camera.width
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    P = np.stack([xx, yy], axis=-1)
    dist = np.full((h, w), np.inf)
    sign = np.sign((poly[1, 0] - poly[0, 0]) * (poly[2, 1] - poly[0, 1]) - (poly[1, 1] - poly[0, 1]) * (poly[2, 0] - poly[0, 0]))
    inside = np.ones((h, w), bool)
    for a, b in zip(poly, np.roll(poly, -1, axis=0)):
        d = b - a
        t = np.clip(((P - a) @ d) / (d @ d), 0.0, 1.0)
        dist = np.minimum(dist, np.linalg.norm(P - (a + t[..., None] * d), axis=-1))
        inside &= sign * (d[0] * (P[..., 1] - a[1]) - d[1] * (P[..., 0] - a[0])) >= 0
    edge = dist <= band_px
    return {"interior": inside & ~edge, "edge": edge, "rest": ~inside & ~edge}


def region_errors(a: np.ndarray, b: np.ndarray, regions: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Linear RMS of a - b (over the region's pixels and the 3 channels) and its PSNR
    (dB, peak 1.0 = linear full scale) per region."""
    out = {}
    for name, m in regions.items():
        d = (np.asarray(a, np.float64)[..., :3] - np.asarray(b, np.float64)[..., :3])[m]
        rms = float(np.sqrt(np.mean(d ** 2))) if d.size else float("nan")
        out[name] = {"rms": rms, "psnr_db": float(20 * np.log10(1.0 / rms)) if rms > 0 else float("inf"),
                     "pixels": int(m.sum())}
    return out


def stripe_contrast(frame_pattern: np.ndarray, frame_inverse: np.ndarray, expected: np.ndarray,
                    mask: np.ndarray) -> float:
    """Contrast of a stripe pattern against its inverse over ``mask``: Σ s·(P − I) / Σ (P + I)
    of linear luma, s = +1 where the pattern is expected bright (``expected``, bool) and −1
    elsewhere. 1 = fully resolved stripes, 0 = none; sensor noise averages out (no |·|)."""
    from gen.core.camera_pipeline import LUMA

    P = np.asarray(frame_pattern, np.float64)[..., :3] @ np.asarray(LUMA)
    I = np.asarray(frame_inverse, np.float64)[..., :3] @ np.asarray(LUMA)
    sgn = np.where(expected, 1.0, -1.0)
    return float((sgn * (P - I))[mask].sum() / (P + I)[mask].sum())


def expected_bright(compositor: Compositor, pattern: np.ndarray) -> np.ndarray:
    """(H, W) bool: is ``pattern`` (H_p, W_p) in [0, 1] bright at the projector pixel nearest
    to each camera pixel centre's point (exact geometry, no filter)."""
    s = cv2.remap(np.ascontiguousarray(pattern, np.float32), compositor.map_u, compositor.map_v,
                  cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return s > 0.5


def projector_lit_mask(bases: Bases, fraction: float = 0.25) -> np.ndarray:
    """Pixels the projector lights directly: its white pass's luma above ``fraction`` of its
    99th percentile (shadows, the background and the projector's cone edge are left out)."""
    from gen.core.camera_pipeline import LUMA

    L = bases.projector @ np.asarray(LUMA, np.float32)
    return L > fraction * np.percentile(L, 99)
