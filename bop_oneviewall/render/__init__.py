"""Batched triangle-mesh rasteriser in pure torch (no OpenGL): depth, mask and unshaded colour.

``render_mesh`` renders one mesh under B poses in one call, on the device of its inputs (CPU or CUDA).

Conventions
-----------
* Units: millimetres for vertices, translations and depth; pixels for image coordinates.
* Poses are model-to-camera: a model point X maps to the camera point ``R X + t`` (mm).
* Camera: OpenCV pinhole, ``u = fx X/Z + s Y/Z + cx``, ``v = fy Y/Z + cy`` (K row-major, skew allowed).
* ``pixel_offset``: pixel (x, y) samples the image point (u, v) = (x + pixel_offset, y + pixel_offset).
  0.5 (default) reproduces the BOP toolkit's OpenGL/vispy renderer (its pixel x is the square
  [x, x+1) whose centre is u = x + 0.5), which is what the BOP ground truth (masks, rendered depth)
  and VSD scoring use. 0.0 is the OpenCV / back-projection convention (pixel x is at u = x), the one
  ``geometry.backproject`` assumes. Rendering with offset ``o`` and principal point (cx, cy) equals
  rendering with offset 0 and principal point (cx - o, cy - o).
* Depth is z along the optical axis (not the ray length), exact for planar triangles: the winning
  face of a pixel is intersected with the pixel's ray in camera space (perspective-correct).
  0 = background. Nearest surface wins; back faces are drawn (BOP meshes need not be closed or
  consistently oriented).
* Near plane: camera-space z <= ``near`` (mm) is cut away: triangles entirely behind are dropped and
  triangles crossing the plane are clipped against it, so nothing behind the camera is ever drawn.
* Coverage: a pixel belongs to a triangle when its sample point lies inside it; sample points
  exactly on an edge follow one consistent tie rule (symbolic perturbation of the sample point
  along (1, eps)), so meshes are watertight: no pixel on a shared edge is missed or drawn twice.
* Colour: ``vertex_colors`` (V,3) in [0,1], interpolated with perspective-correct barycentric
  weights, or ``uv`` (V,2) + ``texture`` (Ht,Wt,3) uint8 sampled bilinearly with the OpenGL texture
  convention (uv origin at the bottom-left of the image, texel centres at (i + 0.5) / Wt, clamp to
  edge). No lighting/shading (albedo only).

Algorithm (no Python loop over faces or pixels): project the vertices, clip/cull faces, compute each
face's integer pixel bounding box, enumerate the candidate (face, pixel) samples -- the first sample of
every face elementwise, the other samples of small faces with ``repeat_interleave``, big faces in 8x8
tiles whose coefficients broadcast over the tile (all in chunks of about ``max_pairs`` samples) -- run
the edge-function inside test, z-buffer with ``scatter_reduce(amin)`` on a 64-bit key (float32 bits of
z << 32 | face id; nearest wins, ties go to the lower face id) into one window per pose, then a
per-pixel pass on the winners for the exact depth and the barycentric colour.

Modules: :mod:`.mesh` (input checks, PreparedMesh, RenderOutput), :mod:`.api` (render_mesh,
render_depth: pose checks, chunking), :mod:`.raster` (the steps above for one chunk of poses),
:mod:`.primitives` (clipping, culling, candidate enumeration, texture lookup).

Speed (CPU, one thread, LM-O 640x480 at GT poses; ``benchmarks/bench_render.py``): about 2 ms per
render for obj 1 (11.7k faces) and 6 ms for obj 5 (45.7k faces); batched calls cost the same per pose.
Results are bit-identical whatever the batch size or chunking (the same elementwise operations).
"""

from .api import DEFAULT_NEAR_MM, render_depth, render_mesh
from .mesh import PreparedMesh, RenderOutput, prepare_mesh

__all__ = ["RenderOutput", "PreparedMesh", "prepare_mesh", "render_mesh", "render_depth", "DEFAULT_NEAR_MM"]
