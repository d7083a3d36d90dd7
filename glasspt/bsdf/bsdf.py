"""The three-lobe BSDF: Lambert diffuse, microfacet reflection, microfacet transmission.

One interface for every material: :func:`sample`, :func:`pdf` and :func:`evaluate`, each for a
single pair of unit directions (vmap them for batches). Conventions:

- ``v`` points from the surface back toward the previous vertex (the camera side), ``l`` away
  from the surface toward the next vertex (the light side). Both unit length.
- ``ng`` is the outward geometric normal, ``ns`` the outward shading normal. The side of the
  surface (and so the indices on either side) comes from ``ns`` (turned to ``ng``'s
  hemisphere), or from ``ng`` with ``BsdfConfig.side_normal = "geometric"``, through
  :func:`glasspt.bsdf.eta.compute_eta`; the lobes live in the frame of ``ns`` flipped to V's side.
- :func:`evaluate` returns f(v, l) in 1/sr *without* the cosine factor |l.ns|. Transmission is
  in radiance mode: the BTDF carries eta_v^2 in its numerator, so radiance entering a denser
  medium is scaled up by (eta_l/eta_v)^2 and generalised reciprocity
  f(v->l)/eta_v^2 = f(l->v)/eta_l^2 holds.
- A material is a dielectric when any channel of ``Kt`` is positive. Then its Fresnel term is a
  scalar that depends on ``ior`` and is shared by reflection (Ks * F) and transmission (1 - F);
  otherwise reflection uses Schlick with F0 = Ks (none at all when Ks = 0) and there is no
  transmission.
  ``Kt`` itself does not scale the BTDF: it is Beer's absorption per unit length, applied by the
  integrator along segments inside the medium.
- The lobe is picked with probabilities proportional to the magnitudes of the lobes:
  mean(Kd), mean(Ks) (times F for a dielectric) and max(1 - F, 0.1) for a dielectric's
  transmission, F at the macro normal (the default, ``"macro"``: F there is 1 beyond the
  critical angle although a rough surface still refracts, hence the 0.1). With microfacet-first
  sampling (``BsdfConfig.dielectric_sampling = "microfacet"``) a dielectric's two microfacet
  lobes share one weight; the sampler draws m first and then reflects with probability
  ``Ks F(v.m) / (Ks F(v.m) + 1 - F(v.m))``, and the pdf of a direction uses that probability
  at the direction's own half vector.
  Those probabilities are stop-gradient values, detached from the material *and* from the
  geometry (v, n, m) they are computed at: f |l.n| / pdf is an unbiased estimate for any fixed
  weights, so its derivative with the weights held fixed is an unbiased derivative, and no
  derivative flows through the discrete choice. :func:`pdf` is the matching mixture,
  :func:`evaluate` the sum of the lobes. An array of weights (3,) passed as ``select`` is used
  as the probabilities at the direction in question (the integrator replays the ones a path
  used, ``Sample.weights``, that way).
- Total internal reflection: when the Snell radicand 1 - eta^2 (1 - (v.m)^2) is negative the
  transmission lobe reflects about m. The sampler, pdf and eval make that same test.
- Sampled directions are *attached*: they are differentiable functions of ``alpha`` and ``ior``
  (reparameterised sampling), so derivatives of f/pdf include the motion of the direction.
- Index-matched glass, ``|ior - 1|`` below :data:`glasspt.bsdf.eta.INDEX_MATCHED` (1e-3; ``ior``
  = 1 included): its refraction lobe is a spike around ``-v`` whose half vector cannot be
  recovered from (v, l) in float32 (see there), so it is treated as a *delta* lobe, found by
  sampling only. :func:`evaluate` and :func:`pdf` give it nothing (reflection and TIR stay as
  they are). :func:`sample` refracts v through its sampled m as always (the direction is the
  model's own, off ``-v`` by ``~|ior - 1| tan(theta_m)``), and returns ``Sample.delta`` True
  with ``pdf`` the lobe's discrete probability and ``f`` such that ``f |l.n| / pdf`` is the
  refraction's weight ``(1 - F) G |v.m| eta_v^2 / (|n.v| (m.n) eta_l^2 w_t)``, the microfacet
  formulas' ratio with D and the Jacobian cancelled, all at m (the same estimator as the
  general formulas, without their 1e16 / 1e16). The integrator gives emission found through a
  delta sample the full MIS weight (light sampling cannot find it). Above the threshold nothing
  changes: ordinary glass renders to the same bits.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from ..mathutil import dot, max3, mean3, normalize, reflect, safe_div, safe_sqrt, to_world
from . import fresnel as fr
from . import ndf
from .eta import compute_eta, index_matched

DIFFUSE, REFLECT, TRANSMIT = 0, 1, 2


DIELECTRIC_SAMPLING = ("microfacet", "macro")


class BsdfConfig(NamedTuple):
    """Static (compile-time) choices of models.

    ``ndf`` and ``fresnel`` name one model for every material, or a tuple of the models the
    scene's materials use, which each material's ``SurfaceMaterial.ndf`` / ``.fresnel`` index.

    ``dielectric_sampling`` is how a dielectric's sampler splits reflection from refraction:
    ``"microfacet"`` draws the microfacet normal m first and then reflects with probability
    ``Ks F(v.m) / (Ks F(v.m) + 1 - F(v.m))`` (mean Ks), so f/pdf carries no Fresnel ratio;
    ``"macro"`` (the default: the more efficient of the two on scene1, scene2 and sky_glass, see
    docs/results.md, Speed) picks the lobe with weights from F at the macro normal
    (transmission at least :data:`TRANSMIT_FLOOR`) before m is drawn.

    ``side_normal`` is the normal that decides which side of the surface a direction is on,
    and so the indices on either side and whether a direction is a reflection or a refraction
    (:data:`glasspt.scene.types.SIDE_NORMALS`): ``"shading"`` (the default, and Mitsuba 3's convention) takes it
    from ``ns`` alone; ``"geometric"`` takes it from ``ng`` and discards a sampled direction on
    the wrong geometric side for its lobe. They differ only where the two normals disagree
    (interpolated vertex normals); Beer's law follows the geometric surface in both (see the
    integrator). In a white furnace, lossless glass on a smooth-shaded 80-face icosphere
    keeps more of its energy with ``"shading"`` (see docs/validation.md).
    """

    ndf: str | tuple[str, ...] = "phong"
    fresnel: str | tuple[str, ...] = "schlick"
    dielectric_sampling: str = "macro"
    side_normal: str = "shading"


class SurfaceMaterial(NamedTuple):
    """The material at one hit. Colours (3,), scalars (): the fields the BSDF reads
    (:data:`glasspt.core.fields.BSDF_FIELDS`, in its order). ``ndf`` and ``fresnel`` index the
    model names of :class:`BsdfConfig` (0 where it names one model for every material)."""

    Kd: Array
    Ks: Array
    alpha: Array
    Kt: Array
    ior: Array
    ndf: Array | int = 0
    fresnel: Array | int = 0


class Sample(NamedTuple):
    direction: Array  # (3,) unit, the sampled l
    f: Array  # (3,) BSDF value at (v, l), no cosine
    pdf: Array  # () mixture pdf in 1/sr; 0 marks an invalid sample
    lobe: Array  # () int32: DIFFUSE, REFLECT or TRANSMIT
    # () int32 discrete outcome: lobe + 3 * refracted (not TIR) + 6 * valid + 12 * basis branch
    # (which of the two tangent frames of mathutil.orthonormal_basis mapped u to a direction)
    structure: Array
    weights: Array  # (3,) (diffuse, reflect, transmit) probabilities of the pdf at the sampled l; passed back
    # as ``select`` they make the same lobe choice and the same pdf
    # () (eta_l / eta_v)^2 for a refraction, 1 otherwise (stop-gradient): the factor by which
    # radiance-mode transport scales a path's throughput in crossing the surface, which pbrt-v4's
    # etaScale accumulates for Russian roulette
    eta_scale: Array
    # () bool: a refraction through index-matched glass, a delta lobe (see the module doc):
    # ``pdf`` is the lobe's discrete probability, not a density, and light sampling cannot
    # reach l, so emission found along it takes the whole MIS weight
    delta: Array


class _Frame(NamedTuple):
    n: Array  # shading normal on V's side
    side: Array  # +1 if V is outside (V.ng > 0), else -1
    eta_v: Array
    eta_l: Array
    dielectric: Array  # bool
    fresnel: Array | int  # the material's Fresnel model (index into BsdfConfig.fresnel)
    matched: Array  # bool: an index-matched dielectric, whose refraction lobe is a delta


def _frame(v: Array, ng: Array, ns: Array, mat: SurfaceMaterial) -> _Frame:
    ns = jnp.where(dot(ns, ng) < 0.0, -ns, ns)
    side = jnp.where(dot(v, ng) > 0.0, 1.0, -1.0)
    eta_v, eta_l = compute_eta(v, ng, mat.ior)
    dielectric = max3(mat.Kt) > 0.0
    return _Frame(ns * side, side, eta_v, eta_l, dielectric, mat.fresnel, dielectric & index_matched(mat.ior))


def _side_normal(ng: Array, ns: Array, cfg: BsdfConfig) -> Array:
    """The normal whose side of the surface counts (``cfg.side_normal``): ``ng``, or ``ns``
    turned to ``ng``'s hemisphere (an outward normal either way)."""
    if cfg.side_normal == "geometric":
        return ng
    return jnp.where(dot(ns, ng) < 0.0, -ns, ns)


