"""Renderer throughput: Embree ray casting (xavatar.render) vs trimesh's pure-Python
ray-triangle intersector (the reference), on the default Anny body at the official
800 × 1200 resolution.  Writes benchmarks/results/render.json.

    python benchmarks/bench_render.py [--reference-rays 20000]
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
import trimesh

from xavatar.body import create_body_model
from xavatar.render import Camera, orbit_cameras, render_mesh


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reference-rays", type=int, default=20000)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "render.json")
    args = ap.parse_args()
    body = create_body_model("anny")
    mesh = trimesh.Trimesh(body.canonical_vertices.numpy(), body.faces.numpy(), process=False)
    k, ext = orbit_cameras(mesh.bounding_box.centroid, radius=6.0, height=1.0)
    cam = Camera(k, ext[0], 800, 1200)
    render_mesh(mesh, cam)  # warm-up (builds the BVH)
    start = time.perf_counter()
    views = 5
    for e in ext[:views]:
        render_mesh(mesh, Camera(k, e, 800, 1200))
    fast = views * 800 * 1200 / (time.perf_counter() - start)
    origins, dirs = cam.pixel_rays()
    pick = np.random.default_rng(0).choice(len(origins), args.reference_rays, replace=False)
    ref = trimesh.ray.ray_triangle.RayMeshIntersector(mesh)
    start = time.perf_counter()
    ref.intersects_id(origins[pick], dirs[pick], multiple_hits=False, return_locations=True)
    slow = args.reference_rays / (time.perf_counter() - start)
    report = {"mesh_faces": len(mesh.faces), "embree_rays_per_s": fast,
              "reference_rays_per_s": slow, "ratio": fast / slow}  # fmt: skip
    print(f"embree {fast / 1e6:.2f} M rays/s (incl. shading) · reference {slow / 1e3:.1f} k rays/s "
          f"· ratio {fast / slow:.0f}x")  # fmt: skip
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
