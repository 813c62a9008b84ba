"""GLSL sources for the mask/depth/edge passes (tiled, instanced: one instance = one pose).

Projection (all passes): an OpenCV pixel ``(u, v)`` of a tile whose top-left is
fb pixel ``(x0, y0)`` lands at window coordinate ``(x0 + u + 0.5, y0 + v + 0.5)``.
y is not flipped, so the framebuffer's memory rows read back top-down in image
order. ``gl_ClipDistance`` keeps each instance inside its tile.
"""

# Per-instance attributes shared by the passes: rows of [R|t], (fx, fy, cx, cy),
# (skew, near, far, label), (tile x0, y0, W, H), (edge depth tolerance, -, -, -).
INSTANCE_FORMAT = "4f 4f 4f 4f 4f 4f 4f/i"
INSTANCE_ATTRS = ("i_rt0", "i_rt1", "i_rt2", "i_k", "i_k2", "i_tile", "i_misc")
INSTANCE_FLOATS = 28

_INSTANCE_DECL = """
in vec4 i_rt0; in vec4 i_rt1; in vec4 i_rt2;
in vec4 i_k; in vec4 i_k2; in vec4 i_tile; in vec4 i_misc;
"""

MESH_VS = (
    "#version 330\n"
    + _INSTANCE_DECL
    + """
in vec3 in_pos;
uniform vec2 fb_size;
out float v_z;
flat out float v_label;
void main() {
    vec4 p = vec4(in_pos, 1.0);
    vec3 c = vec3(dot(i_rt0, p), dot(i_rt1, p), dot(i_rt2, p));
    float U = i_k.x * c.x + i_k2.x * c.y + i_k.z * c.z;   // u * z
    float V = i_k.y * c.y + i_k.w * c.z;                  // v * z
    float n = i_k2.y, f = i_k2.z;
    gl_Position = vec4(2.0 * (U + (i_tile.x + 0.5) * c.z) / fb_size.x - c.z,
                       2.0 * (V + (i_tile.y + 0.5) * c.z) / fb_size.y - c.z,
                       (f + n) / (f - n) * c.z - 2.0 * f * n / (f - n),
                       c.z);
    gl_ClipDistance[0] = U + 0.5 * c.z;
    gl_ClipDistance[1] = (i_tile.z - 0.5) * c.z - U;
    gl_ClipDistance[2] = V + 0.5 * c.z;
    gl_ClipDistance[3] = (i_tile.w - 0.5) * c.z - V;
    v_z = c.z;
    v_label = i_k2.w;
}
"""
)

MESH_FS = """
#version 330
in float v_z;
flat in float v_label;
layout(location = 0) out vec2 f_out;
void main() { f_out = vec2(v_z, v_label); }
"""

EDGE_VS = (
    "#version 330\n"
    + _INSTANCE_DECL
    + """
in vec3 in_pos; in vec3 in_na; in vec3 in_nb; in float in_sharp;
out vec3 g_cam; out float g_fa; out float g_fb; out float g_sharp;
flat out vec4 g_k; flat out vec4 g_k2; flat out vec4 g_tile; flat out float g_tol;
void main() {
    vec4 p = vec4(in_pos, 1.0);
    g_cam = vec3(dot(i_rt0, p), dot(i_rt1, p), dot(i_rt2, p));
    vec3 na = vec3(dot(i_rt0.xyz, in_na), dot(i_rt1.xyz, in_na), dot(i_rt2.xyz, in_na));
    vec3 nb = vec3(dot(i_rt0.xyz, in_nb), dot(i_rt1.xyz, in_nb), dot(i_rt2.xyz, in_nb));
    // n . x is constant over a face's plane, so its sign says whether the face looks at the camera.
    g_fa = dot(na, g_cam);
    g_fb = dot(nb, g_cam);
    g_sharp = in_sharp;
    g_k = i_k; g_k2 = i_k2; g_tile = i_tile; g_tol = i_misc.x;
}
"""
)