def _dielectric_f(cos_v: Array, fr_: _Frame, cfg: BsdfConfig) -> Array:
    return fr.dielectric(cos_v, fr_.eta_v, fr_.eta_l, cfg.fresnel, fr_.fresnel)


def lobe_weights(v: Array, ng: Array, ns: Array, mat: SurfaceMaterial, cfg: BsdfConfig) -> Array:
    """Selection probabilities (3,) of (diffuse, reflect, transmit) at the macro normal; all zero
    if nothing scatters. With microfacet-first dielectric sampling the second entry is the whole
    microfacet lobe (reflection and transmission, split at the sampled m) and the third is 0."""
    ng = _side_normal(ng, ns, cfg)
    return _lobe_weights(v, _frame(v, ng, ns, mat), mat, cfg)


def _reflect_probability(v: Array, m: Array, ng: Array, sel: SurfaceMaterial, cfg: BsdfConfig) -> Array:
    """Probability () that the microfacet lobe reflects about ``m`` rather than refracts, with the
    material ``sel`` (stop-gradient): ``ks F / (ks F + 1 - F)``, F the dielectric Fresnel term
    at v.m and ks = mean(Ks); 1 under total internal reflection and for opaque materials."""
    sel = jax.lax.stop_gradient(sel)
    vm = jax.lax.stop_gradient(dot(v, m))
    eta_v, eta_l = compute_eta(v, ng, sel.ior)
    f = fr.dielectric(vm, eta_v, eta_l, cfg.fresnel, sel.fresnel)
    r = mean3(sel.Ks) * f
    total = r + (1.0 - f)
    p = jnp.where(total > 0.0, r / jnp.where(total > 0.0, total, 1.0), 1.0)
    return jnp.where(max3(sel.Kt) > 0.0, p, 1.0)


