r"""An offscreen OpenGL rasteriser (moderngl, headless EGL) for pinhole and distorted OpenCV cameras.

Each view is rendered into one framebuffer with two colour targets (RGB + object id in alpha, and a float
camera depth) and a depth buffer, giving:

* ``color`` (H, W, 3) uint8 RGB: Blinn-Phong shaded, procedurally textured surfaces;
* ``ids`` (H, W) uint8: the object id of the nearest surface (0 = nothing, see :class:`MeshObject`);
* ``depth`` (H, W) float32: the camera-frame z of the nearest surface in metres (``inf`` = nothing).

Projection follows OpenCV exactly: a camera-frame point (x, y, z) lands on pixel coordinate
``u = fx·x/z + s·y/z + cx``, ``v = fy·y/z + cy``, where the centre of pixel (i, j) is at (i, j) and v
grows downwards (the convention of :mod:`handmvnet.geometry.crops`). The clip-space matrix of
:func:`projection_matrix` maps that point to window coordinate ``u + 0.5``; since GL's window rows and
``Framebuffer.read`` both start at y = 0, row 0 of the array read back is image row v = 0 — no flip.

Lens distortion (OpenCV's k1, k2, p1, p2, k3) cannot be done by a linear projection, so a distorted
view is rendered as a pinhole image with the same focal lengths over a field just large enough to cover
every undistorted ray of the output image, then resampled with ``cv2.remap`` through the distortion
model (:class:`DistortionWarp`). Depth and ids are resampled with nearest-neighbour lookups, so they
stay exact surface values.

On a CPU machine the context is Mesa's llvmpipe; ``LP_NUM_THREADS`` (set before the first context is
created) chooses how many threads it rasterises with.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from ..errors import HandMvNetError


class RenderError(HandMvNetError, RuntimeError):
    """No usable OpenGL context (missing EGL / driver)."""


#: Object ids written to the ``ids`` target.
BACKGROUND_ID, HAND_ID, OCCLUDER_ID, BACKDROP_ID, ARM_ID = 0, 1, 2, 3, 4

MAX_LIGHTS = 3
#: Lights (the first ones) that cast shadows.
MAX_SHADOWS = 2

#: Procedural surface patterns understood by the fragment shader.
PATTERNS = {"mottled": 0, "checker": 1, "stripes": 2, "wood": 3, "plain": 4, "grain": 5}

_VERTEX_SHADER = """
#version 330
uniform mat4 u_cam_from_world;
uniform mat4 u_proj;
uniform mat4 u_light_clip[2];
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_obj;
in float in_ao;
out vec3 v_world;
out vec3 v_normal;
out vec3 v_obj;
out float v_ao;
out float v_z;
out vec4 v_shadow0;
out vec4 v_shadow1;
void main() {
    vec4 cam = u_cam_from_world * vec4(in_pos, 1.0);
    v_world = in_pos;
    v_normal = in_normal;
    v_obj = in_obj;
    v_ao = in_ao;
    v_z = cam.z;
    v_shadow0 = u_light_clip[0] * vec4(in_pos, 1.0);
    v_shadow1 = u_light_clip[1] * vec4(in_pos, 1.0);
    gl_Position = u_proj * cam;
}
"""

#: Depth-only pass from a light (shadow maps).
_SHADOW_VERTEX_SHADER = """
#version 330
uniform mat4 u_light_clip;
in vec3 in_pos;
void main() { gl_Position = u_light_clip * vec4(in_pos, 1.0); }
"""
_SHADOW_FRAGMENT_SHADER = """
#version 330
void main() { }
"""

_FRAGMENT_SHADER = """
#version 330
in vec3 v_world;
in vec3 v_normal;
in vec3 v_obj;
in float v_ao;
in float v_z;
in vec4 v_shadow0;
in vec4 v_shadow1;
uniform vec3 u_cam_pos;
uniform vec3 u_ambient;
uniform vec3 u_light_dir[3];
uniform vec3 u_light_col[3];
uniform vec2 u_shadow_texel;   // PCF tap offset (shadow-map uv units) of light 0 (x)
uniform vec3 u_color;
uniform vec3 u_color2;
uniform vec3 u_color3;         // skin: palm-side albedo
uniform float u_spec;
uniform float u_shininess;
uniform float u_spec_var;
uniform float u_tex_scale;
uniform float u_tex_strength;
uniform float u_wrap;
uniform float u_object_id;
uniform float u_mirror;        // skin: -1 for a left hand (object coordinates mirrored x -> -x)
uniform vec3 u_seed;
uniform sampler3D u_noise;
uniform sampler2DShadow u_shadow0;
uniform sampler2DShadow u_shadow1;
uniform sampler3D u_marks;      // skin: baked creases / nails over the template (anatomy.bake_marks)
uniform vec3 u_marks_a;
uniform vec3 u_marks_b;
uniform float u_crease;        // skin: crease strength of this hand
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_depth;