EDGE_GS = """
#version 330
layout(lines) in;
layout(triangle_strip, max_vertices = 4) out;
in vec3 g_cam[]; in float g_fa[]; in float g_fb[]; in float g_sharp[];
flat in vec4 g_k[]; flat in vec4 g_k2[]; flat in vec4 g_tile[]; flat in float g_tol[];
uniform vec2 fb_size;
uniform float half_width;
out float v_z;
noperspective out float v_off;
flat out vec2 v_n;
flat out vec4 v_tile;
flat out float v_tol;

vec2 to_px(vec3 c) {
    return vec2(g_k[0].x * c.x / c.z + g_k2[0].x * c.y / c.z + g_k[0].z, g_k[0].y * c.y / c.z + g_k[0].w);
}

void emit(vec2 px, float z, float off, vec2 n) {
    vec4 t = g_tile[0];
    gl_Position = vec4((2.0 * (t.x + px.x + 0.5) / fb_size.x - 1.0) * z,
                       (2.0 * (t.y + px.y + 0.5) / fb_size.y - 1.0) * z, 0.0, z);
    gl_ClipDistance[0] = (px.x + 0.5) * z;
    gl_ClipDistance[1] = (t.z - 0.5 - px.x) * z;
    gl_ClipDistance[2] = (px.y + 0.5) * z;
    gl_ClipDistance[3] = (t.w - 0.5 - px.y) * z;
    v_z = z; v_off = off; v_n = n; v_tile = t; v_tol = g_tol[0];
    EmitVertex();
}

void main() {
    bool contour = g_fa[0] * g_fb[0] < 0.0;
    if (g_sharp[0] < 0.5 && !contour) return;
    vec3 a = g_cam[0], b = g_cam[1];
    float zn = g_k2[0].y;
    if (a.z < zn && b.z < zn) return;
    if (a.z < zn) a = mix(a, b, (zn - a.z) / (b.z - a.z));
    else if (b.z < zn) b = mix(b, a, (zn - b.z) / (a.z - b.z));
    vec2 pa = to_px(a), pb = to_px(b);
    vec2 d = pb - pa;
    float L = length(d);
    vec2 dir = L > 1e-6 ? d / L : vec2(1.0, 0.0);
    vec2 n = vec2(-dir.y, dir.x);
    float h = half_width;
    emit(pa - dir * h - n * h, a.z, -h, n);
    emit(pa - dir * h + n * h, a.z, h, n);
    emit(pb + dir * h - n * h, b.z, -h, n);
    emit(pb + dir * h + n * h, b.z, h, n);
    EndPrimitive();
}
"""

# The edge visibility rule (see edges.py): at most tol behind the farthest surface of the 3x3
# pixels around the centreline pixel, or next to background.
_EDGE_VISIBLE = """
uniform sampler2D z_tex;
bool edge_visible(ivec2 ci, ivec2 lo, ivec2 hi, float z_edge, float tol) {
    float zmax = 0.0;
    for (int dy = -1; dy <= 1; ++dy)
        for (int dx = -1; dx <= 1; ++dx) {
            float z = texelFetch(z_tex, clamp(ci + ivec2(dx, dy), lo, hi), 0).r;
            if (z <= 0.0) return true;
            zmax = max(zmax, z);
        }
    return z_edge <= zmax + tol;
}
"""

# Visibility is decided at the centreline pixel, not at each fragment of the widened line,
# so wide lines do not get clipped by the surfaces next to the crease.
EDGE_FS = (
    """
#version 330
"""
    + _EDGE_VISIBLE
    + """
in float v_z;
noperspective in float v_off;
flat in vec2 v_n;
flat in vec4 v_tile;
flat in float v_tol;
layout(location = 0) out float f_edge;
void main() {
    vec2 c = gl_FragCoord.xy - v_off * v_n;
    ivec2 ci = ivec2(floor(c));
    ivec2 lo = ivec2(v_tile.xy);
    ivec2 hi = lo + ivec2(v_tile.zw) - 1;
    if (!edge_visible(ci, lo, hi, v_z, v_tol)) discard;
    f_edge = 1.0;
}
"""
)

FULLSCREEN_VS = """
#version 330
in vec2 in_xy;
void main() { gl_Position = vec4(in_xy, 0.0, 1.0); }
"""

SILHOUETTE_FS = """
#version 330
uniform sampler2D z_tex;
uniform ivec2 tile_size;
uniform int radius;
uniform float radius2;
layout(location = 0) out float f_edge;
void main() {
    ivec2 p = ivec2(floor(gl_FragCoord.xy));
    ivec2 lo = (p / tile_size) * tile_size;
    ivec2 hi = lo + tile_size - 1;
    vec2 s = texelFetch(z_tex, p, 0).rg;
    if (s.g <= 0.0) discard;
    for (int dy = -radius; dy <= radius; ++dy)
        for (int dx = -radius; dx <= radius; ++dx) {
            float r2 = float(dx * dx + dy * dy);
            if (r2 == 0.0 || r2 > radius2) continue;
            vec2 q = texelFetch(z_tex, clamp(p + ivec2(dx, dy), lo, hi), 0).rg;
            if (q.g <= 0.0 || (q.g != s.g && q.r > s.r)) { f_edge = 1.0; return; }
        }
    discard;
}
"""