def _split(w: Array, p_reflect: Array) -> Array:
    """Lobe weights (3,) with the microfacet lobe's weight ``w[1]`` split into reflection and
    transmission by ``p_reflect``."""
    return jnp.stack([w[0], w[1] * p_reflect, w[1] * (1.0 - p_reflect)])


def _select_weights(v, ng, ns, fm: _Frame, mat: SurfaceMaterial, select: SurfaceMaterial | Array | None,
                    cfg: BsdfConfig, m: Array) -> Array:
    """The (diffuse, reflect, transmit) probabilities (3,) that a sample reflecting or refracting
    about microfacet ``m`` is chosen with: ``select`` itself if it is an array of such weights,
    else those of the material ``select`` (held fixed while ``mat`` varies), else those of
    ``mat`` (stop-gradient). ``m`` matters only to microfacet-first dielectric sampling."""
    if select is not None and not isinstance(select, SurfaceMaterial):
        return jax.lax.stop_gradient(jnp.asarray(select))
    sel = mat if select is None else select
    sfm = fm if select is None else _frame(v, ng, ns, select)
    w = _lobe_weights(v, sfm, sel, cfg)
    if cfg.dielectric_sampling == "macro":
        return w
    return jax.lax.stop_gradient(_split(w, _reflect_probability(v, m, ng, sel, cfg)))


