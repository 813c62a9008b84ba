"""``render_rgb``: synthetic specular-metal scene images (GL fragment shading, supersampled)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from kornia.core.check import KORNIA_CHECK

from kspecpose.render.environment import as_background, as_environment
from kspecpose.render.gl_context import GLState, gl_session
from kspecpose.render.instances import instance_params
from kspecpose.render.mesh_data import MeshData
from kspecpose.render.output import RGBRender
from kspecpose.render.renderer import Renderer, check_render_inputs, lookup_models
from kspecpose.render.shading import (
    MAX_LIGHTS,
    RGB_FS,
    RGB_VS,
    Light,
    Material,
    random_env_rotation,
    random_lights,
    random_material,
)


def _resolve_materials(materials: Any, ids: list[int], rng: np.random.Generator) -> list[Material]:
    if materials is None:
        return [random_material(rng) for _ in ids]
    if isinstance(materials, Material):
        return [materials] * len(ids)
    if isinstance(materials, Mapping):
        missing = sorted({i for i in ids if i not in materials})
        KORNIA_CHECK(not missing, f"materials: no Material for obj_id(s) {missing}")
        return [materials[i] for i in ids]
    mats = list(materials)
    KORNIA_CHECK(len(mats) == len(ids), f"materials: expected {len(ids)} (one per object), got {len(mats)}")
    KORNIA_CHECK(all(isinstance(m, Material) for m in mats), "materials: expected Material instances")
    return mats


def _resolve_lights(lights: Any, rng: np.random.Generator) -> list[Light]:
    if lights is None:
        return random_lights(rng)
    ls = [lights] if isinstance(lights, Light) else list(lights)
    KORNIA_CHECK(all(isinstance(x, Light) for x in ls), "lights: expected Light instances")
    KORNIA_CHECK(len(ls) <= MAX_LIGHTS, f"lights: at most {MAX_LIGHTS} lights, got {len(ls)}")
    return ls


def _rgb_program(st: GLState):
    return st.get_or_create("programs", "rgb", lambda: st.ctx.program(vertex_shader=RGB_VS, fragment_shader=RGB_FS))


def _shading_vao(st: GLState, mesh: MeshData):
    cache = st.cache("shading")
    key = id(mesh)
    entry = cache.get(key)
    if entry is not None and entry[0] is mesh:
        return entry[1]
    if entry is not None:
        for o in entry[1]:
            o.release()
    v, n, f = mesh.shading_mesh()
    ctx = st.ctx
    vbo = ctx.buffer(np.concatenate([v, n], axis=1).astype("f4").tobytes())
    ibo = ctx.buffer(f.astype("i4").tobytes())
    vao = ctx.vertex_array(_rgb_program(st), [(vbo, "3f 3f", "in_pos", "in_normal")], index_buffer=ibo, index_element_size=4)
    cache[key] = (mesh, (vao, ibo, vbo))
    if len(cache) > 64:
        old = next(iter(cache))
        for o in cache.pop(old)[1]:
            o.release()
    return vao, ibo, vbo


def render_rgb(
    models: Any,
    obj_ids: Any,
    R: torch.Tensor,
    t: torch.Tensor,
    K: torch.Tensor,
    height: int,
    width: int,
    *,
    background: Any = None,
    environment: Any = None,
    materials: Any = None,
    lights: Any = None,
    seed: int = 0,
    supersample: int = 3,
    exposure: float | None = None,
) -> RGBRender:
    """Render a scene of specular metal parts over a background, as a camera would see it.

    Each object gets a Cook-Torrance/GGX metal material, lit by several lights and
    by the reflection of an environment map; the image is rendered at
    ``supersample`` x the size and box-filtered (anti-aliasing), then composited
    over the background with the filtered coverage.

    Args:
        models: ``Mapping[int, ObjectModel]`` or a sequence of models (by ``.obj_id``).
        obj_ids: (N,) obj_ids of the scene's objects.
        R: (N, 3, 3); t: (N, 3) mm, object-to-camera; K: (3, 3) intrinsics.
        height, width: image size.
        background: None (procedural, seeded), a (3, H, W) image in [0, 1] (resized if
            needed), or an image file / folder of images (one picked by ``seed``).
        environment: None (procedural HDR, seeded), a (3, h, w) linear equirectangular
            map, or an image file / folder.
        materials: None (random per object), one :class:`Material`, a sequence of N, or a
            ``Mapping[obj_id, Material]``.
        lights: None (2..5 random lights), or up to 8 :class:`Light` (camera frame).
        seed: seeds every random choice; the same seed gives the same image.
        supersample: anti-aliasing factor (1 = none).
        exposure: brightness multiplier before tone mapping (random in 0.6..1.3 if None).

    Returns:
        :class:`RGBRender`: ``image`` (3, H, W) in [0, 1], ``depth`` (1, H, W) mm and
        ``instance_ids`` (1, H, W) (-1 background), on ``R``'s device.

    Convention:
        Same projection as :class:`Renderer` (OpenCV K, pixel centres at integers), so
        depth, ids and the image line up pixel for pixel with its renders.

    Example:
        >>> from kspecpose.render.sample_meshes import box_model
        >>> K = torch.tensor([[60., 0., 23.5], [0., 60., 23.5], [0., 0., 1.]])
        >>> out = render_rgb([box_model()], [1], torch.eye(3)[None], torch.tensor([[0., 0., 80.]]), K, 48, 48, seed=1)
        >>> out.image.shape, bool(out.image.min() >= 0 and out.image.max() <= 1), int(out.instance_ids.max())
        (torch.Size([3, 48, 48]), True, 0)
    """
    KORNIA_CHECK(int(height) > 0 and int(width) > 0, f"render_rgb: height and width must be > 0, got {height}x{width}")
    KORNIA_CHECK(1 <= int(supersample) <= 8, f"render_rgb: supersample must be in 1..8, got {supersample}")
    H, W, s = int(height), int(width), int(supersample)
    objs, ids = lookup_models(models, obj_ids)
    K = torch.as_tensor(K)
    KORNIA_CHECK(K.dim() == 2 or K.shape[0] == 1, f"render_rgb: K must be (3, 3), got {tuple(K.shape)}")
    K = K.reshape(3, 3)
    n = len(ids)
    dev = torch.as_tensor(R).device
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, 2**31 - 1, size=2)
    bg = as_background(background, H, W, int(seeds[0]))
    if n == 0:
        z = torch.zeros(1, H, W)
        return RGBRender(bg.to(dev), z.to(dev), torch.full((1, H, W), -1, dtype=torch.long, device=dev))
    R, t, Kb = check_render_inputs(R, t, K, n)
    env = as_environment(environment, int(seeds[1]))
    mats = _resolve_materials(materials, ids, rng)
    lts = _resolve_lights(lights, rng)
    env_rot = random_env_rotation(rng)
    exposure = float(rng.uniform(0.6, 1.3)) if exposure is None else float(exposure)
    KORNIA_CHECK(math.isfinite(exposure) and exposure > 0, f"render_rgb: exposure must be > 0, got {exposure}")
    grains = rng.uniform(0.0, 0.6, n)
    grain_freqs = rng.uniform(0.5, 3.0, n)

    renderer = Renderer(H, W, backend="gl")
    scene = renderer.render_scene(models, ids, R, t, K, edges=False)
    meshes = [renderer.mesh_data(m) for m in objs]
    p = instance_params(meshes, R, t, Kb, scene=True)

    with gl_session() as st:
        ctx = st.ctx
        prog = _rgb_program(st)
        fw, fh = W * s, H * s
        targets = st.cache("rgb_targets")
        if (fw, fh) not in targets:
            if len(targets) >= 2:
                for o in targets.pop(next(iter(targets))):
                    o.release()
            tex = ctx.texture((fw, fh), 4, dtype="f4")
            depth = ctx.depth_renderbuffer((fw, fh))
            targets[(fw, fh)] = (ctx.framebuffer(color_attachments=[tex], depth_attachment=depth), depth, tex)
        fbo = targets[(fw, fh)][0]
        env_np = np.ascontiguousarray(env.permute(1, 2, 0).numpy(), dtype="f4")
        env_tex = ctx.texture((env_np.shape[1], env_np.shape[0]), 3, env_np.tobytes(), dtype="f4")
        try:
            env_tex.build_mipmaps()
            env_tex.filter = (ctx.LINEAR_MIPMAP_LINEAR, ctx.LINEAR)
            env_tex.repeat_x, env_tex.repeat_y = True, False
            env_tex.use(location=0)
            fbo.use()
            fbo.viewport = (0, 0, fw, fh)
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            ctx.enable(ctx.DEPTH_TEST)
            ctx.disable(ctx.BLEND)
            ctx.front_face = "cw"
            ctx.cull_face = "back"
            for i in range(4):
                ctx.disable_direct(0x3000 + i)
            prog["env"].value = 0
            prog["env_levels"].value = float(1 + int(math.log2(max(env_np.shape[:2]))))
            prog["env_rot"].write(np.ascontiguousarray(env_rot.T, dtype="f4").tobytes())  # GLSL mat3 is column-major
            prog["env_strength"].value = 1.0
            prog["exposure"].value = exposure
            prog["fb_size"].value = (fw, fh)
            lv = np.zeros((MAX_LIGHTS, 4), "f4")
            lr = np.zeros((MAX_LIGHTS, 3), "f4")
            for j, lt in enumerate(lts):
                lv[j, :3] = lt.vector
                lv[j, 3] = 0.0 if lt.kind == "directional" else 1.0
                lr[j] = np.asarray(lt.color) * lt.intensity
            prog["n_lights"].value = len(lts)
            prog["light_vec"].write(lv.tobytes())
            prog["light_rad"].write(lr.tobytes())
            for i in range(n):
                rt = torch.cat([p.R[i], p.t[i, :, None]], 1).cpu().numpy()
                Ki = p.K[i].cpu().numpy()
                prog["rt0"].value, prog["rt1"].value, prog["rt2"].value = (tuple(float(x) for x in rt[r]) for r in range(3))
                prog["kk"].value = (s * Ki[0, 0], s * Ki[1, 1], s * (Ki[0, 2] + 0.5) - 0.5, s * (Ki[1, 2] + 0.5) - 0.5)
                prog["k2"].value = (s * Ki[0, 1], float(p.near[i]), float(p.far[i]))
                prog["base_color"].value = tuple(float(c) for c in mats[i].base_color)
                prog["roughness"].value = float(mats[i].roughness)
                prog["metallic"].value = float(mats[i].metallic)
                prog["grain"].value = float(grains[i])
                prog["grain_freq"].value = float(grain_freqs[i])
                if meshes[i].closed:
                    ctx.enable(ctx.CULL_FACE)
                else:
                    ctx.disable(ctx.CULL_FACE)
                _shading_vao(st, meshes[i])[0].render()
            ctx.disable(ctx.CULL_FACE)
            rgba = np.empty((fh, fw, 4), dtype=np.float32)
            fbo.read_into(rgba, components=4, dtype="f4")
        finally:
            env_tex.release()
    # Box filter s x s: premultiplied colour and coverage.
    rgba = rgba.reshape(H, s, W, s, 4).mean(axis=(1, 3))
    fg = torch.from_numpy(np.ascontiguousarray(rgba.transpose(2, 0, 1)))
    alpha = fg[3:4]
    image = (fg[:3] + (1.0 - alpha) * bg).clamp(0.0, 1.0)
    return RGBRender(image=image.to(dev), depth=scene.depth[0].to(dev), instance_ids=scene.instance_ids[0].to(dev))