# Edges as native (wide) GL lines: no geometry shader. Each line vertex carries its edge's other
# endpoint, so both know the whole centreline; edges that are neither sharp nor contours are
# moved outside the clip volume and dropped by the clipper.
EDGE_LINE_VS = (
    "#version 330\n"
    + _INSTANCE_DECL
    + """
in vec3 in_pos; in vec3 in_other; in vec3 in_na; in vec3 in_nb; in float in_sharp;
uniform vec2 fb_size;
uniform int closed;
out float v_z;
flat out vec4 v_line;
flat out vec4 v_tile;
flat out float v_tol;

vec3 cam(vec3 x) { vec4 p = vec4(x, 1.0); return vec3(dot(i_rt0, p), dot(i_rt1, p), dot(i_rt2, p)); }
vec2 window(vec3 c) {
    return vec2(i_k.x * c.x / c.z + i_k2.x * c.y / c.z + i_k.z, i_k.y * c.y / c.z + i_k.w) + i_tile.xy + 0.5;
}
void main() {
    vec3 a = cam(in_pos), b = cam(in_other);
    vec3 na = vec3(dot(i_rt0.xyz, in_na), dot(i_rt1.xyz, in_na), dot(i_rt2.xyz, in_na));
    vec3 nb = vec3(dot(i_rt0.xyz, in_nb), dot(i_rt1.xyz, in_nb), dot(i_rt2.xyz, in_nb));
    // n . x is constant over a face's plane, so its sign says whether the face looks at the camera.
    float fa = dot(na, a), fb = dot(nb, a);
    // On a closed mesh a sharp edge between two back faces is hidden: skip it early.
    bool draw = (in_sharp > 0.5 && (closed == 0 || fa < 0.0 || fb < 0.0)) || fa * fb < 0.0;
    v_z = a.z;
    v_tile = i_tile;
    v_tol = i_misc.x;
    if (!draw) {
        // Outside the clip volume: the clipper drops the line.
        gl_Position = vec4(0.0, 0.0, 2.0, 1.0);
        v_line = vec4(0.0);
        return;
    }
    float n = i_k2.y, f = i_k2.z;
    float U = i_k.x * a.x + i_k2.x * a.y + i_k.z * a.z;
    float V = i_k.y * a.y + i_k.w * a.z;
    gl_Position = vec4(2.0 * (U + (i_tile.x + 0.5) * a.z) / fb_size.x - a.z,
                       2.0 * (V + (i_tile.y + 0.5) * a.z) / fb_size.y - a.z,
                       (f + n) / (f - n) * a.z - 2.0 * f * n / (f - n),
                       a.z);
    gl_ClipDistance[0] = U + 0.5 * a.z;
    gl_ClipDistance[1] = (i_tile.z - 0.5) * a.z - U;
    gl_ClipDistance[2] = V + 0.5 * a.z;
    gl_ClipDistance[3] = (i_tile.w - 0.5) * a.z - V;
    // The centreline, clipped to the near plane, in window coordinates.
    vec3 ac = a, bc = b;
    if (ac.z < n) ac = mix(ac, bc, clamp((n - ac.z) / (bc.z - ac.z), 0.0, 1.0));
    if (bc.z < n) bc = mix(bc, ac, clamp((n - bc.z) / (ac.z - bc.z), 0.0, 1.0));
    ac.z = max(ac.z, n);
    bc.z = max(bc.z, n);
    v_line = vec4(window(ac), window(bc));
}
"""
)

EDGE_LINE_FS = (
    """
#version 330
"""
    + _EDGE_VISIBLE
    + """
in float v_z;
flat in vec4 v_line;
flat in vec4 v_tile;
flat in float v_tol;
layout(location = 0) out float f_edge;
void main() {
    ivec2 lo = ivec2(v_tile.xy);
    ivec2 hi = lo + ivec2(v_tile.zw) - 1;
    ivec2 p = ivec2(floor(gl_FragCoord.xy));
    if (any(lessThan(p, lo)) || any(greaterThan(p, hi))) discard;  // wide lines may spill over the tile
    vec2 a = v_line.xy, d = v_line.zw - v_line.xy;
    float s = clamp(dot(gl_FragCoord.xy - a, d) / max(dot(d, d), 1e-12), 0.0, 1.0);
    ivec2 ci = ivec2(floor(a + s * d));
    if (!edge_visible(ci, lo, hi, v_z, v_tol)) discard;
    f_edge = 1.0;
}
"""
)