def _eval_microfacet(g: _Geometry) -> Array:
    """The microfacet a direction l reflects or refracts about: the reflection half vector on
    V's side, the transmission one on the far side (stop-gradient: it only picks weights)."""
    return jax.lax.stop_gradient(jnp.where(g.same_side, g.h, g.ht))


def direction_weights(v: Array, l: Array, ng: Array, ns: Array, mat: SurfaceMaterial, cfg: BsdfConfig,
                      select: SurfaceMaterial | Array | None = None) -> Array:
    """The lobe probabilities (3,) that :func:`pdf` uses at direction ``l`` (``select`` as there)."""
    ng = _side_normal(ng, ns, cfg)
    fm = _frame(v, ng, ns, mat)
    return _select_weights(v, ng, ns, fm, mat, select, cfg, _eval_microfacet(_geometry(v, l, ng, fm)))


TRANSMIT_FLOOR = 0.1
"""Least (unnormalised) weight of a dielectric's transmission lobe. F at the macro normal is 1
beyond the critical angle, but a rough surface still refracts through its tilted microfacets
there (GGX a = 0.2, ior 1.5, 57 degrees inside: 21% of the light); a weight of 1 - F = 0 would
never sample that light. Where it is truly TIR the lobe reflects about m, so no sample is lost."""


def _lobe_weights(v: Array, fm: _Frame, mat: SurfaceMaterial, cfg: BsdfConfig) -> Array:
    f = _dielectric_f(dot(v, fm.n), fm, cfg)
    w_d = mean3(mat.Kd)
    w_s = mean3(mat.Ks) * jnp.where(fm.dielectric, f, 1.0)
    w_t = jnp.where(fm.dielectric, jnp.maximum(1.0 - f, TRANSMIT_FLOOR), 0.0)
    if cfg.dielectric_sampling == "microfacet":
        w_s, w_t = w_s + w_t, jnp.zeros_like(w_t)
    w = jax.lax.stop_gradient(jnp.stack([w_d, w_s, w_t]))
    total = w[0] + w[1] + w[2]
    return safe_div(w, total)


class _Geometry(NamedTuple):
    cos_v: Array
    cos_l: Array
    same_side: Array  # l on V's side of the geometric surface
    reflect_ok: Array  # l on V's side of both normals
    h: Array  # reflection half vector
    transmit_ok: Array  # l on the far side, dielectric not index-matched, valid generalised half vector
    ht: Array  # transmission half vector, on V's side
    vh_t: Array
    lh_t: Array
    denom_t: Array  # (eta_l l.ht + eta_v v.ht)^2


def _geometry(v: Array, l: Array, ng: Array, fm: _Frame) -> _Geometry:
    cos_v = dot(v, fm.n)
    cos_l = dot(l, fm.n)
    same_side = dot(l, ng) * fm.side > 0.0
    reflect_ok = same_side & (cos_v > 0.0) & (cos_l > 0.0)
    h = normalize(v + l)
    # Index-matched: no generalised half vector (the delta lobe is not evaluated); n stands in,
    # so that neither the value nor a derivative sees the normalisation of a ~1e-8 vector.
    ht = normalize(jnp.where(fm.matched, fm.n, fm.eta_v * v + fm.eta_l * l))
    ht = jnp.where(dot(ht, fm.n) < 0.0, -ht, ht)
    vh = dot(v, ht)
    lh = dot(l, ht)
    not_tir = fr.cos_transmitted_sq(vh, fm.eta_v, fm.eta_l) >= 0.0
    transmit_ok = (
        (~same_side) & fm.dielectric & ~fm.matched & (cos_v > 0.0) & (cos_l < 0.0) & (vh > 0.0) & (lh < 0.0)
        & not_tir
    )
    denom = jnp.where(fm.matched, 1.0, (fm.eta_l * lh + fm.eta_v * vh) ** 2)
    return _Geometry(cos_v, cos_l, same_side, reflect_ok, h, transmit_ok, ht, vh, lh, denom)


