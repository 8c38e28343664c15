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
BACKGROUND_ID, HAND_ID, OCCLUDER_ID, BACKDROP_ID = 0, 1, 2, 3

MAX_LIGHTS = 3

#: Procedural surface patterns understood by the fragment shader.
PATTERNS = {"mottled": 0, "checker": 1, "stripes": 2, "wood": 3, "plain": 4}

_VERTEX_SHADER = """
#version 330
uniform mat4 u_cam_from_world;
uniform mat4 u_proj;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_obj;
out vec3 v_world;
out vec3 v_normal;
out vec3 v_obj;
out float v_z;
void main() {
    vec4 cam = u_cam_from_world * vec4(in_pos, 1.0);
    v_world = in_pos;
    v_normal = in_normal;
    v_obj = in_obj;
    v_z = cam.z;
    gl_Position = u_proj * cam;
}
"""

_FRAGMENT_SHADER = """
#version 330
in vec3 v_world;
in vec3 v_normal;
in vec3 v_obj;
in float v_z;
uniform vec3 u_cam_pos;
uniform vec3 u_ambient;
uniform vec3 u_light_dir[3];
uniform vec3 u_light_col[3];
uniform vec3 u_color;
uniform vec3 u_color2;
uniform float u_spec;
uniform float u_shininess;
uniform float u_spec_var;
uniform float u_tex_scale;
uniform float u_tex_strength;
uniform float u_wrap;
uniform float u_object_id;
uniform vec3 u_seed;
uniform sampler3D u_noise;
layout(location = 0) out vec4 f_color;
layout(location = 1) out float f_depth;

float vnoise(vec3 x) {
    // trilinear value noise from a tiling random 3D texture: far cheaper on llvmpipe than hashing
    return texture(u_noise, x * (1.0 / 32.0)).r;
}
float fbm2(vec3 x) { return (2.0 * vnoise(x) + vnoise(x * 2.03 + vec3(1.7, 9.2, 3.1))) / 3.0; }
float fbm3(vec3 x) {
    return (4.0 * vnoise(x) + 2.0 * vnoise(x * 2.03 + vec3(1.7, 9.2, 3.1))
            + vnoise(x * 4.12 + vec3(5.1, 2.3, 7.7))) / 7.0;
}
void main() {
    // PATTERN, DETAIL and SPECULAR are #defines: one program per material kind, because llvmpipe
    // evaluates both sides of a branch (masked), so every optional noise fetch would cost every pixel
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
#endif
    vec3 albedo = mix(u_color, u_color2, t);
    float spec_k = u_spec;
#if DETAIL
    // fine grain; the same noise varies the specular strength (oily / dry skin)
    float g = vnoise(p * 6.0 + vec3(5.0));
    albedo *= 1.0 + u_tex_strength * (g - 0.5);
    spec_k *= 1.0 - u_spec_var + 2.0 * u_spec_var * g;
#endif
    vec3 n = normalize(v_normal);
    vec3 view = normalize(u_cam_pos - v_world);
    if (dot(n, view) < 0.0) n = -n;  // two-sided: open meshes and back faces are shaded too
    vec3 diffuse = u_ambient;
    for (int k = 0; k < 3; ++k) {  // fixed count (unused lights are black): no divergent loop
        float ndl = dot(n, -u_light_dir[k]);
        diffuse += u_light_col[k] * max((ndl + u_wrap) / (1.0 + u_wrap), 0.0);  // wrap: soft skin falloff
    }
    vec3 lit = albedo * diffuse;
#if SPECULAR
    // Blinn-Phong highlight of the key light (light 0) only: the fill lights' are too faint to matter
    vec3 l0 = -u_light_dir[0];
    float spec = pow(max(dot(n, normalize(l0 + view)), 0.0), u_shininess) * step(0.0, dot(n, l0));
    lit += u_light_col[0] * (spec_k * spec);
#endif
    f_color = vec4(sqrt(clamp(lit, 0.0, 1.0)), u_object_id / 255.0);  // display gamma ~2
    f_depth = v_z;
}
"""


