"""Specular metal shading: materials, lights and the Cook-Torrance/GGX fragment shader.

Direct light: GGX normal distribution, Smith-Schlick geometry term, Schlick
Fresnel with ``F0 = mix(0.04, base_color, metallic)``. Image-based light: the
environment map sampled in the reflection direction at a mip level growing with
roughness (prefiltered by mipmapping), weighted by Karis' analytic split-sum
approximation; plus the diffuse part for non-metals. The result is exposed,
ACES-tone-mapped and gamma-encoded.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MAX_LIGHTS = 8

# Base colours (linear RGB) of the metals of machine parts: steels, aluminium, brass, copper, black oxide.
_METALS = (
    ((0.56, 0.57, 0.58), 0.06),
    ((0.62, 0.62, 0.64), 0.06),
    ((0.91, 0.92, 0.92), 0.04),
    ((0.91, 0.78, 0.45), 0.05),
    ((0.95, 0.64, 0.54), 0.05),
    ((0.08, 0.08, 0.09), 0.03),
)


@dataclass
class Material:
    """A surface: linear base colour (albedo for dielectrics, F0 for metals), roughness, metallic."""

    base_color: tuple[float, float, float] = (0.6, 0.6, 0.62)
    roughness: float = 0.25
    metallic: float = 1.0

    def __post_init__(self) -> None:
        c = np.asarray(self.base_color, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or not np.isfinite(c).all() or (c < 0).any() or (c > 1).any():
            raise ValueError(f"Material.base_color: expected 3 values in [0, 1], got {self.base_color}")
        if not 0.0 <= float(self.roughness) <= 1.0:
            raise ValueError(f"Material.roughness: expected a value in [0, 1], got {self.roughness}")
        if not 0.0 <= float(self.metallic) <= 1.0:
            raise ValueError(f"Material.metallic: expected a value in [0, 1], got {self.metallic}")


@dataclass
class Light:
    """A light in the camera frame.

    Attributes:
        kind: ``'directional'`` (``vector`` points from the scene towards the light) or
            ``'point'`` (``vector`` is its position in mm; falls off with the squared
            distance relative to 500 mm).
        vector: (3,) direction or position, camera frame.
        color: (3,) linear colour; intensity: scale.
    """

    kind: str = "directional"
    vector: tuple[float, float, float] = (0.0, -1.0, -1.0)
    color: tuple[float, float, float] = field(default=(1.0, 1.0, 1.0))
    intensity: float = 3.0

    def __post_init__(self) -> None:
        if self.kind not in ("directional", "point"):
            raise ValueError(f"Light.kind: expected 'directional' or 'point', got {self.kind!r}")
        v = np.asarray(self.vector, dtype=np.float64).reshape(-1)
        if v.shape != (3,) or not np.isfinite(v).all() or (self.kind == "directional" and np.linalg.norm(v) == 0):
            raise ValueError(f"Light.vector: expected 3 finite values (non-zero for a direction), got {self.vector}")
        if not np.isfinite(self.intensity) or self.intensity < 0:
            raise ValueError(f"Light.intensity: expected a finite value >= 0, got {self.intensity}")


def random_material(rng: np.random.Generator) -> Material:
    """A random machined-metal material: one of the common metals, tinted a little, rough 0.03..0.4 (mostly polished)."""
    base, jitter = _METALS[int(rng.integers(len(_METALS)))]
    c = np.clip(np.asarray(base) * (1.0 + rng.uniform(-jitter, jitter, 3)), 0.0, 1.0)
    rough = 0.03 + 0.37 * rng.random() ** 2
    return Material(base_color=tuple(float(x) for x in c), roughness=float(rough), metallic=float(rng.uniform(0.9, 1.0)))


def random_lights(rng: np.random.Generator, n: int | None = None) -> list[Light]:
    """2..5 random lights, mostly on the camera's side, strong enough to saturate highlights.

    Mostly point lights (compact highlights that move over a part as it turns); with
    probability 1/2 one of them sits next to the camera like a ring light, which puts
    highlights on the faces that look at the camera.
    """
    n = int(rng.integers(2, 6)) if n is None else int(n)
    lights = []
    for k in range(n):
        d = rng.normal(size=3)
        d[2] = -abs(d[2]) - 0.3  # towards the camera (camera z points into the scene)
        d /= np.linalg.norm(d)
        color = 0.75 + 0.25 * rng.random(3)
        if k == 0 and rng.random() < 0.5:
            pos = rng.normal(0.0, 40.0, 3)
            pos[2] = -abs(pos[2])
            lights.append(Light("point", tuple(pos), tuple(color), float(rng.uniform(0.5, 3.0))))
        elif rng.random() < 0.25:
            lights.append(Light("directional", tuple(d), tuple(color), float(rng.uniform(1.0, 5.0))))
        else:
            pos = d * rng.uniform(200.0, 800.0)
            lights.append(Light("point", tuple(pos), tuple(color), float(rng.uniform(2.0, 10.0))))
    return lights


def random_env_rotation(rng: np.random.Generator) -> np.ndarray:
    """Rotation camera -> environment frame: environment 'up' near the camera's -y, random heading and tilt."""
    yaw = rng.uniform(-np.pi, np.pi)
    tilt = rng.normal(0.0, 0.25, 2)
    # Camera (x right, y down, z forward) -> env (x, y horizontal, z up).
    base = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

    def rx(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])

    def ry(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

    def rz(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    return rz(yaw) @ rx(tilt[0]) @ ry(tilt[1]) @ base


RGB_VS = """
#version 330
in vec3 in_pos;
in vec3 in_normal;
uniform vec4 rt0; uniform vec4 rt1; uniform vec4 rt2;
uniform vec4 kk;       // fx, fy, cx, cy of the supersampled image
uniform vec3 k2;       // skew, near, far
uniform vec2 fb_size;
out vec3 v_pos;
out vec3 v_normal;
out vec3 v_obj;
void main() {
    vec4 p = vec4(in_pos, 1.0);
    vec3 c = vec3(dot(rt0, p), dot(rt1, p), dot(rt2, p));
    v_pos = c;
    v_normal = vec3(dot(rt0.xyz, in_normal), dot(rt1.xyz, in_normal), dot(rt2.xyz, in_normal));
    v_obj = in_pos;
    float U = kk.x * c.x + k2.x * c.y + kk.z * c.z;
    float V = kk.y * c.y + kk.w * c.z;
    float n = k2.y, f = k2.z;
    gl_Position = vec4(2.0 * (U + 0.5 * c.z) / fb_size.x - c.z, 2.0 * (V + 0.5 * c.z) / fb_size.y - c.z,
                       (f + n) / (f - n) * c.z - 2.0 * f * n / (f - n), c.z);
}
"""

RGB_FS = (
    """
#version 330
#define MAX_LIGHTS """
    + str(MAX_LIGHTS)
    + """
const float PI = 3.14159265359;
in vec3 v_pos;
in vec3 v_normal;
in vec3 v_obj;
uniform sampler2D env;
uniform float env_levels;
uniform mat3 env_rot;          // camera -> environment frame (z up)
uniform float env_strength;
uniform vec3 base_color;
uniform float roughness;
uniform float metallic;
uniform float grain;           // machining-mark roughness variation
uniform float grain_freq;
uniform int n_lights;
uniform vec4 light_vec[MAX_LIGHTS];    // xyz, w = 0 directional / 1 point
uniform vec3 light_rad[MAX_LIGHTS];
uniform float exposure;
layout(location = 0) out vec4 f_color;

vec3 env_at(vec3 d_cam, float lod) {
    vec3 d = normalize(env_rot * d_cam);
    float u = atan(d.y, d.x) / (2.0 * PI) + 0.5;
    float v = acos(clamp(d.z, -1.0, 1.0)) / PI;
    return textureLod(env, vec2(u, v), lod).rgb;
}
float d_ggx(float noh, float a) {
    float a2 = a * a;
    float d = noh * noh * (a2 - 1.0) + 1.0;
    return a2 / (PI * d * d);
}
float g_smith(float nov, float nol, float r) {
    float k = (r + 1.0) * (r + 1.0) / 8.0;
    return (nov / (nov * (1.0 - k) + k)) * (nol / (nol * (1.0 - k) + k));
}
vec3 f_schlick(float c, vec3 f0) { return f0 + (1.0 - f0) * pow(1.0 - c, 5.0); }
vec3 env_brdf(vec3 f0, float r, float nov) {
    const vec4 c0 = vec4(-1.0, -0.0275, -0.572, 0.022);
    const vec4 c1 = vec4(1.0, 0.0425, 1.04, -0.04);
    vec4 q = r * c0 + c1;
    float a004 = min(q.x * q.x, exp2(-9.28 * nov)) * q.x + q.y;
    vec2 ab = vec2(-1.04, 1.04) * a004 + q.zw;
    return f0 * ab.x + ab.y;
}
vec3 aces(vec3 x) {
    return clamp((x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0);
}
void main() {
    vec3 V = normalize(-v_pos);
    vec3 N = normalize(v_normal);
    if (dot(N, V) < 0.0) N = -N;   // open meshes: shade the side we see
    // Concentric / linear machining marks modulate roughness along the part.
    float marks = 0.5 + 0.5 * sin(grain_freq * length(v_obj.xy)) * sin(0.37 * grain_freq * v_obj.z + 1.3);
    float rough = clamp(roughness * (1.0 + grain * (marks - 0.5)), 0.03, 1.0);
    float a = rough * rough;
    vec3 f0 = mix(vec3(0.04), base_color, metallic);
    float nov = max(dot(N, V), 1e-4);
    vec3 color = vec3(0.0);
    for (int i = 0; i < MAX_LIGHTS; ++i) {
        if (i >= n_lights) break;
        vec3 L;
        vec3 rad = light_rad[i];
        if (light_vec[i].w < 0.5) {
            L = normalize(light_vec[i].xyz);
        } else {
            vec3 d = light_vec[i].xyz - v_pos;
            float dist = length(d);
            L = d / dist;
            rad *= (500.0 * 500.0) / max(dist * dist, 1.0);
        }
        float nol = dot(N, L);
        if (nol <= 0.0) continue;
        vec3 H = normalize(V + L);
        float noh = max(dot(N, H), 0.0);
        vec3 F = f_schlick(max(dot(H, V), 0.0), f0);
        vec3 spec = d_ggx(noh, a) * g_smith(nov, nol, rough) * F / (4.0 * nov * nol + 1e-4);
        vec3 diff = (1.0 - F) * (1.0 - metallic) * base_color / PI;
        color += (diff + spec) * rad * nol;
    }
    vec3 R = reflect(-V, N);
    vec3 spec_ibl = env_at(R, rough * (env_levels - 1.0)) * env_brdf(f0, rough, nov);
    vec3 diff_ibl = env_at(N, env_levels - 1.0) * base_color * (1.0 - metallic);
    color += env_strength * (spec_ibl + diff_ibl);
    f_color = vec4(pow(aces(color * exposure), vec3(1.0 / 2.2)), 1.0);
}
"""
)