def _tir_at(vh: Array, fm: _Frame) -> Array:
    return fr.cos_transmitted_sq(vh, fm.eta_v, fm.eta_l) < 0.0


def _evaluate(v, l, ng, fm: _Frame, mat: SurfaceMaterial, cfg: BsdfConfig, g: _Geometry) -> Array:
    cos_v = jnp.where(g.cos_v > 1e-7, g.cos_v, 1e-7)
    abs_cos_l = jnp.maximum(jnp.abs(g.cos_l), 1e-7)

    diffuse = mat.Kd / math.pi

    vh = dot(v, g.h)
    d_r = ndf.distribution(dot(g.h, fm.n), mat.alpha, cfg.ndf, mat.ndf)
    g_r = ndf.smith_g1(g.cos_v, vh, mat.alpha, cfg.ndf, mat.ndf) * ndf.smith_g1(g.cos_l, dot(l, g.h), mat.alpha,
                                                                     cfg.ndf, mat.ndf)
    # Ks = 0 means no specular layer at all (Schlick alone would still reflect at grazing).
    opaque_f = jnp.where(max3(mat.Ks) > 0.0, fr.opaque(vh, mat.Ks, cfg.fresnel, mat.fresnel), 0.0)
    f_colour = jnp.where(fm.dielectric, mat.Ks * _dielectric_f(vh, fm, cfg), opaque_f)
    specular = f_colour * (d_r * g_r / (4.0 * cos_v * abs_cos_l))
    f_reflect = jnp.where(g.reflect_ok, diffuse + specular, 0.0)

    d_t = ndf.distribution(dot(g.ht, fm.n), mat.alpha, cfg.ndf, mat.ndf)
    g_t = ndf.smith_g1(g.cos_v, g.vh_t, mat.alpha, cfg.ndf, mat.ndf) * ndf.smith_g1(g.cos_l, g.lh_t, mat.alpha,
                                                                          cfg.ndf, mat.ndf)
    one_minus_f = 1.0 - _dielectric_f(g.vh_t, fm, cfg)
    bt = one_minus_f * d_t * g_t * jnp.abs(g.lh_t) * g.vh_t * fm.eta_v**2
    bt = safe_div(bt, g.denom_t * abs_cos_l * cos_v)
    f_transmit = jnp.where(g.transmit_ok, bt, 0.0)
    return f_reflect + f_transmit


def _pdf(v, l, fm: _Frame, mat: SurfaceMaterial, cfg: BsdfConfig, g: _Geometry, w: Array) -> Array:
    p_d = jnp.where(g.reflect_ok, g.cos_l / math.pi, 0.0)
    hn = dot(g.h, fm.n)
    vh = dot(v, g.h)
    p_half = ndf.distribution(hn, mat.alpha, cfg.ndf, mat.ndf) * hn
    p_r = jnp.where(g.reflect_ok, safe_div(p_half, 4.0 * vh), 0.0)
    # The transmission lobe reflects about m under TIR: the same test at m = h.
    p_t_tir = jnp.where(g.reflect_ok & fm.dielectric & _tir_at(vh, fm), p_r, 0.0)
    htn = dot(g.ht, fm.n)
    jac = safe_div(fm.eta_l**2 * jnp.abs(g.lh_t), g.denom_t)
    p_t_refract = jnp.where(g.transmit_ok, ndf.distribution(htn, mat.alpha, cfg.ndf, mat.ndf) * htn * jac, 0.0)
    return w[0] * p_d + w[1] * p_r + w[2] * (p_t_tir + p_t_refract)