@dataclass
class Material:
    """Surface appearance: two colours mixed by a procedural ``pattern`` plus fine grain and specular.

    Colours are linear RGB in [0, 1]; ``tex_scale`` is pattern cycles per metre of object coordinates.
    ``detail`` False skips the fine grain and specular variation (for large, cheap surfaces).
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


@dataclass
class Lighting:
    """Ambient light plus up to three directional lights.

    ``directions`` (L, 3) world-frame directions the light travels in (from the light to the scene);
    ``colors`` (L, 3) linear RGB intensities; ``ambient`` (3,).
    """

    ambient: tuple[float, float, float] = (0.3, 0.3, 0.3)
    directions: np.ndarray = field(default_factory=lambda: np.array([[0.0, 0.3, 1.0]]))
    colors: np.ndarray = field(default_factory=lambda: np.array([[0.8, 0.8, 0.8]]))


@dataclass
class MeshObject:
    """A triangle mesh in the world frame.

    ``vertices`` (N, 3) metres, world frame; ``faces`` (F, 3) vertex indices; ``normals`` (N, 3)
    (computed from the faces when None); ``object_coords`` (N, 3) the coordinates the procedural texture
    is evaluated at (e.g. the rest-pose vertices, so the texture moves with the skin; default the
    vertices); ``object_id`` the value written to the ``ids`` target (1 hand, 2 occluder, 3 backdrop).
    """

    vertices: np.ndarray
    faces: np.ndarray
    material: Material = field(default_factory=Material)
    object_id: int = HAND_ID
    normals: np.ndarray | None = None
    object_coords: np.ndarray | None = None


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
    face_n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # (F, 3), length = 2·area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], face_n)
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
        # pinhole pixels of the rays with K's focal lengths, before choosing the principal point
        px = K[0, 0] * norm[..., 0] + K[0, 1] * norm[..., 1]
        py = K[1, 1] * norm[..., 1]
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
        self.map_x = (px + self.render_K[0, 2]).astype(np.float32)
        self.map_y = (py + self.render_K[1, 2]).astype(np.float32)

    def apply(self, out: RenderOutput) -> RenderOutput:
        """Warp a :class:`RenderOutput` rendered with ``render_K`` / ``render_size`` into the output image."""
        color = cv2.remap(out.color, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        ids = cv2.remap(out.ids, self.map_x, self.map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        depth = cv2.remap(out.depth, self.map_x, self.map_y, cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=float("inf"))
        return RenderOutput(color=color, ids=ids, depth=depth)


def _undistorted_rays(K: np.ndarray, dist: np.ndarray, w: int, h: int, grid: int) -> np.ndarray:
    """Undistorted normalized rays (H, W, 2) of every pixel centre of a W×H distorted image.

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
    # separable bilinear interpolation: rows first (H, gw, 2), then columns (H, W, 2)
    fy = np.arange(h, dtype=np.float64) / grid
    iy = np.minimum(fy.astype(np.int64), len(gy) - 2)
    ay = (fy - iy)[:, None, None]
    rows = (1 - ay) * coarse[iy] + ay * coarse[iy + 1]
    fx = np.arange(w, dtype=np.float64) / grid
    ix = np.minimum(fx.astype(np.int64), len(gx) - 2)
    ax = (fx - ix)[None, :, None]
    return (1 - ax) * rows[:, ix] + ax * rows[:, ix + 1]


def _has_distortion(dist: np.ndarray | None) -> bool:
    return dist is not None and bool(np.any(np.abs(np.asarray(dist)) > 0))


