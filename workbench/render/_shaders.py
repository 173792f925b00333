"""A cheap Lambert shader for pyrender on the CPU (Mesa llvmpipe).

pyrender's physically based ``mesh.frag`` (Cook-Torrance BRDF, a loop over every light type)
and ``mesh.vert`` (a 4x4 matrix inverse per vertex for the normals) dominate the frame time on
a software rasterizer: about 50 ms for the hand in front of the camera against about 15 ms
with this pair. The replacement keeps pyrender's inputs, uniforms and defines, so pyrender
drives it unchanged: base colour (factor x sRGB texture x vertex colour), ambient light plus a
Lambert term for the directional lights (``c_diff / pi * radiance * n.l``, the diffuse part of
pyrender's BRDF without its specular lobe) and the same output gamma. Rigid poses only (no
non-uniform scale), which is what the workbench renders.

:func:`install` swaps pyrender's shader cache of one renderer for one that hands out these
programs (when its ``fast`` flag is set) and skips uniform uploads that repeat the value a
program already holds (pyrender re-sends the camera and lights for every primitive).
"""

from __future__ import annotations

import os
import tempfile
from typing import Any

#: GLSL shared by the vertex shader (the skinned hand, lit per vertex) and the fragment shader
#: (everything else): pyrender's light and material uniforms, and the lighting itself.
_LIGHTING = """struct DirectionalLight {
    vec3 color;
    float intensity;
    vec3 direction;
};
struct Material {
    vec3 emissive_factor;
#ifdef USE_METALLIC_MATERIAL
    vec4 base_color_factor;
    float metallic_factor;
    float roughness_factor;
#endif
#ifdef HAS_BASE_COLOR_TEX
    sampler2D base_color_texture;
#endif
};
uniform Material material;
uniform DirectionalLight directional_lights[MAX_DIRECTIONAL_LIGHTS];
uniform int n_directional_lights;
uniform vec3 ambient_light;
const float PI = 3.141592653589793;
// ambient plus a Lambert term per directional light (the diffuse part of pyrender's BRDF
// without its specular lobe), with pyrender's output gamma
vec4 lambert(vec4 base, vec3 n)
{
    vec3 c_diff = base.rgb * (1.0 - 0.04);
    vec3 color = base.rgb * ambient_light;
    for (int i = 0; i < n_directional_lights; i++) {
        float nl = clamp(dot(n, -directional_lights[i].direction), 0.0, 1.0);
        color += c_diff / PI * directional_lights[i].intensity * directional_lights[i].color * nl;
    }
    return clamp(vec4(pow(color, vec3(1.0 / 2.2)), base.a), 0.0, 1.0);
}"""