def evaluate(v: Array, l: Array, ng: Array, ns: Array, mat: SurfaceMaterial, cfg: BsdfConfig) -> Array:
    """f(v, l), RGB (3,) in 1/sr, without the cosine; radiance-mode transmission."""
    ng = _side_normal(ng, ns, cfg)
    fm = _frame(v, ng, ns, mat)
    return _evaluate(v, l, ng, fm, mat, cfg, _geometry(v, l, ng, fm))


def pdf(v: Array, l: Array, ng: Array, ns: Array, mat: SurfaceMaterial, cfg: BsdfConfig,
        select: SurfaceMaterial | Array | None = None) -> Array:
    """Solid-angle density of :func:`sample` producing ``l`` (the lobe mixture), scalar.

    ``select`` is the material whose lobe weights pick the lobe (default ``mat``), or the
    probabilities (3,) themselves, as from :func:`direction_weights` or ``Sample.weights``; it
    must be what the sampler was given.
    """
    ng = _side_normal(ng, ns, cfg)
    fm = _frame(v, ng, ns, mat)
    g = _geometry(v, l, ng, fm)
    w = _select_weights(v, ng, ns, fm, mat, select, cfg, _eval_microfacet(g))
    return _pdf(v, l, fm, mat, cfg, g, w)


def eval_and_pdf(v, l, ng, ns, mat: SurfaceMaterial, cfg: BsdfConfig,
                 select: SurfaceMaterial | Array | None = None) -> tuple[Array, Array]:
    """Both f(v, l) and pdf(v, l), sharing the geometry (what next-event estimation needs)."""
    ng = _side_normal(ng, ns, cfg)
    fm = _frame(v, ng, ns, mat)
    g = _geometry(v, l, ng, fm)
    w = _select_weights(v, ng, ns, fm, mat, select, cfg, _eval_microfacet(g))
    return _evaluate(v, l, ng, fm, mat, cfg, g), _pdf(v, l, fm, mat, cfg, g, w)


