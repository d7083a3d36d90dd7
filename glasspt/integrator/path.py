"""The path tracer for one camera path: next-event estimation + BSDF sampling, combined by MIS.

Per vertex: Beer's law on the segment that reached it (when that segment ran inside a
dielectric), emission seen by the BSDF-sampled ray (MIS-weighted against light sampling), a
light sample (next-event estimation, MIS-weighted against BSDF sampling), then a BSDF sample for
the next segment and Russian roulette (from vertex ``rr_depth`` on; by default the survival
probability is ``max3(beta * eta_scale)`` clipped to [0.05, 1], ``eta_scale`` the product of
``(eta_l / eta_v)^2`` over the path's refractions, as pbrt-v4's ``etaScale``; see
``TraceConfig.roulette`` for the others).

- ``max_depth`` counts scattering events: a path has at most ``max_depth + 1`` segments, and
  light sampling is done at every vertex that may still scatter (as in pbrt), so every light
  path length is reached by both strategies and MIS stays unbiased.
- Lights (:mod:`glasspt.lights.table`): emissive spheres, emissive mesh triangles and an
  environment map, one distribution for the light sample; emission that a BSDF-sampled ray
  finds on any of them (for the sky: a ray that escapes) gets the matching MIS weight. Emissive
  quads are seen by BSDF sampling only.
- Shadow rays are blocked by everything, glass included; light through glass (caustics) is
  found by BSDF sampling.
- Media: a segment that ends on the *back* of a dielectric surface (the ray travels along the
  outward normal, so it was inside that object) is attenuated by ``exp(t log Kt)`` of that
  object's material. This makes every closed object its own medium, in air: there is no stack
  of media, so dielectrics must not overlap, touch or nest (the scene loader rejects them).
- Derivatives: lobe choice, light choice and Russian roulette use stop-gradient values; sampled
  directions are attached (see :mod:`glasspt.bsdf.bsdf`). The loop is a rolled ``fori_loop``
  with an alive mask, which has a reverse-mode derivative.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from .. import bsdf
from ..core.arrays import DeviceGeometry, DeviceMaterials
from ..core.fields import BSDF_FIELDS
from ..core.hit import Hit
from ..lights.table import LightTable, emitter_pdf, environment_radiance, light_table, sample_light, shadow_target
from ..mathutil import dot, max3, safe_div
from .intersect import closest_hit, reaches_first
from .rng import hash32, uniforms

__all__ = ["LightTable", "PathState", "TraceConfig", "beer_transmittance", "bounce", "light_table", "mis_weight",
           "offset_origin", "start_state", "trace"]


class TraceConfig(NamedTuple):
    """Static settings of the integrator (hashable: part of the jit cache key)."""

    max_depth: int = 8
    rr_depth: int = 3
    mis: str = "power"  # power | balance | nee | bsdf
    # one model for every material, or one per material (by material index; see :meth:`bsdf`)
    ndf: str | tuple[str, ...] = "phong"
    fresnel: str | tuple[str, ...] = "schlick"
    light_select: str = "power"  # power | uniform (see glasspt.lights.table)
    dielectric_sampling: str = "macro"  # macro | microfacet (see glasspt.bsdf.BsdfConfig)
    side_normal: str = "shading"  # shading | geometric (see glasspt.bsdf.BsdfConfig)
    # Russian roulette's survival probability: "eta" max3(beta * eta_scale) (the throughput with
    # the eta^2 factors of its refractions divided out, as pbrt-v4), "throughput" max3(beta),
    # "albedo" the vertex material's max3(Kd + Ks) (1 for a dielectric), read from the
    # lobe-choice table: the same at every parameter value of a fit step, so a finite
    # difference at one seed sees no survival decision change
    roulette: str = "eta"

    @property
    def bsdf(self) -> bsdf.BsdfConfig:
        """The BSDF's models: a per-material choice becomes the tuple of the models used, which
        :func:`model_ids` index."""
        return bsdf.BsdfConfig(_models(self.ndf), _models(self.fresnel), self.dielectric_sampling, self.side_normal)


def _models(spec: str | tuple[str, ...]) -> str | tuple[str, ...]:
    if isinstance(spec, str):
        return spec
    kinds = tuple(sorted(set(spec)))
    return kinds[0] if len(kinds) == 1 else kinds


def model_ids(spec: str | tuple[str, ...], material: Array) -> Array | int:
    """Index into ``_models(spec)`` of material ``material``'s model (0 for one model)."""
    models = _models(spec)
    if isinstance(models, str):
        return 0
    ids = jnp.asarray([models.index(k) for k in spec], jnp.int32)
    return ids[material]


