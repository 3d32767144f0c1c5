"""Headless CPU rendering (Embree ray casting via trimesh): colour, depth, normals, masks with
pinhole cameras in the OpenCV convention, and depth back-projection to point clouds."""

from xavatar.render.camera import Camera, orbit_cameras
from xavatar.render.raycast import RenderOutput, render_mesh

__all__ = ["Camera", "RenderOutput", "orbit_cameras", "render_mesh"]