float vnoise(vec3 x) {
    // trilinear value noise from a tiling random 3D texture: far cheaper on llvmpipe than hashing
    return texture(u_noise, x * (1.0 / 32.0)).r;
}
float fbm2(vec3 x) { return (2.0 * vnoise(x) + vnoise(x * 2.03 + vec3(1.7, 9.2, 3.1))) / 3.0; }
float lit_fraction(sampler2DShadow map, vec4 clip, float texel) {
    // 4 hardware-filtered (bilinear PCF) taps; outside the map = lit
    vec3 p = clip.xyz / clip.w * 0.5 + 0.5;
    float s = 0.25 * (texture(map, vec3(p.xy + vec2(-texel, -0.4 * texel), p.z))
                    + texture(map, vec3(p.xy + vec2(texel, 0.4 * texel), p.z))
                    + texture(map, vec3(p.xy + vec2(-0.4 * texel, texel), p.z))
                    + texture(map, vec3(p.xy + vec2(0.4 * texel, -texel), p.z)));
    return (p.x < 0.0 || p.x > 1.0 || p.y < 0.0 || p.y > 1.0) ? 1.0 : s;
}
float lit_fraction1(sampler2DShadow map, vec4 clip) {
    vec3 p = clip.xyz / clip.w * 0.5 + 0.5;
    return (p.x < 0.0 || p.x > 1.0 || p.y < 0.0 || p.y > 1.0) ? 1.0 : texture(map, p);
}
void main() {
    // PATTERN, DETAIL, SPECULAR, SKIN, MARKS and REALISTIC are #defines: one program per material kind,
    // because llvmpipe evaluates both sides of a branch (masked), so every optional fetch would cost every
    // pixel.
    // REALISTIC 0 is the classic style's shading, kept exactly: no shadows, no AO, no Fresnel term
    vec3 p = v_obj * u_tex_scale + u_seed;
    float t = 0.0;
#if PATTERN == 0
    t = DETAIL > 0 ? fbm2(p) : vnoise(p);
#elif PATTERN == 1
    vec3 c = floor(p);
    t = mod(c.x + c.y + c.z, 2.0);
#elif PATTERN == 2
    t = step(0.5, fract(p.x + 0.3 * vnoise(p * 0.5)));
#elif PATTERN == 3
    t = fract(length(p.xy) * 1.5 + 2.0 * vnoise(p * 0.7));
#elif PATTERN == 5
    // wood grain: soft stripes across x, wavy along them, with finer fibres
    float w = p.x + 0.9 * vnoise(vec3(0.08 * p.x, 0.6 * p.y, 0.6 * p.z))
              + 0.15 * vnoise(p * vec3(0.5, 4.0, 4.0));
    t = pow(0.5 + 0.5 * sin(6.2832 * w), 6.0);  // mostly the base colour, thin darker lines
    // lines finer than about two pixels fade to their mean (924 / 4096) instead of aliasing into moire
    t = mix(t, 0.2256, smoothstep(0.25, 0.6, fwidth(w)));
#endif
    vec3 albedo = mix(u_color, u_color2, t);
    float spec_k = u_spec;
    float shininess = u_shininess;
#if SKIN
    // template-frame (right hand) coordinates: palm faces -y, fingers along +x
    vec3 q = v_obj * vec3(u_mirror, 1.0, 1.0);
    float palmar = smoothstep(-0.001, -0.007, q.y) * smoothstep(0.125, 0.095, q.x);
    albedo = mix(albedo, u_color3 * (0.94 + 0.12 * t), palmar);
#if MARKS
    vec3 mk = texture(u_marks, q * u_marks_a + u_marks_b).rgb;  // baked creases, nail, free edge
    albedo *= 1.0 - u_crease * mk.r;
    float nail = mk.g;
    float free_edge = mk.b / max(mk.g, 0.05);
    vec3 nail_col = mix(vec3(0.62, 0.42, 0.40), vec3(0.85, 0.78, 0.72), free_edge);
    albedo = mix(albedo, mix(albedo, nail_col, 0.7), nail);
    spec_k = mix(spec_k, 0.45, nail);
    shininess = mix(shininess, 60.0, nail);
#endif
#endif
#if DETAIL
    // fine grain; the same noise varies the specular strength (oily / dry skin)
    float g = vnoise(p * 6.0 + vec3(5.0));
    albedo *= 1.0 + u_tex_strength * (g - 0.5);
    spec_k *= 1.0 - u_spec_var + 2.0 * u_spec_var * g;
#endif
    vec3 n = normalize(v_normal);
    vec3 view = normalize(u_cam_pos - v_world);
    if (dot(n, view) < 0.0) n = -n;  // two-sided: open meshes and back faces are shaded too
#if REALISTIC
    float shadow[3];
    shadow[0] = lit_fraction(u_shadow0, v_shadow0, u_shadow_texel.x);
    shadow[1] = lit_fraction1(u_shadow1, v_shadow1);  // the fill light: one tap is enough
    shadow[2] = 1.0;
    float ao = v_ao;
    vec3 diffuse = u_ambient * ao;
#if SKIN
    // subsurface-like softness: light wraps further around the terminator in red than in blue
    vec3 wrap = u_wrap * vec3(1.0, 0.55, 0.4);
#else
    vec3 wrap = vec3(u_wrap);
#endif
    for (int k = 0; k < 3; ++k) {  // fixed count (unused lights are black): no divergent loop
        float ndl = dot(n, -u_light_dir[k]);
        vec3 lambert = max((vec3(ndl) + wrap) / (1.0 + wrap), 0.0);
        diffuse += u_light_col[k] * lambert * (shadow[k] * (0.5 + 0.5 * ao));
    }
#else
    vec3 diffuse = u_ambient;
    for (int k = 0; k < 3; ++k) {  // fixed count (unused lights are black): no divergent loop
        float ndl = dot(n, -u_light_dir[k]);
        diffuse += u_light_col[k] * max((ndl + u_wrap) / (1.0 + u_wrap), 0.0);  // wrap: soft skin falloff
    }
#endif
    vec3 lit = albedo * diffuse;
#if SPECULAR
    // Blinn-Phong highlight of the key light (light 0) only: the fill lights' are too faint to matter
    vec3 l0 = -u_light_dir[0];
    float spec = pow(max(dot(n, normalize(l0 + view)), 0.0), shininess) * step(0.0, dot(n, l0));
#if REALISTIC
    float fresnel = 0.7 + 0.3 * pow(1.0 - max(dot(n, view), 0.0), 5.0);
    lit += u_light_col[0] * (spec_k * spec * fresnel * shadow[0]);
#else
    lit += u_light_col[0] * (spec_k * spec);
#endif
#endif
    f_color = vec4(sqrt(clamp(lit, 0.0, 1.0)), u_object_id / 255.0);  // display gamma ~2
    f_depth = v_z;
}
"""

#: Skin crease bands made by :func:`handmvnet.synth.anatomy.skin_marks` (baked into a volume).
NBANDS = 48


@dataclass
class Material:
    """Surface appearance: two colours mixed by a procedural ``pattern`` plus fine grain and specular.

    Colours are linear RGB in [0, 1]; ``tex_scale`` is pattern cycles per metre of object coordinates.
    ``detail`` False skips the fine grain and specular variation (for large, cheap surfaces).
    ``skin`` True shades creases (× ``crease``), nails and the lighter palm (``color3``) from ``marks``
    (the volume of :func:`handmvnet.synth.anatomy.bake_marks`), looked up at the object coordinates (the
    rest-pose template, x mirrored when ``mirror`` is -1 for a left hand), with red-shifted wrap lighting;
    a skin with ``marks`` None (the forearm's) has the palm colour and the lighting but no lookup.
    ``realistic`` True lights it with the realistic style's shading: the shadow maps of
    :meth:`Renderer.shadow_maps`, per-vertex ambient occlusion (:attr:`MeshObject.ao`) and a
    Fresnel-weighted highlight; False keeps the classic style's plain Blinn-Phong (``skin`` needs True).
    """

    color: tuple[float, float, float] = (0.8, 0.6, 0.5)
    color2: tuple[float, float, float] = (0.7, 0.5, 0.4)
    pattern: str = "mottled"
    tex_scale: float = 60.0
    tex_strength: float = 0.15
    specular: float = 0.2
    shininess: float = 20.0
    specular_variation: float = 0.3
    wrap: float = 0.0
    seed: tuple[float, float, float] = (0.0, 0.0, 0.0)
    detail: bool = True
    skin: bool = False
    color3: tuple[float, float, float] = (0.8, 0.6, 0.5)
    mirror: float = 1.0
    marks: Any = None
    crease: float = 1.0
    realistic: bool = False


@dataclass
class Lighting:
    """Ambient light plus up to three directional lights.

    ``directions`` (L, 3) world-frame directions the light travels in (from the light to the scene);
    ``colors`` (L, 3) linear RGB intensities; ``ambient`` (3,). The first :data:`MAX_SHADOWS` lights cast
    shadows when :meth:`Renderer.shadow_maps` is given to :meth:`Renderer.render`; ``softness`` (L,) is
    each light's penumbra as an angle (radians; the angular size of the lamp).
    """

    ambient: tuple[float, float, float] = (0.3, 0.3, 0.3)
    directions: np.ndarray = field(default_factory=lambda: np.array([[0.0, 0.3, 1.0]]))
    colors: np.ndarray = field(default_factory=lambda: np.array([[0.8, 0.8, 0.8]]))
    softness: np.ndarray = field(default_factory=lambda: np.array([0.02]))


@dataclass
class MeshObject:
    """A triangle mesh in the world frame.

    ``vertices`` (N, 3) metres, world frame; ``faces`` (F, 3) vertex indices; ``normals`` (N, 3)
    (computed from the faces when None); ``object_coords`` (N, 3) the coordinates the procedural texture
    is evaluated at (e.g. the rest-pose vertices, so the texture moves with the skin; default the
    vertices); ``ao`` (N,) ambient visibility in [0, 1] (1 = open sky; default 1);
    ``object_id`` the value written to the ``ids`` target (1 hand, 2 object, 3 backdrop, 4 forearm);
    ``casts_shadow`` whether it is drawn into the shadow maps; ``cull_back`` True for a closed mesh with
    outward-wound faces, whose back faces (always hidden behind its front) are skipped: far fewer
    triangles to rasterise for the dense hand mesh.
    """

    vertices: np.ndarray
    faces: np.ndarray
    material: Material = field(default_factory=Material)
    object_id: int = HAND_ID
    normals: np.ndarray | None = None
    object_coords: np.ndarray | None = None
    ao: np.ndarray | None = None
    casts_shadow: bool = True
    cull_back: bool = False


@dataclass
class ShadowMaps:
    """Depth maps of the shadow-casting lights: ``textures`` (moderngl depth textures), ``clip`` (2, 4, 4)
    world → light clip matrices and ``texel`` (2,) PCF tap offsets in map units. Made by
    :meth:`Renderer.shadow_maps`, valid until released with :meth:`Renderer.release_shadows`."""

    textures: list
    clip: np.ndarray
    texel: np.ndarray


@dataclass
class RenderOutput:
    """One rendered view: ``color`` (H, W, 3) uint8 RGB, ``ids`` (H, W) uint8, ``depth`` (H, W)
    float32 camera z in metres (``inf`` where nothing was drawn)."""

    color: np.ndarray
    ids: np.ndarray
    depth: np.ndarray


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (N, 3) of a mesh with ``vertices`` (N, 3), ``faces`` (F, 3)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tri = np.take(v, f, axis=0)  # (F, 3, 3); np.take: a third of fancy indexing's time
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (F, 3), length = 2·area
    # sum over each vertex's faces: one weighted bincount per axis (several times faster than np.add.at)
    idx = f.reshape(-1)
    rep = np.repeat(face_n, 3, axis=0)  # row 3i + k: face i's normal, for its corner k
    n = np.stack([np.bincount(idx, rep[:, a], minlength=len(v)) for a in range(3)], 1)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(length, 1e-12)


def projection_matrix(K: np.ndarray, width: int, height: int, near: float, far: float) -> np.ndarray:
    """The (4, 4) GL clip-from-camera matrix for OpenCV intrinsics ``K`` (3, 3) of a W×H image.

    Camera-frame points (OpenCV axes) go to clip space such that window x = u + 0.5, window y = v + 0.5
    with (u, v) the OpenCV pixel coordinates; depth maps [near, far] metres to NDC [-1, 1].
    """
    fx, s, cx = K[0, 0], K[0, 1], K[0, 2]
    fy, cy = K[1, 1], K[1, 2]
    p = np.zeros((4, 4))
    p[0] = [2 * fx / width, 2 * s / width, (2 * cx + 1) / width - 1, 0]
    p[1] = [0, 2 * fy / height, (2 * cy + 1) / height - 1, 0]
    p[2] = [0, 0, (far + near) / (far - near), -2 * far * near / (far - near)]
    p[3] = [0, 0, 1, 0]
    return p


class DistortionWarp:
    """Resample a pinhole rendering into the image of an OpenCV camera with distortion.

    For every output pixel centre the undistorted ray is found (``cv2.undistortPointsIter`` on a lattice,
    interpolated, see :func:`_undistorted_rays`); the pinhole
    image that is rendered keeps ``K``'s focal lengths and skew, with its principal point and size chosen so
    that all those rays fall inside it (at most ``max_scale`` times the output size; rays beyond come out
    black). ``render_K`` (3, 3) and ``render_size`` (W', H') describe that pinhole image.
    """

    def __init__(self, K: np.ndarray, dist: np.ndarray, size: tuple[int, int], max_scale: float = 2.0,
                 grid: int = 4):
        w, h = size
        K = np.asarray(K, dtype=np.float64)
        norm = _undistorted_rays(K, np.asarray(dist, np.float64).reshape(-1), w, h, grid)
        # pinhole pixels of the rays with K's focal lengths, before choosing the principal point (float32,
        # as the maps are: 3e-5 px at 1000 px)
        px = float(K[0, 0]) * norm[..., 0] + float(K[0, 1]) * norm[..., 1]
        py = float(K[1, 1]) * norm[..., 1]
        pad = 2.0
        extra_x, extra_y = (max_scale - 1) / 2 * w, (max_scale - 1) / 2 * h  # allowed growth per side
        lo_x = max(px.min() - pad, -K[0, 2] - extra_x)
        hi_x = min(px.max() + pad, w - K[0, 2] + extra_x)
        lo_y = max(py.min() - pad, -K[1, 2] - extra_y)
        hi_y = min(py.max() + pad, h - K[1, 2] + extra_y)
        self.render_K = K.copy()
        self.render_K[0, 2] = -np.floor(lo_x)
        self.render_K[1, 2] = -np.floor(lo_y)
        self.render_size = (int(np.ceil(hi_x) - np.floor(lo_x)) + 1, int(np.ceil(hi_y) - np.floor(lo_y)) + 1)
        self.map_x = px + np.float32(self.render_K[0, 2])
        self.map_y = py + np.float32(self.render_K[1, 2])

    def apply(self, out: RenderOutput) -> RenderOutput:
        """Warp a :class:`RenderOutput` rendered with ``render_K`` / ``render_size`` into the output image."""
        color = cv2.remap(out.color, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        ids = cv2.remap(out.ids, self.map_x, self.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        depth = cv2.remap(out.depth, self.map_x, self.map_y, cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=float("inf"))
        return RenderOutput(color=color, ids=ids, depth=depth)


def _undistorted_rays(K: np.ndarray, dist: np.ndarray, w: int, h: int, grid: int) -> np.ndarray:
    """Undistorted normalized rays (H, W, 2) float32 of every pixel centre of a W×H distorted image.

    The iterative undistortion runs on a ``grid``-pixel lattice (the map is smooth: bilinear
    interpolation on a 4-px lattice is off by < 0.01 px for ordinary lenses) and is interpolated
    to every pixel, which is ~50x cheaper than undistorting each pixel.
    """
    gx = np.arange(0, w - 1 + grid, grid, dtype=np.float64)
    gy = np.arange(0, h - 1 + grid, grid, dtype=np.float64)
    uu, vv = np.meshgrid(gx, gy)
    pix = np.stack([uu.ravel(), vv.ravel()], -1)[:, None, :]
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    coarse = cv2.undistortPointsIter(pix, K, dist, None, None, criteria).reshape(len(gy), len(gx), 2)
    # bilinear interpolation in float32: pixel (x, y) reads the lattice at (x, y) / grid, inside it (the
    # lattice reaches past the last pixel); OpenCV's 1/32-pixel weights are exact for a grid of 4
    scale = np.array([[1.0 / grid, 0.0, 0.0], [0.0, 1.0 / grid, 0.0]])
    return cv2.warpAffine(coarse.astype(np.float32), scale, (w, h),
                          flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)


def _has_distortion(dist: np.ndarray | None) -> bool:
    return dist is not None and bool(np.any(np.abs(np.asarray(dist)) > 0))


class Renderer:
    """Headless moderngl renderer. One instance owns one GL context; use one per process.

    ``backend`` is passed to ``moderngl.create_standalone_context`` ("egl" for headless machines;
    None lets moderngl choose).

    Shadows: :meth:`shadow_maps` renders the depth of every shadow-casting object from each of the first
    :data:`MAX_SHADOWS` lights (an orthographic view along the light covering a given sphere) once per
    scene; :meth:`render` with those maps darkens each light's diffuse and specular term by the lit
    fraction of bilinear depth-comparison taps (soft edges; 4 for the key light, 1 on a map whose texel
    is the penumbra for the fill light). Ambient occlusion comes per vertex
    (:attr:`MeshObject.ao`) and darkens the ambient term fully and the direct light by half.
    """

    def __init__(self, backend: str | None = "egl", near: float = 0.02, far: float = 20.0):
        import moderngl

        kwargs = {"backend": backend} if backend else {}
        try:
            self.ctx = moderngl.create_standalone_context(require=330, **kwargs)
        except Exception as e:  # no EGL / driver: a one-line error instead of a traceback
            which = backend or "default"
            raise RenderError(f"cannot create a headless OpenGL 3.3 context ({which} backend): {e}; "
                              "install Mesa's EGL (e.g. apt install libegl1 libgl1-mesa-dri) or a GPU driver"
                              ) from None
        self._programs: dict[tuple[int, ...], Any] = {}
        noise = np.random.default_rng(0).random((32, 32, 32), dtype=np.float32)  # fixed: part of the shader
        self.noise = self.ctx.texture3d((32, 32, 32), 1, noise.tobytes(), dtype="f4")
        self.noise.repeat_x = self.noise.repeat_y = self.noise.repeat_z = True
        self.noise.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.noise.use(location=0)
        # camera and light views map OpenCV-handed frames to window coordinates without a mirror (rows
        # are read top-down), so an outward face seen from outside winds clockwise there
        self.ctx.front_face = "cw"
        self.shadow_program = self.ctx.program(vertex_shader=_SHADOW_VERTEX_SHADER,
                                               fragment_shader=_SHADOW_FRAGMENT_SHADER)
        self._no_shadow = self._depth_texture((1, 1))  # always lit
        self._no_shadow.write(np.ones(1, np.float32).tobytes())
        self.near, self.far = near, far
        self._fbos: dict[tuple[int, int], tuple] = {}
        self._shadow_fbos: dict[int, tuple] = {}
        self._warps: dict[bytes, DistortionWarp] = {}

    # -- resources -------------------------------------------------------------------------------------
    def _depth_texture(self, size: tuple[int, int]) -> Any:
        import moderngl

        tex = self.ctx.depth_texture(size)
        tex.compare_func = "<="
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR)  # with comparison: bilinear PCF
        tex.repeat_x = tex.repeat_y = False
        return tex

    def _framebuffer(self, size: tuple[int, int]):
        if size not in self._fbos:
            if len(self._fbos) > 8:  # random rigs: do not keep every size ever seen
                for fbo, *textures in self._fbos.values():
                    fbo.release()
                    for t in textures:
                        t.release()
                self._fbos.clear()
            color = self.ctx.renderbuffer(size, 4, dtype="f1")  # RGB + object id in alpha
            depth = self.ctx.renderbuffer(size, 1, dtype="f4")
            zbuf = self.ctx.depth_renderbuffer(size)
            fbo = self.ctx.framebuffer(color_attachments=[color, depth], depth_attachment=zbuf)
            self._fbos[size] = (fbo, color, depth, zbuf)
        return self._fbos[size][0]

    def _warp(self, K: np.ndarray, dist: np.ndarray, size: tuple[int, int]) -> DistortionWarp:
        key = (np.asarray(K, np.float64).tobytes() + np.asarray(dist, np.float64).tobytes()
               + bytes(str(size), "ascii"))
        if key not in self._warps:
            if len(self._warps) > 32:
                self._warps.clear()
            self._warps[key] = DistortionWarp(K, dist, size)
        return self._warps[key]

    def program(self, m: Material) -> Any:
        """The shader program specialised for a material's pattern, detail, specular, skin, marks and
        style (compiled once)."""
        key = (PATTERNS[m.pattern], int(m.detail), int(m.specular > 0), int(m.skin and m.realistic),
               int(m.realistic), int(_has_marks(m)))
        if key not in self._programs:
            head, rest = _FRAGMENT_SHADER.split("\n", 2)[1:]
            defines = (f"#define PATTERN {key[0]}\n#define DETAIL {key[1]}\n#define SPECULAR {key[2]}\n"
                       f"#define SKIN {key[3]}\n#define REALISTIC {key[4]}\n#define MARKS {key[5]}\n")
            source = head + "\n" + defines + rest  # the defines go right after #version
            prog = self.ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=source)
            for name, unit in (("u_noise", 0), ("u_shadow0", 1), ("u_shadow1", 2), ("u_marks", 3)):
                if name in prog:
                    prog[name].value = unit
            self._programs[key] = prog
        return self._programs[key]

    def upload(self, objects: list[MeshObject]) -> list:
        """Upload meshes once for rendering them from several cameras; release with :meth:`release`."""
        uploaded = []
        names = ("in_pos", "in_normal", "in_obj", "in_ao")
        for obj in objects:
            v = np.asarray(obj.vertices, dtype=np.float32)
            f = np.asarray(obj.faces, dtype=np.int32)
            n = obj.normals if obj.normals is not None else vertex_normals(v, f)
            o = obj.object_coords if obj.object_coords is not None else v
            ao = np.ones(len(v), np.float32) if obj.ao is None else np.asarray(obj.ao, np.float32)
            data = np.concatenate([v, np.asarray(n, np.float32), np.asarray(o, np.float32), ao[:, None]], 1)
            vbo = self.ctx.buffer(np.ascontiguousarray(data, dtype=np.float32).tobytes())
            ibo = self.ctx.buffer(np.ascontiguousarray(f).tobytes())
            prog = self.program(obj.material)
            used = [n for n in names if n in prog]  # unused ones compile away
            sizes = {"in_ao": ("1f", "4x")}
            layout = " ".join(sizes.get(n, ("3f", "12x"))[0 if n in prog else 1] for n in names)
            vao = self.ctx.vertex_array(prog, [(vbo, layout, *used)], index_buffer=ibo, index_element_size=4)
            svao = None
            if obj.casts_shadow:
                svao = self.ctx.vertex_array(self.shadow_program, [(vbo, "3f 28x", "in_pos")],
                                             index_buffer=ibo,
                                             index_element_size=4)
            values = self._material_uniforms(obj.material, obj.object_id)
            if _has_marks(obj.material):
                values.update(self._marks_uniforms(obj.material))
            uploaded.append((obj, vao, vbo, ibo, svao, _bind(prog, values)))  # the same in every view
        return uploaded

    @staticmethod
    def release(uploaded: list) -> None:
        """Free the GL buffers of :meth:`upload`."""
        for _, vao, vbo, ibo, svao, _ in uploaded:
            vao.release()
            if svao is not None:
                svao.release()
            vbo.release()
            ibo.release()

    # -- shadows ---------------------------------------------------------------------------------------
    def shadow_maps(self, uploaded: list, lighting: Lighting, centre: np.ndarray, radius: float,
                    size: int = 512) -> ShadowMaps:
        """Depth maps of the shadow casters of ``uploaded`` from the first :data:`MAX_SHADOWS` lights.

        Each map is an orthographic view along the light direction of the sphere (``centre`` (3,) world
        metres, ``radius`` metres) that must hold every caster whose shadow matters; receivers outside
        it are lit. ``size`` pixels per side. Release with :meth:`release_shadows`.
        """
        import moderngl

        dirs = np.asarray(lighting.directions, np.float64).reshape(-1, 3)[:MAX_SHADOWS]
        soft = np.resize(np.asarray(lighting.softness, np.float64).reshape(-1), len(dirs))
        centre = np.asarray(centre, np.float64)
        textures, clips, texels = [], np.tile(np.eye(4), (MAX_SHADOWS, 1, 1)), np.zeros(MAX_SHADOWS)
        clips[:, 2, 2], clips[:, 2, 3] = 0.0, 2.0  # unused slots: everything maps beyond the map: lit
        self.ctx.enable(moderngl.DEPTH_TEST)
        self.ctx.disable(moderngl.CULL_FACE)
        for k, d in enumerate(dirs):
            clip = light_clip_matrix(d, centre, radius)
            # penumbra = the lamp's angular size times a typical caster-receiver distance (5 cm); the key
            # light's 4 taps cover at most ~4 texels without banding, the fill light's single bilinear
            # tap one: a softer shadow uses a coarser map
            penumbra = float(soft[k]) * 0.05 / (2 * radius)  # map units
            n, span = int(size), (3.0 if k == 0 else 1.0)
            while n > 64 and penumbra > span / n:
                n //= 2
            fbo, tex = self._shadow_target(n, k)
            fbo.use()
            fbo.clear(depth=1.0)
            self.ctx.polygon_offset = (2.0, 4.0)  # slope-scaled bias against shadow acne
            self.shadow_program["u_light_clip"].write(clip.T.astype(np.float32).tobytes())
            for obj, _, _, _, svao, _ in uploaded:
                if svao is not None:
                    self._cull(obj.cull_back)
                    svao.render(moderngl.TRIANGLES)
            self._cull(False)
            self.ctx.polygon_offset = (0.0, 0.0)
            textures.append(tex)
            clips[k] = clip
            texels[k] = float(np.clip(penumbra / 2, 0.5 / n, 1.5 / n))
        return ShadowMaps(textures, clips, texels)

    def _shadow_target(self, size: int, slot: int) -> tuple:
        key = size * 16 + slot
        if key not in self._shadow_fbos:
            tex = self._depth_texture((size, size))
            self._shadow_fbos[key] = (self.ctx.framebuffer(depth_attachment=tex), tex)
        return self._shadow_fbos[key]

    def release_shadows(self, shadows: ShadowMaps | None) -> None:
        """Shadow maps share the renderer's cached targets: nothing to free (kept for symmetry)."""

    # -- drawing ---------------------------------------------------------------------------------------
    def _cull(self, back: bool) -> None:
        import moderngl

        if back:
            self.ctx.enable(moderngl.CULL_FACE)
        else:
            self.ctx.disable(moderngl.CULL_FACE)

    @staticmethod
    def _lighting_uniforms(lighting: Lighting) -> dict[str, Any]:
        dirs = np.tile(np.array([0.0, 0.0, 1.0], np.float32), (MAX_LIGHTS, 1))
        cols = np.zeros((MAX_LIGHTS, 3), np.float32)
        d = np.asarray(lighting.directions, np.float32).reshape(-1, 3)[:MAX_LIGHTS]
        c = np.asarray(lighting.colors, np.float32).reshape(-1, 3)[:MAX_LIGHTS]
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        dirs[: len(d)], cols[: len(c)] = d, c
        return {"u_light_dir": dirs.tobytes(), "u_light_col": cols.tobytes(),
                "u_ambient": tuple(float(x) for x in lighting.ambient)}

    @staticmethod
    def _material_uniforms(m: Material, object_id: int) -> dict[str, Any]:
        out = {
            "u_color": tuple(float(x) for x in m.color), "u_color2": tuple(float(x) for x in m.color2),
            "u_tex_scale": float(m.tex_scale), "u_tex_strength": float(m.tex_strength),
            "u_spec": float(m.specular), "u_shininess": float(m.shininess),
            "u_spec_var": float(m.specular_variation), "u_wrap": float(m.wrap),
            "u_seed": tuple(float(x) for x in m.seed), "u_object_id": float(object_id),
        }
        if m.skin and m.realistic:
            out.update({"u_color3": tuple(float(x) for x in m.color3), "u_mirror": float(m.mirror),
                        "u_crease": float(m.crease)})
        return out

    def _marks_texture(self, m: Material) -> Any:
        """The 3D texture of a skin material's baked marks (uploaded once per volume; ``m.marks`` set)."""
        import moderngl

        vol = m.marks
        key = id(vol)
        if getattr(self, "_marks", None) is None or self._marks[0] != key:
            if getattr(self, "_marks", None) is not None:
                self._marks[1].release()
            d, h, w = vol.shape[:3]
            tex = self.ctx.texture3d((w, h, d), 4, np.ascontiguousarray(vol).tobytes())
            tex.build_mipmaps()
            # trilinear within the nearest level: half the fetches of blending two levels (about a
            # millisecond per 256² view on llvmpipe), and a level change is not visible in a crease
            tex.filter = (moderngl.LINEAR_MIPMAP_NEAREST, moderngl.LINEAR)
            tex.repeat_x = tex.repeat_y = tex.repeat_z = False
            self._marks = (key, tex, (w, h, d))
        return self._marks

    def _marks_uniforms(self, m: Material) -> dict[str, Any]:
        from .anatomy import MARK_LO, MARK_VOXEL

        _, tex, n = self._marks_texture(m)
        n = np.asarray(n, np.float64)
        a = 1.0 / (MARK_VOXEL * n)
        return {"u_marks_a": tuple(float(x) for x in a),
                "u_marks_b": tuple(float(x) for x in 0.5 / n - MARK_LO * a)}

    def render_pinhole(self, uploaded: list, K: np.ndarray, cam_from_world: np.ndarray,
                       size: tuple[int, int], lighting: Lighting, shadows: ShadowMaps | None = None
                       ) -> RenderOutput:
        """Render uploaded meshes through a pinhole camera.

        ``K`` (3, 3) intrinsics in pixels; ``cam_from_world`` (4, 4) rigid transform (OpenCV axes);
        ``size`` (W, H) pixels; ``shadows`` from :meth:`shadow_maps` (None: no shadows).
        """
        import moderngl

        w, h = int(size[0]), int(size[1])
        fbo = self._framebuffer((w, h))
        fbo.use()
        self.noise.use(location=0)
        maps = shadows.textures if shadows is not None else []
        for k in range(MAX_SHADOWS):
            (maps[k] if k < len(maps) else self._no_shadow).use(location=1 + k)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.ctx.enable(moderngl.DEPTH_TEST)
        proj = projection_matrix(np.asarray(K, np.float64), w, h, self.near, self.far)
        cfw = np.asarray(cam_from_world, np.float64)
        clip = shadows.clip if shadows is not None else np.tile(np.eye(4), (MAX_SHADOWS, 1, 1))
        texel = shadows.texel if shadows is not None else np.zeros(MAX_SHADOWS)
        shared = {
            "u_proj": proj.T.astype(np.float32).tobytes(),  # GL wants column-major
            "u_cam_from_world": cfw.T.astype(np.float32).tobytes(),
            "u_cam_pos": tuple(float(x) for x in -cfw[:3, :3].T @ cfw[:3, 3]),
            "u_light_clip": np.ascontiguousarray(np.swapaxes(clip, 1, 2)).astype(np.float32).tobytes(),
            "u_shadow_texel": (float(texel[0]), float(texel[1])),
            **self._lighting_uniforms(lighting),
        }
        done = set()
        for obj, vao, _, _, _, material in uploaded:
            if id(vao.program) not in done:  # programs shared by several objects get the view's once
                _write(_bind(vao.program, shared))
                done.add(id(vao.program))
            if _has_marks(obj.material):
                self._marks_texture(obj.material)[1].use(location=3)
            _write(material)
            self._cull(obj.cull_back)
            vao.render(moderngl.TRIANGLES)
        self._cull(False)
        rgba = np.frombuffer(fbo.read(components=4, attachment=0), np.uint8).reshape(h, w, 4)
        depth = np.frombuffer(fbo.read(components=1, attachment=1, dtype="f4"), np.float32).reshape(h, w)
        ids = cv2.extractChannel(rgba, 3)  # cv2's channel split: ten times numpy's strided copy
        depth = np.where(ids > 0, depth, np.float32(np.inf))
        return RenderOutput(color=cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB), ids=ids, depth=depth)

    def render(self, uploaded: list, K: np.ndarray, dist: np.ndarray | None, cam_from_world: np.ndarray,
               size: tuple[int, int], lighting: Lighting, shadows: ShadowMaps | None = None) -> RenderOutput:
        """Render uploaded meshes through an OpenCV camera with optional distortion ``dist`` (5,)."""
        if not _has_distortion(dist):
            return self.render_pinhole(uploaded, K, cam_from_world, size, lighting, shadows)
        warp = self._warp(K, dist, (int(size[0]), int(size[1])))
        out = self.render_pinhole(uploaded, warp.render_K, cam_from_world, warp.render_size, lighting,
                                  shadows)
        return warp.apply(out)

    def close(self) -> None:
        """Release the GL context."""
        for fbo, *textures in list(self._fbos.values()) + list(self._shadow_fbos.values()):
            fbo.release()
            for t in textures:
                t.release()
        self._fbos.clear()
        self._shadow_fbos.clear()
        self._no_shadow.release()
        if getattr(self, "_marks", None) is not None:
            self._marks[1].release()
        self.noise.release()
        self.shadow_program.release()
        for prog in self._programs.values():
            prog.release()
        self._programs.clear()
        self.ctx.release()