VERT = """#version 330 core
layout(location = 0) in vec3 position;
#ifdef NORMAL_LOC
layout(location = NORMAL_LOC) in vec3 normal;
#endif
#ifdef TEXCOORD_0_LOC
layout(location = TEXCOORD_0_LOC) in vec2 texcoord_0;
#endif
#ifdef COLOR_0_LOC
layout(location = COLOR_0_LOC) in vec4 color_0;
#endif
#ifdef TEXCOORD_1_LOC
layout(location = TEXCOORD_1_LOC) in vec2 texcoord_1;  // x: index of the vertex's hand link
uniform mat4 link_poses[MAX_SKIN_LINKS];
// The skinned hand is flat shaded (every face's vertices carry its normal) and untextured:
// its Lambert colour is constant over a face, so it is lit here, per vertex, instead of for
// every sample of every covered pixel (llvmpipe shades each of the 4 MSAA samples).
%LIGHTING%
out vec4 lit_color;
#endif
layout(location = INST_M_LOC) in mat4 inst_m;
uniform mat4 M;
uniform mat4 V;
uniform mat4 P;
out vec3 frag_position;
#ifdef NORMAL_LOC
out vec3 frag_normal;
#endif
#ifdef TEXCOORD_0_LOC
out vec2 uv_0;
#endif
#ifdef COLOR_0_LOC
out vec4 color_multiplier;
#endif
void main()
{
#ifdef TEXCOORD_1_LOC
    mat4 MI = M * link_poses[int(texcoord_1.x + 0.5)] * inst_m;
#else
    mat4 MI = M * inst_m;
#endif
    vec4 world = MI * vec4(position, 1.0);
    gl_Position = P * V * world;
    frag_position = world.xyz;
#ifdef NORMAL_LOC
    frag_normal = mat3(MI) * normal;  // rigid transform: the rotation is its own normal matrix
#endif
#ifdef TEXCOORD_0_LOC
    uv_0 = texcoord_0;
#endif
#ifdef COLOR_0_LOC
    color_multiplier = color_0;
#endif
#ifdef TEXCOORD_1_LOC
#ifdef USE_METALLIC_MATERIAL
    vec4 base = material.base_color_factor;
#else
    vec4 base = vec4(1.0);
#endif
#ifdef COLOR_0_LOC
    base = base * color_0;
#endif
#ifdef NORMAL_LOC
    vec3 n = normalize(mat3(MI) * normal);  // back faces are culled: no flip needed
#else
    vec3 n = vec3(0.0, 0.0, 1.0);
#endif
    lit_color = lambert(base, n);
#endif
}
"""

SEG_VERT = """#version 330 core
layout(location = 0) in vec3 position;
#ifdef TEXCOORD_1_LOC
layout(location = TEXCOORD_1_LOC) in vec2 texcoord_1;
uniform mat4 link_poses[MAX_SKIN_LINKS];
#endif
layout(location = INST_M_LOC) in mat4 inst_m;
uniform mat4 P;
uniform mat4 V;
uniform mat4 M;
void main()
{
#ifdef TEXCOORD_1_LOC
    gl_Position = P * V * M * link_poses[int(texcoord_1.x + 0.5)] * inst_m * vec4(position, 1.0);
#else
    gl_Position = P * V * M * inst_m * vec4(position, 1.0);
#endif
}
"""

VERT = VERT.replace("%LIGHTING%", _LIGHTING)

#: Most hand links one skinned mesh can carry (uniform storage: 4 vec4 per link).
MAX_SKIN_LINKS = 48

FRAG = """#version 330 core
%LIGHTING%in vec3 frag_position;
#ifdef NORMAL_LOC
in vec3 frag_normal;
#endif
#ifdef TEXCOORD_0_LOC
in vec2 uv_0;
#endif
#ifdef COLOR_0_LOC
in vec4 color_multiplier;
#endif
out vec4 frag_color;
#ifdef TEXCOORD_1_LOC
in vec4 lit_color;
#endif
vec4 srgb_to_linear(vec4 srgb)
{
    vec3 b_less = step(vec3(0.04045), srgb.xyz);
    vec3 lin = mix(srgb.xyz / vec3(12.92),
                   pow((srgb.xyz + vec3(0.055)) / vec3(1.055), vec3(2.4)), b_less);
    return vec4(lin, srgb.w);
}
void main()
{
#ifdef TEXCOORD_1_LOC
    frag_color = lit_color;  // the skinned hand, lit per vertex
    return;
#endif
#ifdef USE_METALLIC_MATERIAL
    vec4 base = material.base_color_factor;
#else
    vec4 base = vec4(1.0);
#endif
#ifdef HAS_BASE_COLOR_TEX
    base = base * srgb_to_linear(texture(material.base_color_texture, uv_0));
#endif
#ifdef COLOR_0_LOC
    base = base * color_multiplier;
#endif
#ifdef NORMAL_LOC
    vec3 n = normalize(frag_normal);
    if (!gl_FrontFacing) n = -n;
#else
    vec3 n = vec3(0.0, 0.0, 1.0);
#endif
    frag_color = lambert(base, n);
}
"""