_PDF_MAX = float(jnp.finfo(jnp.float32).max)


def mis_weight(p_this: Array, p_other: Array, mode: str) -> Array:
    """Weight of the strategy with pdf ``p_this`` against the one with ``p_other`` (pdfs >= 0).

    The heuristics in ratio form, ``1 / (1 + (p_other / p_this)^k)`` (k = 2: power, k = 1:
    balance), evaluated as ``logistic(k (log p_this - log p_other))``: no pdf is squared, so
    pdfs whose squares overflow float32 give the right weight, and the derivatives stay finite
    for tiny and huge pdfs. A zero ``p_this`` weighs 0, a zero ``p_other`` (with ``p_this > 0``)
    1; an infinite pdf counts as the largest float32.
    """
    if mode not in ("power", "balance"):
        return jnp.ones_like(p_this)
    k = 2.0 if mode == "power" else 1.0
    a = jnp.clip(p_this, 0.0, _PDF_MAX)
    b = jnp.clip(p_other, 0.0, _PDF_MAX)
    both = (a > 0.0) & (b > 0.0)
    log_ratio = jnp.log(jnp.where(both, a, 1.0)) - jnp.log(jnp.where(both, b, 1.0))
    return jnp.where(both, jax.nn.sigmoid(k * log_ratio), jnp.where(a > 0.0, 1.0, 0.0))


_EXP_UNDERFLOW = -150.0  # exp of less is 0 in float32


def beer_transmittance(t: Array, kt: Array) -> Array:
    """Beer's law: the fraction ``exp(t log Kt)`` (3,) of each channel left after a segment of
    ``t`` scene units inside a medium whose ``Kt`` (3,) is the fraction left per unit. A channel
    of 0 leaves exactly 0 (for t > 0), at any length. Where the fraction underflows to 0 (a 0
    channel included) its derivatives are 0, so a tiny Kt never gives 0 * inf."""
    ok = kt > 0.0
    x = t * jnp.log(jnp.where(ok, kt, 1.0))
    live = ok & (x > _EXP_UNDERFLOW)
    gone = jnp.where(ok | (t > 0.0), 0.0, 1.0)
    return jnp.where(live, jnp.exp(jnp.where(live, x, 0.0)), gone)


def _bsdf_hit_weight(is_light: Array, prev_pdf: Array, p_light: Array, mode: str, i: Array) -> Array:
    """MIS weight of emission reached by a BSDF-sampled ray (``prev_pdf``) on an emitter that
    light sampling reaches with pdf ``p_light``; 1 for the camera ray (``i == 0``) and for
    emitters that are no light."""
    if mode == "nee":
        w = jnp.where(is_light, 0.0, 1.0)
    elif mode == "bsdf":
        w = jnp.float32(1.0)
    else:
        w = jnp.where(is_light, mis_weight(prev_pdf, p_light, mode), 1.0)
    return jnp.where(i == 0, 1.0, w)


def _material(mats: DeviceMaterials, i: Array, cfg: TraceConfig) -> bsdf.SurfaceMaterial:
    """Material ``i`` as the BSDF reads it: its row of every field in BSDF_FIELDS (all but
    emission) and its model ids."""
    return bsdf.SurfaceMaterial(**{name: getattr(mats, name)[i] for name in BSDF_FIELDS},
                                ndf=model_ids(cfg.ndf, i), fresnel=model_ids(cfg.fresnel, i))


def _albedo_survival(mats: DeviceMaterials, i: Array) -> Array:
    """() stop-gradient survival probability of a path at a vertex of material ``i``:
    ``max3(Kd + Ks)`` clipped to [0.05, 1], and 1 on a dielectric (glass passes on what it
    does not absorb)."""
    kd, ks, kt = (jax.lax.stop_gradient(x[i]) for x in (mats.Kd, mats.Ks, mats.Kt))
    return jnp.where(max3(kt) > 0.0, 1.0, jnp.clip(max3(kd + ks), 0.05, 1.0))


def offset_origin(p: Array, ng: Array, direction: Array) -> Array:
    """Move ``p`` off the surface along the geometric normal, to the side ``direction`` leaves on."""
    eps = 1e-4 * (1.0 + max3(jnp.abs(p)))
    side = jnp.where(dot(direction, ng) >= 0.0, 1.0, -1.0)
    return p + (eps * side) * ng