def sample(v: Array, ng: Array, ns: Array, mat: SurfaceMaterial, u: Array, cfg: BsdfConfig,
           select: SurfaceMaterial | Array | None = None) -> Sample:
    """Draw l from the lobe mixture using three uniforms ``u`` (3,) in [0, 1).

    u[0] picks the lobe (with the weights of ``select``, default ``mat``; see :func:`pdf`), u[1:]
    the direction.
    Returns l with f(v, l) and the mixture pdf, so that
    f |l.ns| / pdf is the path throughput weight. pdf == 0 marks a sample to discard (l under the
    surface, a back-facing microfacet, or a material that scatters nothing). A refraction through
    index-matched glass is a delta sample (``Sample.delta``; see the module doc): its f and pdf
    are those of a delta lobe, and :func:`pdf` / :func:`evaluate` do not see it.
    """
    ng = _side_normal(ng, ns, cfg)
    fm = _frame(v, ng, ns, mat)
    phi = 2.0 * math.pi * u[2]

    r = safe_sqrt(u[1])  # u = 0 can be drawn: no sqrt(0) in forward mode
    l_diffuse = to_world(jnp.stack([r * jnp.cos(phi), r * jnp.sin(phi), safe_sqrt(1.0 - u[1])]), fm.n)

    cos_m, sin_m = ndf.sample_cos_theta(u[1], mat.alpha, cfg.ndf, mat.ndf)
    m = to_world(jnp.stack([sin_m * jnp.cos(phi), sin_m * jnp.sin(phi), cos_m]), fm.n)
    # The microfacet is drawn before the lobe: microfacet-first sampling chooses at m.
    w = _select_weights(v, ng, ns, fm, mat, select, cfg, jax.lax.stop_gradient(m))
    lobe = jnp.where(u[0] < w[0], DIFFUSE, jnp.where(u[0] < w[0] + w[1], REFLECT, TRANSMIT))
    vm = dot(v, m)
    l_reflect = reflect(v, m)
    eta = fm.eta_v / fm.eta_l
    radicand = fr.cos_transmitted_sq(vm, fm.eta_v, fm.eta_l)
    l_refract = (eta * vm - safe_sqrt(radicand)) * m - eta * v
    l_transmit = jnp.where(radicand < 0.0, l_reflect, l_refract)

    l = jnp.where(lobe == DIFFUSE, l_diffuse, jnp.where(lobe == REFLECT, l_reflect, l_transmit))
    l = normalize(l)
    g = _geometry(v, l, ng, fm)
    f = _evaluate(v, l, ng, fm, mat, cfg, g)
    # The mixture pdf weighs each lobe at l's own microfacet. For a microfacet lobe that is m;
    # a diffuse direction has its own half vector (and the same diffuse weight, so replaying
    # these weights makes the same choice).
    w = jnp.where(lobe == DIFFUSE, _select_weights(v, ng, ns, fm, mat, select, cfg, _eval_microfacet(g)), w)
    p = _pdf(v, l, fm, mat, cfg, g, w)
    # A refraction must land on the far side and a reflection on V's side; a direction that
    # crossed over (possible through steep microfacets) is discarded, never re-labelled.
    refracted = (lobe == TRANSMIT) & (radicand >= 0.0)
    side_ok = jnp.where(refracted, g.transmit_ok, g.reflect_ok)
    # Index-matched refraction: a delta lobe, its weight formed at m (see the module doc).
    delta = fm.matched & refracted
    lm = dot(l, m)
    f_delta, delta_ok = _delta_refraction(v, l, m, vm, lm, fm, mat, cfg, g)
    f = jnp.where(delta, f_delta, f)
    p = jnp.where(delta, w[2], p)
    side_ok = jnp.where(delta, delta_ok, side_ok)
    valid = (w[0] + w[1] + w[2] > 0.0) & ((lobe == DIFFUSE) | (vm > 0.0)) & side_ok & (p > 0.0)
    branch = fm.n[2] >= 0.0
    structure = (lobe + 3 * refracted.astype(jnp.int32) + 6 * valid.astype(jnp.int32)
                 + 12 * branch.astype(jnp.int32))
    eta_scale = jnp.where(refracted & valid, jax.lax.stop_gradient((fm.eta_l / fm.eta_v) ** 2), 1.0)
    return Sample(l, jnp.where(valid, f, 0.0), jnp.where(valid, p, 0.0), lobe.astype(jnp.int32),
                  structure.astype(jnp.int32), w, eta_scale, delta & valid)


def _delta_refraction(v: Array, l: Array, m: Array, vm: Array, lm: Array, fm: _Frame, mat: SurfaceMaterial,
                      cfg: BsdfConfig, g: _Geometry) -> tuple[Array, Array]:
    """The value f (3,) of a refraction of v through microfacet m into l, as a delta sample whose
    pdf is its lobe's probability: ``(1 - F) G |v.m| eta_v^2 / (|n.v| |n.l| (m.n) eta_l^2)``,
    which is the general BTDF / pdf ratio (D and the refraction Jacobian cancel) times that
    probability, all at the sampled m; and whether l is a valid refraction (far side, m seen
    from the front by v and from the back by l)."""
    cos_v = jnp.where(g.cos_v > 1e-7, g.cos_v, 1e-7)
    abs_cos_l = jnp.maximum(jnp.abs(g.cos_l), 1e-7)
    g_m = (ndf.smith_g1(g.cos_v, vm, mat.alpha, cfg.ndf, mat.ndf)
           * ndf.smith_g1(g.cos_l, lm, mat.alpha, cfg.ndf, mat.ndf))
    one_minus_f = 1.0 - _dielectric_f(vm, fm, cfg)
    num = one_minus_f * g_m * vm * (fm.eta_v / fm.eta_l) ** 2
    f = safe_div(num, abs_cos_l * cos_v * dot(m, fm.n))
    ok = (~g.same_side) & fm.dielectric & (g.cos_v > 0.0) & (g.cos_l < 0.0) & (vm > 0.0) & (lm < 0.0)
    return jnp.broadcast_to(f, (3,)), ok