FRAG = FRAG.replace("%LIGHTING%", _LIGHTING)

_DIR: str | None = None


def shader_dir() -> str:
    """A folder holding ``fast.vert`` and ``fast.frag`` (written once per process)."""
    global _DIR
    if _DIR is None or not os.path.isfile(os.path.join(_DIR, "fast_seg.vert")):
        d = tempfile.mkdtemp(prefix="workbench-shaders-")
        with open(os.path.join(d, "fast.vert"), "w") as f:
            f.write(VERT)
        with open(os.path.join(d, "fast.frag"), "w") as f:
            f.write(FRAG)
        with open(os.path.join(d, "fast_seg.vert"), "w") as f:
            f.write(SEG_VERT)
        _DIR = d
    return _DIR


def _cache_uniforms(program: Any, skin: Any = None) -> None:
    """Skip ``set_uniform`` calls that repeat the value the program already holds.

    pyrender sets the camera matrices and every light's uniforms again for each primitive;
    on a CPU renderer each call costs tens of microseconds of Python and driver work. A GL
    program keeps its uniform values, so a repeated value can be skipped.
    """
    import numpy as np

    set_uniform = program.set_uniform
    last: dict[str, Any] = {}
    uploaded = [-1]

    def upload_skin() -> None:
        # pyrender sets M right before each draw, with the program bound: the moment to send
        # the hand's link poses (one call for all links) when they changed since the last draw.
        from OpenGL import GL

        poses = skin.skin_poses
        if poses is None or uploaded[0] == skin.skin_version:
            return
        loc = GL.glGetUniformLocation(program._program_id, "link_poses")
        if loc != -1:
            GL.glUniformMatrix4fv(loc, len(poses), GL.GL_TRUE, poses)
        uploaded[0] = skin.skin_version

    def cached(name: str, value: Any, unsigned: bool = False) -> None:
        key = (
            (value.dtype.str, value.shape, value.tobytes())
            if isinstance(value, np.ndarray)
            else (
                type(value),
                value,
            )
        )
        if skin is not None and name == "M":
            upload_skin()
        if last.get(name) == key:
            return
        last[name] = key
        set_uniform(name, value, unsigned)

    program.set_uniform = cached
    program._wb_cached = True


def install(offscreen_renderer: Any, pyrender: Any) -> Any:
    """Give ``offscreen_renderer`` (a pyrender OffscreenRenderer, already created) the fast
    shaders for its lit meshes; returns the cache (its ``fast`` attribute switches them)."""
    base = pyrender.shader_program.ShaderProgramCache

    class FastShaderCache(base):  # type: ignore[misc, valid-type]
        fast = True
        skin_poses: Any = None  # (L, 4, 4) float32 T_palm_link of the skinned hand's links
        skin_version = 0

        def get_program(self, vertex_shader, fragment_shader, geometry_shader=None, defines=None):
            defines = dict(defines or {})
            skinned = "TEXCOORD_1_LOC" in defines
            if skinned:
                defines["MAX_SKIN_LINKS"] = MAX_SKIN_LINKS
            d = shader_dir()
            if self.fast and vertex_shader == "mesh.vert" and fragment_shader == "mesh.frag":
                vertex_shader = os.path.join(d, "fast.vert")
                fragment_shader = os.path.join(d, "fast.frag")
            elif skinned and vertex_shader == "segmentation.vert":
                vertex_shader = os.path.join(d, "fast_seg.vert")
            program = super().get_program(vertex_shader, fragment_shader, geometry_shader, defines)
            if not getattr(program, "_wb_cached", False):
                _cache_uniforms(program, self if skinned else None)
            return program

    inner = offscreen_renderer._renderer
    cache = inner._program_cache
    if getattr(cache, "fast", None) is None:
        # A new renderer has compiled nothing yet: swap the empty cache.
        cache = FastShaderCache()
        inner._program_cache = cache
    return cache