class Renderer:
    """Headless moderngl renderer. One instance owns one GL context; use one per process.

    ``backend`` is passed to ``moderngl.create_standalone_context`` ("egl" for headless machines;
    None lets moderngl choose).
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
        self._programs: dict[tuple[int, int, int], Any] = {}
        noise = np.random.default_rng(0).random((32, 32, 32), dtype=np.float32)  # fixed: part of the shader
        self.noise = self.ctx.texture3d((32, 32, 32), 1, noise.tobytes(), dtype="f4")
        self.noise.repeat_x = self.noise.repeat_y = self.noise.repeat_z = True
        self.noise.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.noise.use(location=0)
        self.near, self.far = near, far
        self._fbos: dict[tuple[int, int], tuple] = {}
        self._warps: dict[bytes, DistortionWarp] = {}

    # -- resources -------------------------------------------------------------------------------------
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
        """The shader program specialised for a material's pattern, detail and specular (compiled once)."""
        key = (PATTERNS[m.pattern], int(m.detail), int(m.specular > 0))
        if key not in self._programs:
            head, rest = _FRAGMENT_SHADER.split("\n", 2)[1:]
            defines = f"#define PATTERN {key[0]}\n#define DETAIL {key[1]}\n#define SPECULAR {key[2]}\n"
            source = head + "\n" + defines + rest  # the defines go right after #version
            prog = self.ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=source)
            if "u_noise" in prog:
                prog["u_noise"].value = 0
            self._programs[key] = prog
        return self._programs[key]

    def upload(self, objects: list[MeshObject]) -> list:
        """Upload meshes once for rendering them from several cameras; release with :meth:`release`."""
        uploaded = []
        for obj in objects:
            v = np.asarray(obj.vertices, dtype=np.float32)
            f = np.asarray(obj.faces, dtype=np.int32)
            n = obj.normals if obj.normals is not None else vertex_normals(v, f)
            o = obj.object_coords if obj.object_coords is not None else v
            data = np.concatenate([v, np.asarray(n, np.float32), np.asarray(o, np.float32)], 1)
            vbo = self.ctx.buffer(np.ascontiguousarray(data, dtype=np.float32).tobytes())
            ibo = self.ctx.buffer(np.ascontiguousarray(f).tobytes())
            prog = self.program(obj.material)
            names = [n for n in ("in_pos", "in_normal", "in_obj") if n in prog]  # unused ones compile away
            layout = " ".join("3f" if n in prog else "12x" for n in ("in_pos", "in_normal", "in_obj"))
            vao = self.ctx.vertex_array(prog, [(vbo, layout, *names)], index_buffer=ibo, index_element_size=4)
            uploaded.append((obj, vao, vbo, ibo))
        return uploaded

    @staticmethod
    def release(uploaded: list) -> None:
        """Free the GL buffers of :meth:`upload`."""
        for _, vao, vbo, ibo in uploaded:
            vao.release()
            vbo.release()
            ibo.release()

    # -- drawing ---------------------------------------------------------------------------------------
    @staticmethod
    def _uniforms(prog: Any, values: dict[str, Any]) -> None:
        """Set uniforms; those a specialised program compiled away are skipped."""
        for name, value in values.items():
            if name in prog:
                if isinstance(value, bytes):
                    prog[name].write(value)
                else:
                    prog[name].value = value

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
        return {
            "u_color": tuple(float(x) for x in m.color), "u_color2": tuple(float(x) for x in m.color2),
            "u_tex_scale": float(m.tex_scale), "u_tex_strength": float(m.tex_strength),
            "u_spec": float(m.specular), "u_shininess": float(m.shininess),
            "u_spec_var": float(m.specular_variation), "u_wrap": float(m.wrap),
            "u_seed": tuple(float(x) for x in m.seed), "u_object_id": float(object_id),
        }

    def render_pinhole(self, uploaded: list, K: np.ndarray, cam_from_world: np.ndarray,
                       size: tuple[int, int], lighting: Lighting) -> RenderOutput:
        """Render uploaded meshes through a pinhole camera.

        ``K`` (3, 3) intrinsics in pixels; ``cam_from_world`` (4, 4) rigid transform (OpenCV axes);
        ``size`` (W, H) pixels.
        """
        import moderngl

        w, h = int(size[0]), int(size[1])
        fbo = self._framebuffer((w, h))
        fbo.use()
        self.noise.use(location=0)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.ctx.enable(moderngl.DEPTH_TEST)
        self.ctx.disable(moderngl.CULL_FACE)
        proj = projection_matrix(np.asarray(K, np.float64), w, h, self.near, self.far)
        cfw = np.asarray(cam_from_world, np.float64)
        shared = {
            "u_proj": proj.T.astype(np.float32).tobytes(),  # GL wants column-major
            "u_cam_from_world": cfw.T.astype(np.float32).tobytes(),
            "u_cam_pos": tuple(float(x) for x in -cfw[:3, :3].T @ cfw[:3, 3]),
            **self._lighting_uniforms(lighting),
        }
        for obj, vao, _, _ in uploaded:
            self._uniforms(vao.program, {**shared, **self._material_uniforms(obj.material, obj.object_id)})
            vao.render(moderngl.TRIANGLES)
        rgba = np.frombuffer(fbo.read(components=4, attachment=0), np.uint8).reshape(h, w, 4)
        depth = np.frombuffer(fbo.read(components=1, attachment=1, dtype="f4"), np.float32).reshape(h, w)
        ids = rgba[..., 3].copy()
        depth = np.where(ids > 0, depth, np.float32(np.inf))
        return RenderOutput(color=np.ascontiguousarray(rgba[..., :3]), ids=ids, depth=depth)

    def render(self, uploaded: list, K: np.ndarray, dist: np.ndarray | None, cam_from_world: np.ndarray,
               size: tuple[int, int], lighting: Lighting) -> RenderOutput:
        """Render uploaded meshes through an OpenCV camera with optional distortion ``dist`` (5,)."""
        if not _has_distortion(dist):
            return self.render_pinhole(uploaded, K, cam_from_world, size, lighting)
        warp = self._warp(K, dist, (int(size[0]), int(size[1])))
        out = self.render_pinhole(uploaded, warp.render_K, cam_from_world, warp.render_size, lighting)
        return warp.apply(out)

    def close(self) -> None:
        """Release the GL context."""
        for fbo, *textures in self._fbos.values():
            fbo.release()
            for t in textures:
                t.release()
        self._fbos.clear()
        self.noise.release()
        for prog in self._programs.values():
            prog.release()
        self._programs.clear()
        self.ctx.release()