class PathState(NamedTuple):
    """One camera path between two vertices."""

    o: Array
    d: Array
    beta: Array
    radiance: Array
    alive: Array
    prev_p: Array
    prev_pdf: Array  # the BSDF sample's pdf (the largest float32 for a delta sample, Sample.delta)
    signature: Array  # () uint32 hash of the path's discrete structure so far
    # (2, 3) lobe probabilities used at the last vertex (zero before the first): those the BSDF
    # sample was chosen with, and those of the light sample's MIS pdf
    lobe_w: Array
    touched: Array  # () bool: the path has hit a material of bounce's touch_mask (False without one)
    eta_scale: Array  # () product of (eta_l / eta_v)^2 over the path's refractions (stop-gradient)


def start_state(o: Array, d: Array) -> PathState:
    """The state of a new camera path with ray ``o + t d``."""
    zero3 = jnp.zeros(3, jnp.float32)
    return PathState(o, d, jnp.ones(3, jnp.float32), zero3, jnp.asarray(True), o, jnp.float32(0.0),
                     jnp.uint32(0), jnp.zeros((2, 3), jnp.float32), jnp.asarray(False), jnp.float32(1.0))


def _structure_code(hit_kind: Array, hit_index: Array, nee: Array, light_branch: Array,
                    sample_structure: Array, alive: Array, light_kind: Array) -> Array:
    """One vertex's discrete outcome as a uint32: which primitive was hit (for a ray that
    escaped into an environment map, which texel it saw), whether the light sample counted,
    which kind of light it went to and which tangent frame mapped its uniforms to a direction,
    the BSDF sample's outcome (``Sample.structure``, 4 bits), and whether the path goes on. Two
    parameter values give the same code at a vertex exactly when nothing discrete changed there;
    :func:`bounce` hashes the codes of a path into ``PathState.signature``."""
    u = lambda x: jnp.asarray(x).astype(jnp.uint32)  # noqa: E731
    return (u(hit_kind) | (u(nee) << 2) | (u(alive) << 3) | (u(light_branch) << 4)
            | (u(sample_structure) << 5) | (u(light_kind) << 10) | (u(hit_index + 1) << 12))