def _has_marks(m: Material) -> bool:
    """Whether a material's shading looks up baked skin marks (a realistic skin with a volume; a skin
    without one, such as the forearm's, skips the lookup)."""
    return bool(m.skin and m.realistic and m.marks is not None)


def _bind(prog: Any, values: dict[str, Any]) -> list[tuple[Any, Any]]:
    """(uniform, value) pairs of ``values`` that ``prog`` uses (a specialised program compiles the
    others away)."""
    return [(prog[name], value) for name, value in values.items() if name in prog]


def _write(bound: list[tuple[Any, Any]]) -> None:
    for uniform, value in bound:
        if isinstance(value, bytes):
            uniform.write(value)
        else:
            uniform.value = value


def light_clip_matrix(direction: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """(4, 4) world → clip matrix of an orthographic view along ``direction`` (3,) (the way the light
    travels) that maps the sphere (``centre``, ``radius``) into x, y ∈ [-1, 1]; depth runs from the light
    side of the sphere (-1) to 3 m past its far side (+1), so receivers below the casters are covered."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, d)
    x /= np.linalg.norm(x)
    y = np.cross(d, x)
    near, far = -radius, radius + 3.0
    m = np.eye(4)
    m[0, :3], m[1, :3] = x / radius, y / radius
    m[2, :3] = 2 * d / (far - near)
    m[0, 3], m[1, 3] = -(x @ centre) / radius, -(y @ centre) / radius
    m[2, 3] = -(2 * (d @ centre) + near + far) / (far - near)
    return m