def bounce(
    mats: DeviceMaterials,
    geo: DeviceGeometry,
    lights: LightTable,
    backend,
    cfg: TraceConfig,
    key: Array,
    i: Array,
    s: PathState,
    sel_mats: DeviceMaterials | None = None,
    frozen_w: Array | None = None,
    touch_mask: Array | None = None,
) -> PathState:
    """Advance one path by one vertex: its ``i``-th ray (i = 0 is the camera ray).

    Returns the state after the vertex; ``alive`` is False once the path has ended (escaped,
    absorbed, rouletted, or reached ``max_depth`` scattering events). A path that is not alive
    on entry stays as it is (its rays are the inactive o = d = 0). ``sel_mats``, if given, is
    the material table whose lobe weights make the lobe choices (finite differences hold it at
    the base point so that no choice flips); by default ``mats`` itself (stop-gradient).
    ``frozen_w`` (2, 3), if given, replaces the lobe probabilities at this vertex altogether
    (finite differences pass the ones the base point's path used, which is what the derivative
    holds fixed): row 0 chooses the BSDF sample's lobe, row 1 weighs the light sample's MIS pdf.
    The probabilities used are returned in ``lobe_w``. ``touch_mask`` (M,) bool, if given, names
    the materials that set ``touched`` once the path hits one of them (any number of materials;
    without it ``touched`` stays False and costs nothing).
    """
    use_nee = cfg.mis != "bsdf" and lights.n_items > 0
    bcfg = cfg.bsdf

    with jax.named_scope("intersect"):
        hit = closest_hit(geo, backend, s.o, s.d)
    alive = s.alive & hit.found
    mat = _material(mats, hit.material, cfg)
    if frozen_w is None:
        select_mat = mat if sel_mats is None else _material(sel_mats, hit.material, cfg)
        lobe_w = bsdf.lobe_weights(-s.d, hit.ng, hit.ns, select_mat, bcfg)
        # Macro lobe choice: one set of weights for the vertex. Microfacet first: the weights
        # depend on the microfacet, so the BSDF computes them from the selecting material.
        select_smp = select_nee = lobe_w if bcfg.dielectric_sampling == "macro" else select_mat
    else:
        select_smp, select_nee = jax.lax.stop_gradient(frozen_w[0]), jax.lax.stop_gradient(frozen_w[1])
        lobe_w = select_smp
    # Where the material scatters nothing (a light, a black surface) its alpha and ior reach
    # nothing either; holding them makes their derivative exactly 0 there, not 0 * NaN from the
    # unused lobes' geometry (found on scene1: the light's alpha and ior, reverse mode).
    scatters = jnp.sum(lobe_w) > 0.0
    mat = mat._replace(alpha=jnp.where(scatters, mat.alpha, jax.lax.stop_gradient(mat.alpha)),
                       ior=jnp.where(scatters, mat.ior, jax.lax.stop_gradient(mat.ior)))
    v = -s.d

    inside = dot(s.d, hit.ng) > 0.0
    dielectric = max3(mat.Kt) > 0.0
    beer = beer_transmittance(jnp.where(alive, hit.t, 0.0), mat.Kt)  # t = inf on a miss
    beta = jnp.where(inside & dielectric & alive, s.beta * beer, s.beta)

    with jax.named_scope("emission"):
        radiance, hit_index = _emission_found(mats, geo, lights, cfg, s, hit, alive, beta, i)

    scatter = alive & (i < cfg.max_depth)
    u = uniforms(key, 8 + 8 * i, 8)

    nee_counts = light_branch = jnp.asarray(False)
    light_kind = jnp.int32(0)
    if use_nee:
        nee = _next_event(mats, geo, lights, backend, cfg, hit, mat, v, beta, scatter, u, select_nee)
        radiance = radiance + nee.radiance
        nee_counts, light_branch, light_kind, w_nee = nee.counts, nee.light_branch, nee.light_kind, nee.weights

    with jax.named_scope("bsdf_sample"):
        smp = bsdf.sample(v, hit.ng, hit.ns, mat, u[3:6], bcfg, select_smp)
    used_w = jnp.stack([smp.weights, w_nee if use_nee else smp.weights])
    weight = smp.f * safe_div(jnp.abs(dot(smp.direction, hit.ns)), smp.pdf, eps=1e-30)
    beta = beta * weight
    alive = scatter & (smp.pdf > 0.0)

    # Russian roulette on the stop-gradient throughput. Radiance entering glass of index n is
    # scaled by about (1 - F) / n^2 and leaving it by n^2; eta_scale undoes that factor so that
    # paths inside glass are not killed for it (they carry the light that leaves it).
    eta_scale = s.eta_scale * smp.eta_scale
    if cfg.roulette == "albedo":
        q = _albedo_survival(mats if sel_mats is None else sel_mats, hit.material)
    else:
        rr_beta = jax.lax.stop_gradient(beta) * (eta_scale if cfg.roulette == "eta" else 1.0)
        q = jnp.clip(max3(rr_beta), 0.05, 1.0)
    roulette = i >= cfg.rr_depth
    alive = alive & jnp.where(roulette, u[6] < q, True)
    beta = jnp.where(roulette, beta / q, beta)

    # A finished path carries the inactive ray (o = 0, d = 0) from here on: mesh backends
    # skip it at no cost, and no inf/NaN from a miss reaches later bounces or derivatives.
    o = jnp.where(alive, offset_origin(hit.p, hit.ng, smp.direction), 0.0)
    d = jnp.where(alive, smp.direction, 0.0)
    code = _structure_code(hit.kind, hit_index, nee_counts, light_branch,
                           jnp.where(scatter, smp.structure, 0), alive, light_kind)
    signature = jnp.where(s.alive, hash32(s.signature ^ hash32(code)), s.signature)
    touched = s.touched
    if touch_mask is not None:
        touched = touched | (s.alive & hit.found & touch_mask[hit.material])
    # A delta sample (refraction through index-matched glass) has no density that light sampling
    # could share: the emission its ray finds takes the whole MIS weight (pdf as the largest float).
    prev_pdf = jnp.where(smp.delta, _PDF_MAX, smp.pdf)
    return PathState(o, d, beta, radiance, alive, hit.p, prev_pdf, signature, used_w, touched, eta_scale)


def _emission_found(mats: DeviceMaterials, geo: DeviceGeometry, lights: LightTable, cfg: TraceConfig,
                    s: PathState, hit: Hit, alive: Array, beta: Array, i: Array) -> tuple[Array, Array]:
    """The path's radiance (3,) after adding the emission its ray ``s.d`` found (the previous
    BSDF sample's, or the camera ray's), MIS-weighted against the light sample that could have
    found it (the camera ray's weight is 1), and the index the vertex's signature names: the
    primitive hit, or for a ray that escaped into an environment map the texel it saw."""
    is_light, p_light = emitter_pdf(lights, geo, s.prev_p, hit)
    w_emit = _bsdf_hit_weight(is_light, s.prev_pdf, p_light, cfg.mis, i)
    emitted = mats.emission[hit.material]
    radiance = s.radiance + jnp.where(alive, beta * emitted * w_emit, 0.0)
    hit_index = hit.prim
    if geo.env is not None:
        le_env, p_env, texel = environment_radiance(lights, mats, geo, s.d)
        escaped = s.alive & ~hit.found
        w_env = _bsdf_hit_weight(jnp.asarray(True), s.prev_pdf, p_env, cfg.mis, i)
        radiance = radiance + jnp.where(escaped, beta * le_env * w_env, 0.0)
        hit_index = jnp.where(escaped, texel, hit_index)
    return radiance, hit_index


class _NextEvent(NamedTuple):
    radiance: Array  # (3,) the light sample's MIS-weighted contribution (0 where it has none)
    counts: Array  # () bool: it contributed (visible light, pdf > 0, f > 0)
    light_branch: Array  # () bool: the tangent frame that mapped its uniforms (for the signature)
    light_kind: Array  # () int32: the kind of light it chose (0 where the path does not scatter)
    weights: Array  # (3,) the lobe probabilities of the BSDF pdf in its MIS weight


def _next_event(mats: DeviceMaterials, geo: DeviceGeometry, lights: LightTable, backend, cfg: TraceConfig,
                hit: Hit, mat: bsdf.SurfaceMaterial, v: Array, beta: Array, scatter: Array, u: Array,
                select_nee: bsdf.SurfaceMaterial | Array) -> _NextEvent:
    """Next-event estimation at a vertex: a light sample, its shadow ray, and its contribution
    ``beta f |l.ns| Le w / pdf_light`` with the MIS weight ``w`` against BSDF sampling
    (``select_nee``: the lobe probabilities of that BSDF pdf, or the material that sets them)."""
    with jax.named_scope("light_sample"):
        ls = sample_light(lights, mats, geo, hit.p, jnp.stack([u[0], u[1], u[2], u[7]]))
    wl = ls.direction
    o_shadow = jnp.where(scatter, offset_origin(hit.p, hit.ng, wl), 0.0)
    with jax.named_scope("shadow_ray"):
        visible = reaches_first(geo, backend, o_shadow, jnp.where(scatter, wl, 0.0), *shadow_target(ls))
    bcfg = cfg.bsdf
    w_nee = (bsdf.direction_weights(v, wl, hit.ng, hit.ns, mat, bcfg, select_nee)
             if isinstance(select_nee, bsdf.SurfaceMaterial) else select_nee)
    with jax.named_scope("bsdf_eval"):
        f, p_bsdf = bsdf.eval_and_pdf(v, wl, hit.ng, hit.ns, mat, bcfg, w_nee)
    w = mis_weight(ls.pdf, p_bsdf, cfg.mis)
    contrib = beta * f * jnp.abs(dot(wl, hit.ns)) * ls.radiance * safe_div(w, ls.pdf, eps=1e-30)
    nee_on = scatter & visible & (ls.pdf > 0.0)
    return _NextEvent(jnp.where(nee_on, contrib, 0.0), nee_on & (max3(f) > 0.0), scatter & ls.frame_branch,
                      jnp.where(scatter, ls.kind, 0), w_nee)


def trace(
    mats: DeviceMaterials,
    geo: DeviceGeometry,
    lights: LightTable,
    backend,
    cfg: TraceConfig,
    key: Array,
    o: Array,
    d: Array,
    sel_mats: DeviceMaterials | None = None,
    frozen_w: Array | None = None,
    record_w: bool = False,
    touch_mask: Array | None = None,
) -> tuple[PathState, Array | None]:
    """One random path named ``key`` from ray ``o + t d``: its final state and lobe weights.

    The state's ``radiance`` (3,) is the radiance arriving at ``o`` from direction ``-d``, its
    ``signature`` names the path's discrete structure. With ``record_w`` the second value is the
    (max_depth + 1, 2, 3) lobe probabilities used at each vertex (else None); ``frozen_w`` of that shape
    makes the path use those weights instead (see :func:`bounce`, also for ``touch_mask``).

    A fixed ``max_depth + 1`` bounces in a rolled ``fori_loop``: this form has reverse-mode
    derivatives. :mod:`glasspt.integrator.refill` renders the same paths faster, without them.
    """

    # Checkpointed: reverse mode stores each bounce's carry (the path state), not its
    # intermediates, and recomputes the bounce on the way back.
    @jax.checkpoint
    def body(i, carry):
        s, w_rec = carry
        w_i = None if frozen_w is None else frozen_w[i]
        s = bounce(mats, geo, lights, backend, cfg, key, i, s, sel_mats, w_i, touch_mask)
        if record_w:
            w_rec = w_rec.at[i].set(s.lobe_w)
        return s, w_rec

    w0 = jnp.zeros((cfg.max_depth + 1, 2, 3), jnp.float32) if record_w else None
    return jax.lax.fori_loop(0, cfg.max_depth + 1, body, (start_state(o, d), w0))
